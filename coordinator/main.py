"""``approxik-coordinator``: run an experiment whose rollouts are done by ``approxik-worker`` processes connected
to a router (exit codes: :class:`protocol.cli.ExitCode`).
"""
from __future__ import annotations

import os
import sys

from protocol import Keys
from protocol.auth import Keyring, read_cluster_key
from protocol.cli import (
    CommandParser,
    ExitCode,
    add_zenoh_arguments,
    check_zenoh_arguments,
    exit_codes_epilog,
    install_stop_handlers,
)
from protocol.session import (
    SessionInterrupted,
    SessionRefused,
    open_session_waiting,
    session_endpoints,
    zenoh_config,
)

from .options import (
    EXPERIMENT_EXIT_CODES,
    USAGE,
    add_experiment_arguments,
    fail,
    prepare,
    say,
    serve_and_finish,
)

__all__ = ["add_arguments", "build_parser", "main", "run"]


DESCRIPTION = "Run an experiment whose rollouts are done by approxik-worker processes connected to a router."


def build_parser():
    """The command line of ``approxik-coordinator``."""
    parser = CommandParser(prog="approxik-coordinator", usage=USAGE, description=DESCRIPTION,
                           epilog=exit_codes_epilog(*EXPERIMENT_EXIT_CODES))
    add_arguments(parser)
    return parser


def add_arguments(parser):
    """The options of ``approxik-coordinator`` (also those of ``approxik coordinator``)."""
    add_zenoh_arguments(parser, "client", "tcp/127.0.0.1:7447")
    parser.add_argument("--cluster-key", metavar="FILE", default=None,
                        help="serve only workers with a credential of this cluster key (approxik credential): "
                             "identities that cannot be made up, replies workers can authenticate (default: "
                             "$APPROXIK_CLUSTER_KEY_FILE, else any client that reaches the router)")
    add_experiment_arguments(parser)


def main(argv=None):
    """``approxik-coordinator``: run an experiment whose rollouts are done by ``approxik-worker`` processes
    connected to a router.
    """
    parser = build_parser()
    return run(parser.parse_args(argv), parser)


def run(args, parser):
    """Run the experiment of the parsed ``args`` of ``parser``; returns the exit code."""
    try:
        keys = Keys(args.namespace)
        key_file = args.cluster_key or os.environ.get("APPROXIK_CLUSTER_KEY_FILE") or None
        keyring = Keyring(read_cluster_key(key_file)) if key_file else None
    except ValueError as exc:
        parser.error(str(exc))
    check_zenoh_arguments(parser, args, "client")  # before anything is written
    _, coord = prepare(parser, args)
    install_stop_handlers(coord.stop_requested)
    try:
        session = open_session_waiting("client", args, coord.stop_requested, prog=parser.prog)
    except SessionInterrupted:
        coord.abandon()
        print(f"{parser.prog}: interrupted while waiting for a router; {coord.out_dir} is as it was",
              file=sys.stderr)
        return ExitCode.INTERRUPTED
    except (SessionRefused, ValueError) as exc:
        coord.abandon()
        return fail(parser, exc)
    endpoint = (session_endpoints(args) or ["ROUTER"])[0]
    if keyring is None and not _loopback(endpoint):
        say(f"{parser.prog}: serving without a cluster key: whoever reaches {endpoint} can pose as any number of "
            "workers (see 'Trust' in the README; --cluster-key)", sys.stderr)
    hint = f"start them with: approxik-worker --connect {endpoint} --namespace {keys.namespace}"
    if keyring is not None:
        hint += f" --credential FILE (approxik credential --cluster-key {key_file} NAME > FILE)"
    # the configuration of the serve processes' sessions (--serve-processes), as this one's
    config = str(zenoh_config("client", session_endpoints(args), args.zenoh_config))
    return serve_and_finish(parser, coord, lambda: _serve_session(coord, session, keys, parser.prog, hint, keyring,
                                                                  config))


def _loopback(endpoint):
    host = endpoint.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]")
    return host in ("127.0.0.1", "localhost", "::1")


def _serve_session(coord, session, keys, prog, hint, keyring=None, config=None):
    with session:
        return coord.serve(session, keys, notice=lambda text: say(f"{prog}: {text} ({hint})", sys.stderr),
                           keyring=keyring, zenoh_config=config)


if __name__ == "__main__":
    sys.exit(main())
