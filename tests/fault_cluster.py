"""A small cluster of separate processes for fault injection: a router, coordinators and (faulty) workers on
loopback, a TCP relay whose link can be cut, and the checks every fault scenario makes.

Used by ``tests/test_faults.py`` and ``benchmarks/faults.py``.
"""
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pyarrow.parquet as pq

try:
    from conftest import free_port, wait_for, wait_for_workers
except ImportError:  # imported by benchmarks/faults.py, outside pytest
    from tests.conftest import free_port, wait_for, wait_for_workers

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FAULT_WORKER = os.path.join(ROOT, "tests", "fault_worker.py")
#: The router drops a session it has not heard from for this long [s] (Zenoh's default lease).
ROUTER_DROP_S = 10.0


class Relay:
    """A TCP relay from a local port to ``upstream`` (a port on 127.0.0.1). While :meth:`partition` holds, nothing
    passes in either direction and no connection is accepted, but no socket is closed: a network partition as a
    router sees it (silence, then its lease runs out).
    """

    def __init__(self, upstream):
        self.upstream = upstream
        self.cut = threading.Event()
        self._closed = threading.Event()
        self._listener = socket.create_server(("127.0.0.1", 0))
        self._listener.settimeout(0.1)
        self.port = self._listener.getsockname()[1]
        self._sockets = []
        threading.Thread(target=self._accept, daemon=True).start()

    @property
    def endpoint(self):
        return f"tcp/127.0.0.1:{self.port}"

    def _accept(self):
        while not self._closed.is_set():
            if self.cut.is_set():
                time.sleep(0.05)
                continue
            try:
                down, _ = self._listener.accept()
            except (TimeoutError, OSError):
                continue
            try:
                up = socket.create_connection(("127.0.0.1", self.upstream), timeout=5.0)
            except OSError:
                down.close()
                continue
            up.settimeout(None)
            self._sockets += [down, up]
            for src, dst in ((down, up), (up, down)):
                threading.Thread(target=self._pump, args=(src, dst), daemon=True).start()

    def _hold(self):
        """Wait while the link is cut: TCP delivers the held bytes late, or the peer gives up."""
        while self.cut.is_set() and not self._closed.is_set():
            time.sleep(0.05)

    def _pump(self, src, dst):
        try:
            while not self._closed.is_set():
                self._hold()
                data = src.recv(65536)
                if not data:
                    break
                self._hold()
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()

    def partition(self, seconds):
        """Cut the link for ``seconds``."""
        self.cut.set()
        time.sleep(seconds)  # the fault's duration, not a wait for an event
        self.cut.clear()

    def close(self):
        self._closed.set()
        self._listener.close()
        for s in self._sockets:
            try:
                s.close()
            except OSError:
                pass


class Cluster:
    """Processes of one fault scenario, stopped by :meth:`close` (or ``with``)."""

    def __init__(self, folder):
        self.folder = str(folder)
        self.port = free_port()
        self.procs = []
        self.router = None
        self.relay = None
        self.env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""),
                        OPENBLAS_NUM_THREADS="1")
        self.start_router()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @property
    def endpoint(self):
        return f"tcp/127.0.0.1:{self.port}"

    def _spawn(self, args, log):
        out = open(os.path.join(self.folder, log), "ab")
        p = subprocess.Popen([sys.executable, *args], cwd=ROOT, env=self.env, start_new_session=True, stdout=out,
                             stderr=subprocess.STDOUT)
        out.close()
        p.log = os.path.join(self.folder, log)
        self.procs.append(p)
        return p

    def start_router(self):
        """Start the router on this cluster's port (again, after :meth:`kill_router`) and wait until it listens."""
        self.router = self._spawn(["-m", "coordinator.router", "--listen", self.endpoint], "router.log")
        assert wait_for(lambda: "listening" in open(self.router.log).read() or self.router.poll() is not None,
                        timeout=120), "the router did not start"
        assert self.router.poll() is None, open(self.router.log).read()[-2000:]

    def kill_router(self):
        self.router.send_signal(signal.SIGKILL)
        self.router.wait()
        with open(self.router.log, "a") as f:
            f.write("--- killed ---\n")

    def restart_router(self):
        self.kill_router()
        # the port is free again once the kernel has closed the listening socket
        assert wait_for(lambda: self._port_free(), timeout=60)
        self.start_router()

    def _port_free(self):
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(("127.0.0.1", self.port))
                return True
            except OSError:
                return False

    def start_relay(self):
        self.relay = Relay(self.port)
        return self.relay.endpoint

    def coordinator(self, namespace, out, args, log=None):
        """``approxik coordinator`` for an experiment in ``out`` (a folder name inside this cluster's folder)."""
        out = os.path.join(self.folder, out)
        p = self._spawn(["-m", "coordinator", "coordinator", "--connect", self.endpoint, "--namespace", namespace,
                         "--out", out, "--no-progress", "--no-recording", *args], log or f"coordinator-{namespace}.log")
        p.out = out
        return p

    def worker(self, worker_id, namespaces, fault=(), endpoint=None):
        """A worker (through :mod:`fault_worker` with ``fault`` options) serving ``namespaces`` (a list)."""
        return self._spawn([FAULT_WORKER, *fault, "--", "--connect", endpoint or self.endpoint, "--namespace",
                            ",".join(namespaces), "--id", worker_id, "--log-level", "info"],
                           f"worker-{worker_id}.log")

    def close(self):
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGCONT)
                except OSError:
                    pass
                p.terminate()
        for p in self.procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        if self.relay is not None:
            self.relay.close()


