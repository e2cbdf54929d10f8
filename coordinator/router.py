"""``approxik-router``: a Zenoh router (a Python session in router mode) that coordinator and workers connect to."""
import os
import sys
import threading

from protocol.cli import (
    CommandParser,
    ExitCode,
    add_log_argument,
    add_zenoh_arguments,
    check_zenoh_arguments,
    install_stop_handlers,
    setup_logging,
)
from protocol.session import open_session, session_endpoints

__all__ = ["build_parser", "main"]

#: Seconds a stopped router waits for its session to close before it exits anyway.
CLOSE_S = 10.0


def build_parser():
    """The command line of ``approxik-router``."""
    parser = CommandParser(prog="approxik-router", description=main.__doc__,
                           epilog="exit codes:\n  0   stopped by SIGINT, SIGTERM or SIGHUP\n"
                                  "  1   cannot listen (e.g. the port is taken)\n"
                                  "  2   bad input, named in one line on stderr")
    # loopback unless told otherwise: a router that other machines can reach is a decision (see "Securing a
    # cluster" in the README)
    add_zenoh_arguments(parser, "router", "tcp/127.0.0.1:7447")
    parser.add_argument("--peer", dest="peers", action="append", metavar="ENDPOINT",
                        help="another router to connect to, e.g. tcp/10.0.0.1:7447 (repeatable): routers form a mesh "
                             "in which the clients of every router reach each other (one router per machine or "
                             "site)")
    add_log_argument(parser)
    return parser


def main(argv=None):
    """Run a Zenoh router until SIGINT/SIGTERM."""
    parser = build_parser()
    args = parser.parse_args(argv)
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
    return ExitCode.OK


if __name__ == "__main__":
    sys.exit(main())
