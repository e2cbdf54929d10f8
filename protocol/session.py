"""One way to open a Zenoh session for every approxik process (its command-line options: :mod:`protocol.cli`).

Coordinator and workers are clients of a router; the router listens. Multicast scouting and shared memory are
always off and every endpoint is explicit; ``--zenoh-config FILE`` passes a complete Zenoh JSON5 configuration (TLS,
authentication, access control, endpoints): its endpoints are used unless ``--connect``/``--listen`` are given.
"""
import json
import logging
import os
import re
import socket
import sys
import threading

__all__ = [
    "SessionInterrupted",
    "SessionRefused",
    "ZenohConfigError",
    "open_session",
    "open_session_waiting",
    "read_zenoh_config",
    "session_endpoints",
    "tcp_reachable",
    "zenoh_config",
]

log = logging.getLogger("approxik.session")


class SessionInterrupted(Exception):
    """The stop event was set while waiting for a router."""


class SessionRefused(ConnectionError):
    """The router accepts connections but does not let this client in (TLS or credentials)."""


class ZenohConfigError(ValueError):
    """A ``--zenoh-config`` file that is missing, unreadable or not a Zenoh configuration (the message is one line
    naming the file and, for a syntax error, where it is).
    """


def _one_line(message):
    """Zenoh's multi-line parser message as ``line L, column C: what was expected``."""
    where = re.search(r"-->\s*(\d+):(\d+)", message)
    what = re.search(r"^\s*=\s*(.+?)(?:\s+at\s+\S+\.rs:\d+\.?)?\s*$", message, re.M)
    if where and what:
        return f"line {where[1]}, column {where[2]}: {what[1]}"
    lines = [ln.strip() for ln in message.splitlines() if ln.strip()]
    return re.sub(r"\s+at\s+\S+\.rs:\d+\.?$", "", lines[0] if lines else message)[:300]


def read_zenoh_config(path):
    """The ``zenoh.Config`` of a JSON5 file; :class:`ZenohConfigError` when it is missing, unreadable or malformed."""
    import zenoh

    if not os.path.isfile(path):
        raise ZenohConfigError(f"Zenoh configuration file not found: {path}")
    try:
        with open(path, "rb"):
            pass
        return zenoh.Config.from_file(path)
    except OSError as exc:
        raise ZenohConfigError(f"cannot read the Zenoh configuration {path}: {exc.strerror}") from None
    except Exception as exc:  # zenoh.ZError: the parser's message spans several lines
        raise ZenohConfigError(f"{path} is not a valid Zenoh configuration ({_one_line(str(exc))})") from None


def _endpoints_of(args):
    """The connect endpoints a session from ``args`` will try (from the flags or the configuration file)."""
    endpoints = session_endpoints(args)
    if endpoints is None and args.zenoh_config:
        try:
            import zenoh

            endpoints = json.loads(zenoh.Config.from_file(args.zenoh_config).get_json("connect/endpoints"))
        except Exception:  # the file is checked again when the session opens
            endpoints = []
    return list(endpoints or [])


def tcp_reachable(host, port, timeout=1.0):
    """Whether something accepts a TCP connection at ``host:port`` within ``timeout`` seconds."""
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def _reachable(endpoint, timeout=1.0):
    """Whether a TCP connection to a ``tcp/`` or ``tls/`` endpoint's host and port succeeds."""
    try:
        proto, address = endpoint.split("/", 1)
        host, port = address.rsplit(":", 1)
        port = int(port.split("#")[0])
    except ValueError:
        return False
    return proto in ("tcp", "tls") and tcp_reachable(host.strip("[]"), port, timeout)


