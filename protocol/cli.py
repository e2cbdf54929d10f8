"""Command-line conventions shared by every approxik process: the log level, signals and standard streams."""
import logging
import os
import signal

__all__ = ["LOG_LEVELS", "add_log_argument", "setup_logging", "install_stop_handlers"]

#: Accepted values of ``--log-level``.
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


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
