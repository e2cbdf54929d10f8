"""Command-line conventions shared by every approxik process (``approxik``, ``approxik-coordinator``,
``approxik-router``, ``approxik-worker``): the Zenoh flags, the log level and the stop signals.

Coordinator and workers are clients of a router; the router listens. ``--zenoh-config FILE`` passes a complete
Zenoh JSON5 configuration (TLS, authentication, access control, endpoints): its endpoints are used unless
``--connect``/``--listen`` are given (see :func:`protocol.session.session_endpoints`).
"""
import logging
import os
import signal

__all__ = ["LOG_LEVELS", "add_zenoh_arguments", "add_log_argument", "setup_logging", "install_stop_handlers"]

#: Accepted values of ``--log-level``.
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


def add_zenoh_arguments(parser, mode, default_endpoint=None, namespace_help=None):
    """Add ``--connect`` (clients) or ``--listen`` (router), ``--zenoh-config`` and ``--namespace`` (described by
    ``namespace_help`` if given) to a parser.
    """
    flag = "--listen" if mode == "router" else "--connect"
    env = "APPROXIK_LISTEN" if mode == "router" else "APPROXIK_CONNECT"
    default = os.environ.get(env, default_endpoint)
    parser.add_argument(flag, dest="endpoints", action="append", metavar="ENDPOINT",
                        help=f"Zenoh endpoint, e.g. tcp/127.0.0.1:7447 (repeatable; default: ${env} or {default})")
    parser.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 configuration file")
    parser.add_argument("--namespace", default=os.environ.get("APPROXIK_NAMESPACE", "default"),
                        help=namespace_help or "key-expression namespace shared by one coordinator and its workers "
                                               "(default: default)")
    parser.set_defaults(_default_endpoint=default)


def add_log_argument(parser):
    """``--log-level`` (default: ``$APPROXIK_LOG`` or WARNING)."""
    parser.add_argument("--log-level", default=os.environ.get("APPROXIK_LOG", "WARNING"), type=str.upper,
                        metavar="LEVEL", help=f"{', '.join(LOG_LEVELS)} (default: $APPROXIK_LOG or WARNING)")


def setup_logging(parser, level):
    """Configure logging to stderr at ``level``, or end with a usage error (exit 2) naming the accepted levels.

    Logging never raises on a closed stderr (``logging.raiseExceptions`` is off).
    """
    if level not in LOG_LEVELS:
        parser.error(f"invalid --log-level {level!r}; expected one of {', '.join(LOG_LEVELS)}")
    logging.raiseExceptions = False
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s %(message)s")


def install_stop_handlers(stop_event):
    """SIGINT and SIGTERM set ``stop_event``; the process's loops then finish their work and exit cleanly."""
    def handler(signum, frame):
        stop_event.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)
