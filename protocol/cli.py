"""Command-line conventions shared by every approxik process (``approxik``, ``approxik-coordinator``,
``approxik-router``, ``approxik-worker``): the Zenoh flags, the log level and the stop signals.

Coordinator and workers are clients of a router; the router listens. ``--zenoh-config FILE`` passes a complete
Zenoh JSON5 configuration (TLS, authentication, access control, endpoints): its endpoints are used unless
``--connect``/``--listen`` are given (see :func:`protocol.session.session_endpoints`).
"""
import argparse
import logging
import math
import os
import re
import signal
import sys
import threading
from enum import IntEnum

__all__ = [
    "LOG_LEVELS",
    "STOP_SIGNALS",
    "CommandParser",
    "ExitCode",
    "add_log_argument",
    "add_zenoh_arguments",
    "check_endpoint",
    "check_zenoh_arguments",
    "exit_codes_epilog",
    "fail",
    "finite_float",
    "install_stop_handlers",
    "setup_logging",
]

#: Accepted values of ``--log-level``.
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")

#: The signals after which every approxik process finishes its work, writes what it holds and exits: Ctrl-C,
#: ``kill`` and a closed terminal.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class ExitCode(IntEnum):
    """The exit codes of every approxik command."""

    OK = 0
    #: an error of the machine or the service (a disk error, a failed engine process, a router that cannot listen)
    ERROR = 1
    #: bad input: one line on stderr names it, nothing is written
    USAGE = 2
    #: the experiment is done, but some episodes failed every attempt (listed in ``summary.json``)
    FAILED_EPISODES = 3
    #: stopped by SIGINT, SIGTERM or SIGHUP after writing what was done (resume with ``--resume``)
    INTERRUPTED = 130


def exit_codes_epilog(*codes: ExitCode, meanings: dict | None = None) -> str:
    """An ``--help`` epilog listing ``codes`` (ExitCode members) with what each means (``meanings``: the command's
    own words for some of them; without ``codes``, the codes it names).
    """
    text = {ExitCode.OK: "done",
            ExitCode.ERROR: "a disk error, a failed engine process or a router that cannot listen (a message says "
                            "which)",
            ExitCode.USAGE: "bad input, named in one line on stderr; nothing is written",
            ExitCode.FAILED_EPISODES: "done, but some episodes failed every attempt (listed in summary.json)",
            ExitCode.INTERRUPTED: "stopped by SIGINT, SIGTERM or SIGHUP; what was done is written",
            **(meanings or {})}
    return "exit codes:\n" + "\n".join(f"  {int(c):<4d}{text[c]}" for c in codes or meanings or ())


