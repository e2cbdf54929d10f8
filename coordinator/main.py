"""``approxik-coordinator``: run an experiment whose rollouts are done by ``approxik-worker`` processes connected
to a router (exit codes: see :mod:`coordinator.options`).
"""
from __future__ import annotations

import argparse
import sys

from protocol import Keys
from protocol.cli import add_zenoh_arguments, install_stop_handlers
from protocol.session import SessionInterrupted, SessionRefused, open_session_waiting

from .options import add_experiment_arguments, fail, finish, prepare, serve_and_finish

__all__ = ["main"]


def main(argv=None):
    """Run an experiment whose rollouts are done by ``approxik-worker`` processes connected to a router."""
    parser = argparse.ArgumentParser(prog="approxik-coordinator",
                                     description="Run an experiment whose rollouts are done by approxik-worker "
                                                 "processes connected to a router.")
    add_zenoh_arguments(parser, "client", "tcp/127.0.0.1:7447")
    add_experiment_arguments(parser)
    args = parser.parse_args(argv)
    try:
        keys = Keys(args.namespace)
    except ValueError as exc:
        parser.error(str(exc))
    _, coord = prepare(parser, args)
    install_stop_handlers(coord.stop_requested)
    try:
        session = open_session_waiting("client", args, coord.stop_requested, prog=parser.prog)
    except FileNotFoundError as exc:
        return fail(parser, exc)
    except SessionInterrupted:
        return finish(coord, "interrupted")
    except SessionRefused as exc:
        coord.release()
        return fail(parser, exc)
    return serve_and_finish(parser, coord, lambda: _serve_session(coord, session, keys))


def _serve_session(coord, session, keys):
    with session:
        return coord.serve(session, keys)


if __name__ == "__main__":
    sys.exit(main())