def zenoh_config(mode, endpoints=None, config_file=None, wait_for_router=False, peers=None):
    """A ``zenoh.Config`` for ``mode`` ("client" or "router").

    Parameters
    ----------
    mode : {"client", "router"}
    endpoints : list of str, optional
        Connect endpoints (client) or listen endpoints (router).
    config_file : str, optional
        A Zenoh JSON5 configuration to start from (:class:`ZenohConfigError` when it is missing or malformed).
    wait_for_router : bool, optional (default: False)
        Clients only: keep trying to connect for ever (``connect/timeout_ms = -1``) instead of failing at once.
    peers : list of str, optional
        Routers only: other routers to connect to (a router mesh: clients of any router reach every other one).
    """
    import zenoh

    if mode not in ("client", "router"):
        raise ValueError(f"Expected mode 'client' or 'router', got {mode!r}")
    if config_file is not None:
        config = read_zenoh_config(config_file)
    else:
        config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    # messages are small and cross machines; shared-memory segments would outlive killed processes in /dev/shm
    config.insert_json5("transport/shared_memory/enabled", "false")
    if endpoints:
        key = "listen/endpoints" if mode == "router" else "connect/endpoints"
        config.insert_json5(key, json.dumps(list(endpoints)))
    if peers:
        if mode != "router":
            raise ValueError("Only a router connects to peer routers; clients use their endpoints")
        config.insert_json5("connect/endpoints", json.dumps(list(peers)))
    if mode == "client" and wait_for_router:
        config.insert_json5("connect/timeout_ms", "-1")
    return config


def session_endpoints(args):
    """The endpoints a session from ``args`` uses: ``--connect``/``--listen`` flags; else those of the
    ``--zenoh-config`` file (None: the file decides); else ``$APPROXIK_CONNECT``/``$APPROXIK_LISTEN`` or the
    default.
    """
    if args.endpoints:
        return list(args.endpoints)
    if args.zenoh_config:
        return None
    return [args._default_endpoint] if args._default_endpoint else None


def open_session(mode, args, wait_for_router=False):
    """Open a session from parsed command-line ``args`` (see :func:`protocol.cli.add_zenoh_arguments`)."""
    import zenoh

    return zenoh.open(zenoh_config(mode, session_endpoints(args), args.zenoh_config, wait_for_router,
                                   getattr(args, "peers", None)))


def open_session_waiting(mode, args, stop, wait_for_router=True, interval=5.0, prog="approxik", out=sys.stderr,
                         refused_after=3):
    """:func:`open_session`, saying what it waits for and giving up when ``stop`` is set or it is refused.

    A client that waits for its router blocks inside ``zenoh.open``; that runs in a helper thread here so that the
    calling (main) thread keeps handling SIGINT/SIGTERM. Every ``interval`` seconds without a router one line
    ``<prog>: waiting for a router at <endpoints>`` goes to ``out``. When the router's port accepts TCP
    connections at ``refused_after`` such checks in a row but the session still does not open, the router is up
    and refuses this client (a certificate, CA or password that does not match): it gives up.

    Raises
    ------
    SessionInterrupted
        ``stop`` was set before the session opened.
    SessionRefused
        The router is reachable but refuses the client.
    ZenohConfigError, zenoh.ZError
        As :func:`open_session`.
    """
    endpoints = _endpoints_of(args)
    box = {}
    done = threading.Event()

    def target():
        try:
            box["session"] = open_session(mode, args, wait_for_router)
        except BaseException as exc:  # handed to the caller
            box["error"] = exc
        done.set()

    threading.Thread(target=target, name="zenoh-open", daemon=True).start()
    waited = 0.0
    refusals = 0
    where = ", ".join(endpoints) or "the configured endpoints"
    while not done.wait(min(interval, 0.2)):
        if stop.is_set():
            raise SessionInterrupted(f"interrupted while waiting for a router at {where}")
        waited += 0.2
        if waited >= interval:
            waited = 0.0
            refusals = refusals + 1 if any(_reachable(e) for e in endpoints) else 0
            if refusals >= refused_after:
                log.error("the router at %s accepts connections but refuses this client", where)
                raise SessionRefused(
                    f"the router at {where} is up but refuses this client: check the TLS settings of "
                    f"--zenoh-config (root_ca_certificate: the cluster's CA; connect_certificate and "
                    f"connect_private_key signed by it; enable_mtls) and its user/password")
            print(f"{prog}: waiting for a router at {where}", file=out, flush=True)
    if "error" in box:
        raise box["error"]
    if stop.is_set():
        box["session"].close()
        raise SessionInterrupted("interrupted")
    log.debug("session open (%s)", ", ".join(endpoints))
    return box["session"]
