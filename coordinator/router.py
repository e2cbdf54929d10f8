"""``approxik-router``: a Zenoh router (a Python session in router mode) that coordinator and workers connect to."""
import argparse
import sys
import threading

from protocol.cli import (
    add_log_argument,
    add_zenoh_arguments,
    install_stop_handlers,
    setup_logging,
)
from protocol.session import open_session, session_endpoints

__all__ = ["main", "build_parser"]


def build_parser():
    """The command line of ``approxik-router``."""
    parser = argparse.ArgumentParser(prog="approxik-router", description=main.__doc__)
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
    stop = threading.Event()
    install_stop_handlers(stop)
    try:
        session = open_session("router", args)
    except FileNotFoundError as exc:
        print(f"approxik-router: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # zenoh.ZError: e.g. the port is taken
        print(f"approxik-router: cannot listen: {exc}", file=sys.stderr)
        return 1
    with session:
        endpoints = session_endpoints(args) or ["the endpoints of " + args.zenoh_config]
        peers = f"; peers {', '.join(args.peers)}" if args.peers else ""
        print("approxik-router: listening on " + ", ".join(endpoints) + peers, flush=True)
        stop.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
