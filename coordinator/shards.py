"""Serve one namespace from several processes: the serve loop of a coordinator with cores to spare.

One serve loop (a Python thread) handles about 10,000 episodes per second with the CMA-ES in its process (18,000 of
its own CPU with engines); a namespace whose workers deliver more waits for it. With ``serve_processes = S > 1`` the
experiment's runs are split into S fixed shares (run i of the list of (space, run) goes to process i mod S) and each
share is served by a process of its own: its own Zenoh session, core, scheduler and CMA-ES strategies (those of its
runs, in that process), on the lease and results keys of its session (:mod:`protocol.keys`). The sessions form one
coordinator group that workers follow as one coordinator, asking its sessions for work in turn. The process that
started them (the *leader*) holds the output folder: it writes every completed generation the serve processes send
it to the one journal, shows the progress bar and writes the outputs at the end.

The results do not depend on S: a run's candidates depend only on its own rewards, every episode's reward only on its
weights, and the episodes checked by ``--verify`` only on the experiment's secret, so any S gives the same journal
records (in another order) and the same outputs; a job is resumed with any S (each process replays the journal
records of its runs). What is per process: leases, blame and verification (but a worker identity one process stops
trusting, the leader tells the others to stop trusting: :class:`coordinator.core.Distrusted`) and the counters
(summed in ``summary.json``).
"""
from __future__ import annotations

import logging
import multiprocessing
import signal
import threading
import time
import traceback
from dataclasses import dataclass, field
from multiprocessing.connection import wait as wait_for_connections

import numpy as np

from .engine import Observer
from .server import NamespaceBusy, ProblemUnsupported, Server
from .strategies import EngineFailed, one_blas_thread, start_with_one_blas_thread

__all__ = ["ServeProcesses", "ShardSpec", "partition", "serve_shard"]

log = logging.getLogger("approxik.coordinator")


def partition(keys, n):
    """Split the runs ``keys`` (a list of (space, run)) into at most ``n`` non-empty shares, ``keys[k::n]``."""
    keys = list(keys)
    return [share for share in (keys[k::n] for k in range(max(1, int(n)))) if share]


@dataclass
class ShardSpec:
    """What a serve process needs (plain data: it crosses a process boundary).

    Attributes
    ----------
    index : int
        The process's number (0 .. S - 1), named in messages.
    config : dict
        :meth:`coordinator.experiment.ExperimentConfig.to_dict`.
    runs : list of (str, int)
        The (space, run) keys this process serves.
    records : list of dict
        Journal records of these runs, in journal order (to replay).
    zenoh : str
        The Zenoh client configuration as JSON (``str(zenoh.Config)``).
    namespace, group : str
        The namespace and the coordinator group (the leader's Zenoh id).
    verify : float
    verify_secret : bytes
    scheduler : dict
        :class:`coordinator.scheduler.Scheduler` arguments.
    cluster_key : bytes or None
    hold_s, poll_s : float
    trajectories : bool
        Tasks ask for their trajectories (the leader records): each completed generation's best one goes up.
    """

    index: int
    config: dict
    runs: list
    records: list
    zenoh: str
    namespace: str
    group: str
    verify: float = 0.0
    verify_secret: bytes = b""
    scheduler: dict = field(default_factory=dict)
    cluster_key: bytes | None = None
    hold_s: float = 1.0
    poll_s: float = 0.05
    trajectories: bool = False


class _PipeJournal(Observer):
    """The journal of a serve process: every completed generation goes to the leader, with its run's best
    candidate so far and, when tasks return trajectories (the leader records), the trajectory of the generation's
    best candidate.
    """

    #: Seconds between two reports of the process's counters and live workers.
    REPORT_S = 0.5

    def __init__(self, conn, job):
        self.conn, self.job, self.engine = conn, job, None
        self._reported = 0.0
        self._trajectories = {}  # (space, run) -> {index: trajectory} of the current generation

    def episode(self, engine, key, reward, trajectory):
        if trajectory:
            self._trajectories.setdefault(key[:2], {})[key[3]] = trajectory

    def append(self, record):
        key = (record["space"], record["run"])
        best = self.job.runs[key].best_weights
        kept = self._trajectories.pop(key, {})
        index = int(np.argmax(record["rewards"]))
        trajectories = {index: kept[index]} if index in kept else {}
        report = None
        now = time.monotonic()
        if self.engine is not None and now - self._reported >= self.REPORT_S:
            self._reported = now
            report = self.report()
        self.conn.send(("record", record, best, report, trajectories))

    def report(self):
        core = self.engine.core
        return {"counters": core.summary_counters(), "workers": sorted(core.live_workers)[:10_000],
                "untrusted": sorted(core.untrusted)[:10_000], "episodes": core.episodes_this_process,
                "cpu_s": time.process_time()}