def generations(out):
    """Generations journaled so far in the experiment folder ``out`` (0 while there is no journal)."""
    from coordinator.journal import scan_journal

    path = os.path.join(out, "checkpoint.journal")
    if not os.path.exists(path):
        return 0
    try:
        records = scan_journal(path)[0]
    except Exception:
        return 0
    return sum(1 for r in records if "generation" in r and "process" not in r and not r.get("header"))


def failed_episodes(table):
    """The (space, run, generation, candidate) of the episodes of an episodes table that did not end ok."""
    keys = zip(table["space"], table["run"], table["generation"], table["candidate"])
    return {k for k, status in zip(keys, table["status"]) if status != "ok"}


def results(out):
    """(episodes table as a dict of columns, summary.json) of a finished experiment folder."""
    table = pq.read_table(os.path.join(out, "episodes.parquet")).to_pydict()
    with open(os.path.join(out, "summary.json")) as f:
        return table, json.load(f)


def expected_rewards(cfg, folder, poison=None):
    """Rewards of ``cfg`` evaluated in this process (the reference for bit-identity); with ``poison`` (an episode
    key) that episode fails every attempt, as it does on the workers.
    """
    import coordinator.engine as engine
    from coordinator.service import Coordinator
    from protocol import STATUS_ERROR, Result

    real = engine.evaluate_locally

    def evaluate(problem, task, worker):
        if poison is not None and tuple(task.key) == tuple(poison):
            return Result(task.experiment, task.space, task.run, task.generation, task.index, task.attempt,
                          STATUS_ERROR, 0.0, "poison", worker, 0.0, {})
        return real(problem, task, worker)

    engine.evaluate_locally = evaluate
    try:
        coord = Coordinator(cfg, str(folder), progress=False)
        coord.finish(coord.run_in_process())
    finally:
        engine.evaluate_locally = real
    return pq.read_table(os.path.join(str(folder), "episodes.parquet")).to_pydict()


# --- the scenarios -----------------------------------------------------------------------------------------------
#: The experiment every scenario runs (30 generations of 21 in each space, a few seconds of work).
PROBLEM, SPACES, RUNS, EPISODES = "viapoint", ("joint", "cartesian-approx"), 1, 630
#: The episode the poison scenarios crash on.
POISON = ("joint", 0, 3, 5)
#: Seconds a freeze or a partition lasts: longer than the router's lease, so that sessions are dropped.
FAULT_S = ROUTER_DROP_S + 3.0


def config(max_attempts=1):
    from coordinator.experiment import ExperimentConfig

    return ExperimentConfig(problem=PROBLEM, spaces=list(SPACES), runs=RUNS, episodes=EPISODES,
                            max_attempts=max_attempts)


def _experiment_args(max_attempts, extra=()):
    args = ["--problem", PROBLEM, "--runs", str(RUNS), "--episodes", str(EPISODES), "--max-attempts",
            str(max_attempts), *extra]
    for space in SPACES:
        args += ["--space", space]
    return args


def _at_generation(proc, n, timeout=300.0):
    """Wait until ``proc``'s experiment has journaled ``n`` generations (False if it ended first)."""
    assert wait_for(lambda: generations(proc.out) >= n or proc.poll() is not None, timeout=timeout), \
        f"no progress: {open(proc.log).read()[-3000:]}"
    return proc.poll() is None


def _finish(proc, timeout=600.0):
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"the coordinator did not finish: {open(proc.log).read()[-3000:]}") from None


class _Supervisor:
    """Restarts the workers that die (a crash-looping deployment), each under a new id, up to ``limit`` times."""

    def __init__(self, cluster, namespaces, fault=(), limit=12):
        self.cluster, self.namespaces, self.fault, self.limit = cluster, namespaces, fault, limit
        self.deaths = 0
        self.live = {}

    def start(self, worker_id):
        self.live[worker_id] = self.cluster.worker(worker_id, self.namespaces, self.fault)

    def poll(self):
        for wid, p in list(self.live.items()):
            if p.poll() is not None:
                del self.live[wid]
                self.deaths += 1
                if self.deaths <= self.limit:
                    self.start(f"{wid.split('-')[0]}-{self.deaths}")