class CommandParser(argparse.ArgumentParser):
    """An ``argparse.ArgumentParser`` whose errors are one line, ``<prog>: error: <message> (see <prog> --help)``,
    and exit with :attr:`ExitCode.USAGE`; the epilog keeps its line breaks.

    ``add_argument(..., dash_value=True)`` declares an option whose value may start with "-" without being a
    number (``--offsets -3000:3000:101``), which argparse would otherwise read as an unknown option.
    """

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*args, **kwargs)
        self._dash_values = set()

    def add_argument(self, *args, dash_value=False, **kwargs):
        """``argparse.ArgumentParser.add_argument``, plus ``dash_value`` (see the class)."""
        action = super().add_argument(*args, **kwargs)
        if dash_value:
            self._dash_values.update(action.option_strings)
        return action

    def parse_known_args(self, args=None, namespace=None):
        """Parse like argparse, reading ``OPTION -VALUE`` of a ``dash_value`` option as ``OPTION=-VALUE``."""
        given, args = list(sys.argv[1:] if args is None else args), []
        while given:
            arg = given.pop(0)
            if arg in self._dash_values and given and given[0].startswith("-"):
                arg = f"{arg}={given.pop(0)}"
            args.append(arg)
        return super().parse_known_args(args, namespace)

    def error(self, message):
        """Print ``message`` in one line and exit with :attr:`ExitCode.USAGE`."""
        self.exit(ExitCode.USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def fail(parser: argparse.ArgumentParser, message: object) -> ExitCode:
    """Print ``<prog>: error: message`` to stderr; returns :attr:`ExitCode.USAGE`."""
    print(f"{parser.prog}: error: {message}", file=sys.stderr)
    return ExitCode.USAGE


def finite_float(text: str) -> float:
    """A finite float (an argparse ``type``): "nan", "inf" and what is no number are refused."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


#: Zenoh link protocols whose address is ``HOST:PORT``, and the others (``PATH`` or a device).
_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_OTHER_PROTOCOLS = ("unixsock-stream", "unixpipe", "vsock", "serial")
_ENDPOINT = re.compile(r"^(?P<proto>[A-Za-z0-9-]+)/(?P<address>[^?#]+)(\?[^#]*)?(#.*)?$")


def check_endpoint(text: str) -> str:
    """Return a Zenoh endpoint (``tcp/HOST:PORT``, ``tls/HOST:PORT``, ...) unchanged or raise ValueError naming
    what is wrong with it.
    """
    m = _ENDPOINT.match(text) if isinstance(text, str) else None
    if m is None:
        raise ValueError(f"malformed endpoint {text!r}; expected PROTOCOL/HOST:PORT, e.g. tcp/127.0.0.1:7447")
    proto, address = m["proto"], m["address"]
    if proto not in _IP_PROTOCOLS + _OTHER_PROTOCOLS:
        raise ValueError(f"unknown protocol {proto!r} in endpoint {text!r}; expected one of "
                         f"{', '.join(_IP_PROTOCOLS + _OTHER_PROTOCOLS)}")
    if proto in _IP_PROTOCOLS:
        host, sep, port = address.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ValueError(f"malformed endpoint {text!r}; expected {proto}/HOST:PORT with a port in 0..65535, "
                             f"e.g. {proto}/127.0.0.1:7447")
    return text


def add_zenoh_arguments(parser: argparse.ArgumentParser, mode: str, default_endpoint: str | None = None,
                        namespace_help: str | None = None) -> None:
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


def add_log_argument(parser: argparse.ArgumentParser) -> None:
    """``--log-level`` (default: ``$APPROXIK_LOG`` or WARNING)."""
    parser.add_argument("--log-level", default=os.environ.get("APPROXIK_LOG", "WARNING"), type=str.upper,
                        metavar="LEVEL", help=f"{', '.join(LOG_LEVELS)} (default: $APPROXIK_LOG or WARNING)")


def setup_logging(parser: argparse.ArgumentParser, level: str) -> None:
    """Configure logging to stderr at ``level``, or end with a usage error (exit 2) naming the accepted levels.

    Logging never raises on a closed stderr (``logging.raiseExceptions`` is off).
    """
    if level not in LOG_LEVELS:
        parser.error(f"invalid --log-level {level!r}; expected one of {', '.join(LOG_LEVELS)}")
    logging.raiseExceptions = False
    handler = logging.StreamHandler()
    handler.setFormatter(OneLineFormatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
    logging.basicConfig(level=level, handlers=[handler])


class OneLineFormatter(logging.Formatter):
    """A formatter whose records are one line each: control characters in the message (which may quote what a
    message from the network held) are written as escapes, so that no peer can forge a log line. Tracebacks keep
    their lines.
    """

    _CONTROL = {i: f"\\x{i:02x}" for i in (*range(0x20), 0x7f)}

    def formatMessage(self, record: logging.LogRecord) -> str:
        return super().formatMessage(record).translate(self._CONTROL)


def check_zenoh_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace, mode: str) -> None:
    """Check the Zenoh options of parsed ``args`` before anything else happens: every endpoint (flags, peers and
    ``$APPROXIK_CONNECT``/``$APPROXIK_LISTEN``) and the ``--zenoh-config`` file, which must exist and parse. A
    problem ends the process with one line naming it and :attr:`ExitCode.USAGE`.
    """
    from .session import ZenohConfigError, session_endpoints, zenoh_config

    try:
        for endpoint in list(args.endpoints or []) + list(getattr(args, "peers", None) or []):
            check_endpoint(endpoint)
        if not args.endpoints and not args.zenoh_config and args._default_endpoint:
            env = "APPROXIK_LISTEN" if mode == "router" else "APPROXIK_CONNECT"
            try:
                check_endpoint(args._default_endpoint)
            except ValueError as exc:
                raise ValueError(f"${env}: {exc}") from None
        zenoh_config(mode, session_endpoints(args), args.zenoh_config, peers=getattr(args, "peers", None))
    except (ValueError, ZenohConfigError, OSError) as exc:
        parser.exit(ExitCode.USAGE, f"{parser.prog}: error: {exc}\n")


def install_stop_handlers(stop_event: threading.Event) -> None:
    """:data:`STOP_SIGNALS` set ``stop_event``; the process's loops then finish their work and exit cleanly.

    The handler only writes a byte to a pipe and a helper thread sets the event: a Python signal handler runs in the
    main thread between two bytecodes, and setting a :class:`threading.Event` there deadlocks when the main thread
    was interrupted holding that event's lock (inside ``stop_event.wait()``) or when a second signal arrives while
    the first handler holds it (a router stopped by its parent's death and by ``docker stop`` at once).
    """
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)

    def handler(signum, frame):
        try:
            os.write(write_fd, b"\0")
        except BlockingIOError:  # the pipe is full: a stop is pending already
            pass

    def relay():
        os.read(read_fd, 1)
        stop_event.set()

    threading.Thread(target=relay, name="stop-signal", daemon=True).start()
    for sig in STOP_SIGNALS:
        signal.signal(sig, handler)
