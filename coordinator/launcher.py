"""A local cluster for ``approxik run`` and ``approxik surface``: a Zenoh router on a free loopback port and worker
processes, started for one job and shut down after it.
"""
from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid

from protocol import Keys, check_namespace
from protocol.auth import Keyring, new_cluster_key
from protocol.session import zenoh_config

__all__ = ["free_port", "run_embedded", "start_router", "start_workers", "stop"]


def _die_with_parent():
    """In a child before it runs: SIGTERM it when the process that started it ends, however that ends (Linux's
    PR_SET_PDEATHSIG), so that no router or worker outlives ``approxik run``.
    """
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # 1: PR_SET_PDEATHSIG
    except (AttributeError, OSError):  # not Linux: the parent's own shutdown stops them
        pass


def free_port():
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_router(port, timeout=20.0, peers=()):
    """An ``approxik-router`` process listening on ``tcp/127.0.0.1:port`` (and connected to the routers
    ``peers``), once it says so; RuntimeError when it does not within ``timeout`` seconds.
    """
    cmd = [sys.executable, "-m", "coordinator.router", "--listen", f"tcp/127.0.0.1:{port}"]
    for peer in peers:
        cmd += ["--peer", peer]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True, text=True,
                            preexec_fn=_die_with_parent)
    line = []
    reader = threading.Thread(target=lambda: line.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout)
    if not line or "listening" not in line[0]:
        proc.kill()
        err = proc.stderr.read() if proc.poll() is not None else ""
        raise RuntimeError(f"the Zenoh router did not start on port {port}: {err.strip()}")
    return proc


def start_workers(n, endpoint, namespace, log_level, keyring=None):
    """``n`` ``approxik-worker`` processes connected to ``endpoint``, serving ``namespace``; with a ``keyring``
    (a :class:`protocol.auth.Keyring`), each with its own credential of its cluster key (in its environment).
    """
    procs = []
    for i in range(n):
        name = f"{namespace}-w{i}"
        cmd = [sys.executable, "-m", "worker", "--connect", endpoint, "--namespace", namespace,
               "--id", name, "--log-level", log_level]
        env = dict(os.environ)
        env.pop("APPROXIK_CREDENTIAL", None)
        if keyring is not None:
            env["APPROXIK_CREDENTIAL"] = keyring.credential(name).text()
        procs.append(subprocess.Popen(cmd, start_new_session=True, preexec_fn=_die_with_parent, env=env))
    return procs


def stop(procs, timeout=10.0):
    """SIGTERM the processes, SIGKILL those still running after ``timeout`` seconds."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    deadline = time.monotonic() + timeout
    for p in procs:
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def run_embedded(coord, workers, log_level="WARNING"):
    """Evaluate ``coord``'s job on this machine: in-process (``workers == 0``) or through a router on a free
    loopback port and ``workers`` worker processes, all shut down at the end. Returns the status.
    """
    if workers == 0:
        return coord.run_in_process()
    import zenoh  # here, not at the top: in-process runs never need it

    namespace = check_namespace(f"run-{uuid.uuid4().hex[:8]}")
    router = None
    procs = []
    try:
        for attempt in range(3):
            port = free_port()
            try:
                router = start_router(port)
                break
            except RuntimeError:
                if attempt == 2:
                    raise
        endpoint = f"tcp/127.0.0.1:{port}"
        # a cluster key of this run alone: its workers' identities and its replies are authenticated, so that no
        # other process that reaches the loopback port can pose as a worker or as the coordinator
        keyring = Keyring(new_cluster_key())
        procs = start_workers(workers, endpoint, namespace, log_level, keyring)
        config = zenoh_config("client", [endpoint])
        with zenoh.open(config) as session:
            return coord.serve(session, Keys(namespace), keyring=keyring, zenoh_config=str(config))
    finally:
        stop(procs)
        if router is not None:
            stop([router])