def serve_shard(spec, up, down):
    """The main function of a serve process: serve ``spec``'s runs until they are done or the leader says stop.

    ``up`` carries the messages to the leader: ``("ready", zid, cpu_s)``, ``("record", record, best, report,
    trajectories)``, and
    one last ``("finished", status, report)``, ``("busy", text)``, ``("unsupported", text)`` or ``("failed", text)``;
    ``down`` the leader's ``("distrust", identities)`` (caught by another serve process) and ``"stop"`` (its end,
    or the leader's death, stops the process too).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's Ctrl-C reaches the leader, which stops us
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    box = {}  # the Server, once it exists

    def listen():
        from .core import Distrusted

        try:
            while True:
                message = down.recv()
                if message == "stop":
                    break
                if message[0] == "distrust" and "server" in box:
                    for identity in message[1]:
                        box["server"].post(Distrusted(identity))
        except (EOFError, OSError):
            pass
        stop.set()

    threading.Thread(target=listen, name="leader", daemon=True).start()
    try:
        _serve(spec, up, stop, box)
    except BaseException:  # reported, not raised: the leader decides
        try:
            up.send(("failed", traceback.format_exc(limit=8)))
        except OSError:
            pass


def _serve(spec, up, stop, box):
    import zenoh

    from protocol import Keys
    from protocol.auth import Keyring

    from .engine import Engine
    from .experiment import ExperimentConfig, ExperimentJob
    from .scheduler import Scheduler

    config = ExperimentConfig.from_dict(spec.config)
    job = ExperimentJob(config, runs=[tuple(k) for k in spec.runs])
    try:
        with one_blas_thread():
            job.replay(spec.records)
        journal = _PipeJournal(up, job)
        engine = Engine(job, Scheduler(**spec.scheduler), journal=journal, verify=spec.verify,
                        verify_secret=spec.verify_secret, trajectories=spec.trajectories, observers=[journal])
        journal.engine = engine
        keyring = Keyring(spec.cluster_key) if spec.cluster_key is not None else None
        server = box["server"] = Server(engine, keyring)
        with zenoh.open(zenoh.Config.from_json5(spec.zenoh)) as session:
            up.send(("ready", str(session.zid()), time.process_time()))
            try:
                status = server.serve(session, Keys(spec.namespace), stop, spec.hold_s, spec.poll_s,
                                      group=spec.group)
            except NamespaceBusy as exc:
                up.send(("busy", str(exc)))
                return
            except ProblemUnsupported as exc:
                up.send(("unsupported", str(exc)))
                return
        up.send(("finished", status, journal.report()))
    finally:
        job.close()


class ServeProcesses:
    """The leader of a coordinator that serves one namespace from several processes (see the module).

    Parameters
    ----------
    coordinator : coordinator.service.Coordinator
        Its job (an :class:`coordinator.experiment.ExperimentJob`), output folder, scheduler, verify and engine (whose
        observers and episode count the leader keeps up to date).
    n : int
        Serve processes (at most one per run that is not complete).
    """

    #: Seconds the leader waits for its serve processes to end after a stop.
    STOP_S = 60.0

    def __init__(self, coordinator, n):
        self.coord = coordinator
        self.n = int(n)
        self.reports = {}  # process index -> its latest report
        self.sessions = {}  # process index -> the Zenoh id of its session, once it serves
        self.ready_at = None  # time.monotonic() when every serve process had opened its session
        self._ready_cpu = {}  # process index -> its CPU seconds when it started serving
        self._links = {}  # process index -> the pipe to it
        self.distrusted = set()  # identities a serve process stopped trusting (told to all the others)

    def serving_cpu_s(self):
        """CPU seconds the serve processes spent serving (after their start-up), by their latest reports."""
        return sum(r["cpu_s"] - self._ready_cpu.get(i, r["cpu_s"]) for i, r in self.reports.items())

    def counters(self):
        """The counters of every serve process, summed (their latest reports)."""
        total = {}
        for report in self.reports.values():
            for k, v in report["counters"].items():
                total[k] = total.get(k, 0) + int(v)
        return total

    def serve(self, session, keys, stop, zenoh_config, hold_s=1.0, poll_s=0.05, notice=None, keyring=None):
        """Serve the job from :attr:`n` processes until it is done or ``stop`` is set; "done" or "interrupted".

        ``session`` is the leader's (to check that no other coordinator serves the namespace; its Zenoh id names
        the group); ``zenoh_config`` the configuration the serve processes open their sessions with.
        """
        coord = self.coord
        job, engine = coord.experiment, coord.engine
        group = str(session.zid())
        others = Server.live_coordinators(session, keys, keyring, group=group)
        if others:
            raise NamespaceBusy(f"another coordinator (Zenoh id {others[0]}) is serving namespace "
                                f"{keys.namespace!r}; choose another --namespace or wait for it to end")
        open_runs = [key for key, state in job.runs.items() if not state.done]
        shares = partition(open_runs, self.n)
        if not shares:
            return "done"
        scheduler = engine.scheduler
        options = scheduler.settings()
        records = coord.folder.records
        ctx = multiprocessing.get_context("spawn")
        links = {}  # up connection -> (index, process, down connection)
        text = zenoh_config if isinstance(zenoh_config, str) else str(zenoh_config)
        try:
            for index, share in enumerate(shares):
                mine = set(share)
                spec = ShardSpec(index, job.config.to_dict(), [list(k) for k in share],
                                 [r for r in records if (r["space"], r["run"]) in mine], text, keys.namespace, group,
                                 engine.verify, bytes(self.coord.folder.verify_secret), options,
                                 None if keyring is None else keyring.cluster_key, hold_s, poll_s,
                                 engine.core.trajectories)
                up_r, up_w = ctx.Pipe(duplex=False)
                down_r, down_w = ctx.Pipe(duplex=False)
                process = ctx.Process(target=serve_shard, args=(spec, up_w, down_r), daemon=True,
                                      name=f"approxik-serve-{index}")
                start_with_one_blas_thread(process)
                up_w.close()
                down_r.close()
                links[up_r] = (index, process, down_w)
                self._links[index] = down_w
            return self._lead(links, stop, notice)
        finally:
            self._stop(links)

    def _lead(self, links, stop, notice):
        engine = self.coord.engine
        open_links = dict(links)
        statuses, failure, told = {}, None, False
        alone_since = time.monotonic()
        while open_links:
            if (stop.is_set() or failure is not None) and not told:
                told = True
                self._tell_stop(open_links)
            for conn in wait_for_connections(list(open_links), timeout=0.2):
                index, process, _ = open_links[conn]
                try:
                    message = conn.recv()
                except (EOFError, OSError):
                    del open_links[conn]
                    if index not in statuses:
                        process.join(5.0)
                        failure = failure or EngineFailed(f"serve process {index} ended without finishing "
                                                          f"(exit code {process.exitcode})")
                    continue
                kind = message[0]
                if kind == "ready":
                    self.sessions[index] = message[1]
                    self._ready_cpu[index] = message[2]
                    if len(self.sessions) == len(links):
                        self.ready_at = time.monotonic()
                elif kind == "record":
                    _, record, best, report, trajectories = message
                    try:
                        engine.book(record, best, trajectories)
                    except Exception as exc:  # a disk error: every serve process stops, the error is raised
                        failure = failure or exc
                    if report is not None:
                        self._report(index, report)
                elif kind == "finished":
                    statuses[index] = message[1]
                    self._report(index, message[2])
                elif kind == "busy":
                    statuses[index] = "busy"
                    failure = failure or NamespaceBusy(message[1])
                elif kind == "unsupported":
                    statuses[index] = "unsupported"
                    failure = failure or ProblemUnsupported(message[1])
                elif kind == "failed":
                    statuses[index] = "failed"
                    failure = failure or EngineFailed(f"serve process {index} failed: {message[1].strip()}")
            if engine.live_workers:
                alone_since = None
            elif alone_since is None:
                alone_since = time.monotonic()
            elif notice is not None and time.monotonic() - alone_since >= engine.core.NOTICE_S:
                alone_since = time.monotonic()
                notice(f"waiting for workers in namespace {engine.core.namespace or ''}".rstrip())
        if failure is not None:
            if isinstance(failure, NamespaceBusy) and engine.episodes_this_process:
                # another coordinator started beside the first serve processes: keep what they did for a resume
                raise EngineFailed(f"{failure}; the serve processes stopped") from None
            raise failure
        return "done" if all(s == "done" for s in statuses.values()) and self.coord.experiment.done else "interrupted"

    def _report(self, index, report):
        self.reports[index] = report
        caught = set(report.get("untrusted", ())) - self.distrusted
        if caught:  # what one serve process caught, the others stop trusting too
            self.distrusted |= caught
            self.coord.engine.core.untrusted |= caught
            for other, down in self._links.items():
                if other != index:
                    try:
                        down.send(("distrust", sorted(caught)))
                    except OSError:  # it has ended
                        pass
        workers = set()
        for r in self.reports.values():
            workers.update(r["workers"])
        self.coord.engine.core.live_workers = workers

    @staticmethod
    def _tell_stop(links):
        for _, _, down in links.values():
            try:
                down.send("stop")
            except OSError:
                pass

    def _stop(self, links):
        """Stop every serve process still running (a stop, then SIGTERM, then SIGKILL) and close the pipes."""
        self._tell_stop(links)
        deadline = time.monotonic() + self.STOP_S
        for _, process, _ in links.values():
            process.join(max(0.1, deadline - time.monotonic()))
        for _, process, _ in links.values():
            if process.is_alive():
                process.terminate()
                process.join(10.0)
            if process.is_alive():
                process.kill()
                process.join(5.0)
        for conn, (_, _, down) in links.items():
            conn.close()
            down.close()