def run_scenario(name, folder, max_attempts=1):
    """Run fault scenario ``name`` in ``folder``; returns a dict: ``rc`` (the coordinator's exit code), ``wall``
    (seconds from the coordinator's start to its end), ``out`` (the experiment folder; a list for two
    namespaces), ``workers`` (the worker processes) and scenario facts.
    """
    os.makedirs(folder, exist_ok=True)
    with Cluster(folder) as c:
        facts = {}
        if name == "two namespaces":
            ws = [c.worker(w, ["fa", "fb"]) for w in ("w0", "w1")]
            t0 = time.monotonic()
            coords = [c.coordinator(ns, f"out-{ns}", _experiment_args(max_attempts)) for ns in ("fa", "fb")]
            if _at_generation(coords[0], 6):
                ws[0].send_signal(signal.SIGKILL)  # it held leases of both experiments
                facts["killed"] = True
                ws.append(c.worker("w2", ["fa", "fb"]))
            rcs = [_finish(p) for p in coords]
            return dict(facts, rc=max(rcs), wall=time.monotonic() - t0, out=[p.out for p in coords], workers=ws)
        extra = []
        if name.startswith("poison"):
            extra = ["--lease-timeout", "10"] + (["--batch", "8"] if "batch" in name else [])
        fault_free = ("clean", "router restart", "graceful stop", "straggler", "two namespaces")
        n_workers = 2 if name in fault_free or name.startswith("poison") else 1
        endpoint = c.start_relay() if name == "partition" else None
        workers = []
        supervisor = None
        if name.startswith("poison"):
            supervisor = _Supervisor(c, ["f"], ["--poison", "/".join(map(str, POISON))])
            for i in range(n_workers):
                supervisor.start(f"w{i}")
        elif name == "young kills":
            # the steady worker takes 10 ms more per task, so that the experiment outlasts six young workers
            workers.append(c.worker("w0", ["f"], ["--slow-after", "0", "--slow-s", "0.01"]))
        else:
            for i in range(n_workers):
                fault = ["--slow-after", "300"] if name == "straggler" and i == 1 else []
                workers.append(c.worker(f"w{i}", ["f"], fault, endpoint=endpoint))
        t0 = time.monotonic()
        coord = c.coordinator("f", "out", _experiment_args(max_attempts, extra))
        if name == "router restart":
            for n in (4, 12):
                if _at_generation(coord, n):
                    c.restart_router()
                    facts["restarts"] = facts.get("restarts", 0) + 1
        elif name in ("worker frozen", "coordinator frozen"):
            target = workers[0] if name == "worker frozen" else coord
            if name == "worker frozen":
                wait_for_workers(c.endpoint, "f", ["w0"])  # frozen while it serves, not while it starts
            if _at_generation(coord, 6):
                target.send_signal(signal.SIGSTOP)
                time.sleep(FAULT_S)  # the fault's duration
                target.send_signal(signal.SIGCONT)
                facts["frozen"] = True
        elif name == "partition":
            if _at_generation(coord, 6):
                c.relay.partition(FAULT_S)
                facts["partitioned"] = True
        elif name == "graceful stop":
            # stopped while it serves: a worker stopped before it reached the router exits 130 by design, and the
            # other worker can reach generation 6 while this one still loads its kernels
            wait_for_workers(c.endpoint, "f", ["w0"])
            if _at_generation(coord, 6):
                workers[0].send_signal(signal.SIGTERM)
                facts["stop_rc"] = workers[0].wait(120)
        elif name == "young kills":
            kills = 0
            for task in (1, 2, 3, 1, 2, 3):
                if coord.poll() is not None:
                    break
                young = c.worker(f"young{kills}", ["f"], ["--die-at-task", str(task)])
                workers.append(young)
                while young.poll() is None and coord.poll() is None:
                    time.sleep(0.05)  # until it has killed itself (or the experiment is over)
                kills += young.returncode == -signal.SIGKILL
            facts["kills"] = kills
        if supervisor is not None:
            while coord.poll() is None:
                supervisor.poll()
                time.sleep(0.05)
            facts["deaths"] = supervisor.deaths
            workers = list(supervisor.live.values())
        rc = _finish(coord)
        return dict(facts, rc=rc, wall=time.monotonic() - t0, out=coord.out, workers=workers)


def check(name, out, expected, poison=None):
    """What every scenario asserts: the experiment finished, no healthy episode failed (only ``poison``, if given),
    and the rewards equal ``expected`` (the in-process rewards) bit for bit. Returns (table, summary).
    """
    table, summary = results(out)
    assert summary["status"] == "done", summary
    failed = failed_episodes(table)
    assert failed == ({tuple(poison)} if poison else set()), f"{name}: failed episodes {sorted(failed)}"
    assert table["reward"] == expected["reward"], f"{name}: rewards differ from the in-process run"
    return table, summary
