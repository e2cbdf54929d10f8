"""``approxik-router``: a Zenoh router (a Python session in router mode) that coordinator and workers connect to."""
import faulthandler
import os
import sys
import threading

from protocol.cli import (
    CommandParser,
    ExitCode,
    add_log_argument,
    add_zenoh_arguments,
    check_zenoh_arguments,
    exit_codes_epilog,
    install_stop_handlers,
    setup_logging,
)
from protocol.session import open_session, session_endpoints

__all__ = ["add_arguments", "build_parser", "main", "run"]

#: Seconds a stopped router waits for its session to close before it exits anyway.
CLOSE_S = 10.0
DESCRIPTION = "Run a Zenoh router until SIGINT, SIGTERM or SIGHUP."


#: What the router's exit codes mean.
EXIT_CODES = {ExitCode.OK: "stopped by SIGINT, SIGTERM or SIGHUP", ExitCode.ERROR: "cannot listen (e.g. the port is "
              "taken), or stopped while its session would not close (every thread's traceback on stderr)",
              ExitCode.USAGE: "bad input, named in one line on stderr"}


def build_parser():
    """The command line of ``approxik-router``."""
    parser = CommandParser(prog="approxik-router", description=DESCRIPTION,
                           epilog=exit_codes_epilog(meanings=EXIT_CODES))
    add_arguments(parser)
    return parser


def add_arguments(parser):
    """The options of ``approxik-router`` (also those of ``approxik router``)."""
    # loopback unless told otherwise: a router that other machines can reach is a decision (see "Securing a
    # cluster" in the README)
    add_zenoh_arguments(parser, "router", "tcp/127.0.0.1:7447")
    parser.add_argument("--peer", dest="peers", action="append", metavar="ENDPOINT",
                        help="another router to connect to, e.g. tcp/10.0.0.1:7447 (repeatable): routers form a mesh "
                             "in which the clients of every router reach each other (one router per machine or "
                             "site)")
    add_log_argument(parser)


def main(argv=None):
    """``approxik-router``: run a Zenoh router until SIGINT, SIGTERM or SIGHUP."""
    parser = build_parser()
    return run(parser.parse_args(argv), parser)


def run(args, parser):
    """Run a Zenoh router with the parsed ``args`` of ``parser`` until a stop signal; returns the exit code."""
    setup_logging(parser, args.log_level)
    check_zenoh_arguments(parser, args, "router")
    stop = threading.Event()
    install_stop_handlers(stop)
    try:
        session = open_session("router", args)
    except Exception as exc:  # zenoh.ZError: e.g. the port is taken
        print(f"approxik-router: cannot listen: {str(exc).strip().splitlines()[0]}", file=sys.stderr)
        return ExitCode.ERROR
    with session:
        endpoints = session_endpoints(args) or ["the endpoints of " + args.zenoh_config]
        peers = f"; peers {', '.join(args.peers)}" if args.peers else ""
        print("approxik-router: listening on " + ", ".join(endpoints) + peers, flush=True)
        stop.wait()
        # closing the session may wait for its clients; a stopped router ends within CLOSE_S regardless
        watchdog = threading.Timer(CLOSE_S, os._exit, args=(int(ExitCode.OK),))
        watchdog.daemon = True
        watchdog.start()
        # and if no Python thread can run then (a close that holds the interpreter), a thread outside the
        # interpreter ends it a little later, with every thread's traceback on stderr and exit code 1
        faulthandler.dump_traceback_later(CLOSE_S + 5.0, exit=True)
    faulthandler.cancel_dump_traceback_later()
    return ExitCode.OK


if __name__ == "__main__":
    sys.exit(main())
