"""A stateless rollout worker: ask the coordinator for a lease, evaluate its tasks, return the results.

The worker announces itself with a Zenoh liveliness token, so the coordinator re-queues its leases at once if it
dies. It follows one coordinator: the one whose liveliness token it saw first (or the one given by
``--coordinator``), and takes leases and acknowledgements only from the replies of that coordinator's sessions. A
coordinator may serve from several sessions (serve processes, each with its own runs): the worker asks them for work
in turn and returns each lease's results to the session that granted it. It rebuilds problems
from the specs in the tasks (caching them by a digest it computes itself), can join or leave at any time and serves
one experiment after another. Given several namespaces (``--namespace a,b,c``: the experiments of a study, one
coordinator each) it serves them all, asking them for work in turn; a namespace that has no work for it is asked
again only after the others. A malformed or invalid task is answered with an error result and the worker keeps
serving. SIGINT/SIGTERM/SIGHUP finish the work the worker holds (the lease it evaluates and the one it prefetched,
up to :attr:`Worker.DRAIN_S` seconds of it; a task still running then is stopped and handed back), deliver the
results and close the session, so that leaving costs no episode an attempt.

With a credential of the cluster key (``--credential FILE``, or the text in ``$APPROXIK_CREDENTIAL``; see
:mod:`protocol.auth`) every request is sealed with it, the worker's identity is the credential's, and the worker
accepts only replies sealed for it: it follows whichever coordinator holds the cluster key, never a token alone.
Each task runs under a CPU budget (``--task-cpu-seconds``): past it, the task is stopped and answered with an error.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import queue
import re
import secrets
import signal
import socket
import sys
import threading
import time
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor

import zenoh

import protocol
from protocol import (
    STATUS_ERROR,
    STATUS_OK,
    STATUS_RELEASED,
    STATUS_UNSUPPORTED,
    Keys,
    Lease,
    ProtocolError,
    Result,
    ResultBatch,
    Wait,
    WorkRequest,
)
from protocol.auth import Credential, open_reply, read_credential, seal_request
from protocol.cli import (
    CommandParser,
    ExitCode,
    add_log_argument,
    add_zenoh_arguments,
    check_zenoh_arguments,
    exit_codes_epilog,
    fail,
    install_stop_handlers,
    setup_logging,
)
from protocol.session import SessionInterrupted, SessionRefused, open_session_waiting

__all__ = ["Worker", "build_parser", "main", "served_namespaces", "warm_up"]

log = logging.getLogger("approxik.worker")


def default_worker_id():
    """``<hostname>-<pid>`` reduced to the characters allowed in a key chunk."""
    return re.sub(r"[^A-Za-z0-9_.\-]", "-", f"{socket.gethostname()}-{os.getpid()}")


def served_namespaces(keys, coordinator=None):
    """The namespaces a worker serves (a :class:`protocol.Keys` or a list of them) as a list; raises ValueError
    unless they are distinct and, for a worker pinned to one coordinator, a single one.
    """
    keys = list(keys) if isinstance(keys, (list, tuple)) else [keys]
    names = [k.namespace for k in keys]
    if not keys or len(set(names)) != len(names):
        raise ValueError(f"Expected one or more distinct namespaces, got {','.join(names)!r}")
    if coordinator is not None and len(keys) > 1:
        raise ValueError("--coordinator serves one coordinator in one namespace: give a single --namespace with it")
    return keys


class TaskStopped(BaseException):
    """Raised inside a task's evaluation: it ran past its CPU budget, or the worker was stopped during it.

    A BaseException, so that the problem code's own ``except Exception`` does not swallow it.
    """


class _Namespace:
    """What a worker knows of one namespace: its keys, the live coordinators (group -> the Zenoh ids of its
    sessions, both in the order they appeared) and until when each session is skipped (monotonic seconds; it had no
    work the last time).
    """

    def __init__(self, keys):
        self.keys = keys
        self.coordinators: OrderedDict = OrderedDict()
        self.idle_until: dict = {}
        self.failures: dict = {}  # Zenoh id -> lease requests in a row it did not answer (with a reply that opens)


class Worker:
    """The worker loop on an open Zenoh session.

    Parameters
    ----------
    session : zenoh.Session
    keys : protocol.Keys or list of protocol.Keys
        The namespace(s) served.
    worker_id : str
    max_tasks : int
        Largest lease to accept.
    cache_size : int
        Built problems kept (by spec digest).
    coordinator : str, optional
        Serve only the coordinator with this Zenoh session id (one namespace only).
    credential : protocol.auth.Credential, optional
        Seal requests with it and accept only replies sealed for it.
    task_cpu_seconds : float, optional
        CPU budget of one task [s] (None: none).
    """

    #: Seconds a namespace without work for this worker is skipped while another one is served.
    IDLE_S = 2.0
    #: Seconds a session of a coordinator with several sessions is skipped after it had no work, while another one
    #: of them may have (its runs wait for results the other workers hold; a fraction of a generation).
    SESSION_IDLE_S = 0.25
    #: Longest time a session that did not answer (or, with a credential, whose replies did not open) is skipped
    #: while others are there [s]; the first time 1 s, doubled each time after.
    UNANSWERED_MAX_S = 60.0
    #: Seconds of work a stopped worker still does (of the lease it evaluates and the one it prefetched); a task
    #: running then is stopped, and it and the rest are handed back (released, charged nothing), so that the
    #: worker leaves within a second holding nothing.
    DRAIN_S = 0.5

    def __init__(self, session, keys, worker_id, max_tasks=256, cache_size=16, coordinator=None, credential=None,
                 task_cpu_seconds=None):
        self.session = session
        self.credential = credential
        self.task_cpu_seconds = None if task_cpu_seconds is None else float(task_cpu_seconds)
        # the last chunk of the liveliness token: with a credential a random one, named only in sealed requests
        self.alive = worker_id if credential is None else f"{worker_id[:100]}-{secrets.token_hex(8)}"
        self._running = False  # a task is being evaluated (the stop timer and the CPU budget interrupt only then)
        self._drained = threading.Event()  # stopped, and DRAIN_S has passed: hand every task back
        self._timer_lock = threading.Lock()  # the stop timer is set only while run() is serving
        self._serving = False
        self.namespaces = [_Namespace(k) for k in served_namespaces(keys, coordinator)]
        self._turn = 0  # the namespace asked first for the next lease
        self.worker_id = protocol.check_namespace(worker_id)
        self.max_tasks = max(1, min(int(max_tasks), protocol.messages.MAX_TASKS))
        self.cache_size = cache_size
        self._problems = OrderedDict()
        self._unsupported: set = set()  # reasons already logged (a plug-in this installation lacks)
        self._last_spec = (None, None)  # (spec object, its digest): the tasks of a lease share one spec object
        self.stop = threading.Event()
        self._wake = threading.Event()
        self.seconds_per_task = 0.0
        self.evaluated = 0
        self.rollout_cpu = 0.0  # CPU seconds of the evaluating thread inside evaluate()
        self.pinned = coordinator
        self.foreign_replies = 0
        self._signals = False

    # -- the coordinator this worker follows ----------------------------------------------------------------------
    def _on_coordinator(self, ns, sample):
        group, zid = Keys.coordinator_of(sample.key_expr)
        if sample.kind == zenoh.SampleKind.PUT:
            sessions = ns.coordinators.setdefault(group, OrderedDict())
            if zid not in sessions:
                sessions[zid] = True
                ns.idle_until[zid] = 0.0
                self._wake.set()
                if self.followed(ns) == group and len(sessions) == 1:
                    log.info("following coordinator %s in namespace %s", group, ns.keys.namespace)
        else:
            sessions = ns.coordinators.get(group)
            if sessions is not None:
                sessions.pop(zid, None)
                if not sessions:
                    ns.coordinators.pop(group, None)
            ns.idle_until.pop(zid, None)
            ns.failures.pop(zid, None)

    def followed(self, ns=None):
        """The group (see :mod:`protocol.keys`) of the coordinator whose replies this worker accepts in namespace
        ``ns`` (default: the first), None while there is none.
        """
        ns = ns or self.namespaces[0]
        if self.pinned is not None:
            return self.pinned if self.pinned in ns.coordinators else None
        live = tuple(ns.coordinators)  # one step: a liveliness callback may change the dict from another thread
        return live[0] if live else None  # (with a credential: any, the seal of its replies decides)

    def sessions(self, ns=None):
        """The Zenoh ids of the followed coordinator's sessions in namespace ``ns`` (default: the first)."""
        ns = ns or self.namespaces[0]
        group = self.followed(ns)
        return tuple(ns.coordinators.get(group, ())) if group is not None else ()

    # -- evaluation -----------------------------------------------------------------------------------------------
    def _digest(self, spec):
        if self._last_spec[0] is not spec:
            text = json.dumps(spec, sort_keys=True, separators=(",", ":"))
            self._last_spec = (spec, hashlib.sha256(text.encode()).hexdigest())
        return self._last_spec[1]

    def _problem(self, task):
        import approxik  # here, not at the top: it takes over half a second, which `--help` need not wait for

        key = self._digest(task.spec)  # never the sender's spec_key: a wrong key must not poison the cache
        p = self._problems.get(key)
        if p is None:
            p = approxik.problem_from_spec(task.spec)
            self._problems[key] = p
            while len(self._problems) > self.cache_size:
                self._problems.popitem(last=False)
        else:
            self._problems.move_to_end(key)
        return p

    def _interrupt(self, signum, frame):
        """SIGVTALRM (the task's CPU budget) or SIGALRM (drained): stop the running task."""
        if signum == signal.SIGALRM:
            self._drained.set()
        if self._running:
            self._running = False
            raise TaskStopped("cpu" if signum == signal.SIGVTALRM else "stopped")

    def evaluate(self, task):
        """Run one task; never raises (errors become error results; a task past its CPU budget, or running when
        the worker was stopped and drained, is stopped: an error, or handed back with status ``released``).
        """
        if self._drained.is_set():
            return self._result(task, STATUS_RELEASED, 0.0, "the worker was stopped", 0.0)
        t0 = time.perf_counter()
        c0 = time.thread_time()
        try:
            try:
                self._running = True
                if self.task_cpu_seconds and self._signals:
                    signal.setitimer(signal.ITIMER_VIRTUAL, self.task_cpu_seconds)
                status, reward, error, trajectory = self._rollout(task)
            finally:
                self._running = False
                if self.task_cpu_seconds and self._signals:
                    signal.setitimer(signal.ITIMER_VIRTUAL, 0.0)
        except TaskStopped as exc:  # (also one that arrived just as the task ended)
            self._problems.pop(self._digest(task.spec), None)  # stopped in the middle: build it afresh next time
            if exc.args[0] == "cpu":
                status, reward, trajectory = STATUS_ERROR, 0.0, {}
                error = (f"TaskCPUBudget: the task used more than {self.task_cpu_seconds:g} s of CPU (the worker's "
                         "--task-cpu-seconds)")
                log.warning("task %s stopped: %s", task.key, error)
            else:
                status, reward, error, trajectory = STATUS_RELEASED, 0.0, "the worker was stopped", {}
        dt = time.perf_counter() - t0
        self.rollout_cpu += time.thread_time() - c0
        if status != STATUS_RELEASED:
            self.evaluated += 1
            # running average of the evaluation time, for the coordinator's batch sizes
            self.seconds_per_task = dt if self.seconds_per_task == 0 else 0.8 * self.seconds_per_task + 0.2 * dt
        return self._result(task, status, reward, error, dt, trajectory)

    def _result(self, task, status, reward, error, seconds, trajectory=None):
        return Result(task.experiment, task.space, task.run, task.generation, task.index, task.attempt, status,
                      reward, error, self.worker_id, seconds, trajectory or {})

    def _rollout(self, task):
        """(status, reward, error, trajectory) of one task."""
        trajectory = {}
        try:
            problem = self._problem(task)
            if task.trajectory:  # the same reward as evaluate(), plus what the recording shows
                rollout = problem.rollout(task.weights)
                reward, trajectory = float(rollout.reward), problem.trajectory(rollout)
            else:
                reward = float(problem.evaluate(task.weights))
            status, error = STATUS_OK, ""
        except Exception as exc:  # a bad spec or a crash inside the rollout: report it, keep serving
            from approxik.problems import ProblemNotInstalled  # loaded with the problem

            reward, error, trajectory = 0.0, f"{type(exc).__name__}: {exc}", {}
            if isinstance(exc, ProblemNotInstalled):
                status = STATUS_UNSUPPORTED
                self.warn_unsupported(str(exc))
            else:
                status = STATUS_ERROR
                log.warning("task %s failed: %s", task.key, error)
        return status, reward, error, trajectory

    def warn_unsupported(self, text):
        """Say once per reason that this worker cannot run a problem it was given (a plug-in it lacks)."""
        if text not in self._unsupported and len(self._unsupported) < 64:
            self._unsupported.add(text)
            log.error("cannot run a leased problem: %s", text)

    def _error_result(self, exc):
        """The error result answering an :class:`protocol.InvalidTask`, or None when its episode is unknown."""
        if exc.key is None:
            return None  # not even the task's identity is readable; the lease will expire
        status = STATUS_UNSUPPORTED if exc.unsupported else STATUS_ERROR
        if exc.unsupported:
            self.warn_unsupported(str(exc))
        return Result(exc.experiment or "", *exc.key, exc.attempt or 0, status, 0.0,
                      f"{type(exc).__name__}: {exc}", self.worker_id, 0.0)

    # -- messaging ------------------------------------------------------------------------------------------------
    def _get(self, zid, key, message, timeout):
        """The reply of coordinator session ``zid`` to ``message`` on ``key`` (sealed with the credential, if any):
        (its bytes, None), (None, error text) or (None, "no coordinator"). Without a credential that session
        answers; with one, a reply counts only if it opens (sealed for this very request). Every other reply is
        ignored and counted.
        """
        nonce = None
        if self.credential is None:
            payload = protocol.encode(message)
        else:
            payload, nonce = seal_request(self.credential, message)
        replies = self.session.get(key, payload=payload, timeout=timeout, target=zenoh.QueryTarget.ALL,
                                   consolidation=zenoh.ConsolidationMode.NONE)
        error = None
        for reply in replies:
            try:
                source = str(reply.replier_id.zid) if reply.replier_id is not None else None
            except AttributeError:  # pragma: no cover - other zenoh versions
                source = None
            if nonce is None and source != zid:
                self._foreign(f"sessions other than coordinator {zid}", source)
                continue
            if reply.ok is None:  # an error text proves nothing about its sender: kept only if nothing opens
                error = reply.err.payload.to_bytes().decode(errors="replace")[:500]
                if nonce is None:
                    return None, error
                continue
            data = reply.ok.payload.to_bytes()
            if nonce is None:
                return data, None
            try:
                return open_reply(self.credential, nonce, data), None
            except ProtocolError:  # an impostor's, or a reply to another request
                self._foreign("sessions that do not hold the cluster key", source)
        return None, error or "no coordinator"

    def _foreign(self, what, source):
        self.foreign_replies += 1
        if self.foreign_replies in (1, 10, 100, 1000):
            log.warning("ignored %d replies from %s (latest from %s)", self.foreign_replies, what, source)

    def _sleep(self, seconds):
        """Wait ``seconds``, or less: until a stop, or until a coordinator appears (its first work goes to whoever
        asks first, so a worker backing off must not sleep through it).
        """
        deadline = time.monotonic() + seconds
        while not self.stop.is_set() and not self._wake.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                break
            self._wake.wait(min(left, 0.05))
        self._wake.clear()

    def _send_results(self, ns, zid, lease, results):
        lease_id, token = lease
        batch = ResultBatch(self.worker_id, lease_id, results, token)
        # (a sealed message wraps the batch's bytes: leave room for the seal)
        if len(protocol.encode(batch)) > protocol.MAX_MESSAGE_BYTES - 4096 and len(results) > 1:
            # trajectories make results large: a big lease's results go in several batches the coordinator accepts
            half = len(results) // 2
            return (self._send_results(ns, zid, lease, results[:half])
                    & self._send_results(ns, zid, lease, results[half:]))
        for attempt in range(5):
            data, err = self._get(zid, ns.keys.results(zid), batch, timeout=10.0)
            if data is not None:
                try:
                    protocol.decode(data, expect=protocol.Ack)
                    return True
                except ProtocolError as exc:
                    log.warning("bad ack: %s", exc)
                    return False
            log.debug("results of lease %d not acknowledged (%s); retrying", lease_id, err)
            self._sleep(min(2.0, 0.2 * 2**attempt))
        log.warning("dropped the %d result(s) of lease %d: not acknowledged after 5 sends (%s); the coordinator "
                    "re-queues them when the lease expires", len(results), lease_id, err)
        return False

    def _targets(self):
        """Every (namespace, session) this worker may ask for work: the followed coordinator's sessions of each
        namespace; with a credential (and no ``--coordinator``) every announced session, since only the replies
        of a holder of the cluster key open (a token alone must not make the worker follow an impostor).
        """
        if self.credential is None or self.pinned is not None:
            return [(ns, zid) for ns in self.namespaces for zid in self.sessions(ns)]
        return [(ns, zid) for ns in self.namespaces for group in tuple(ns.coordinators)
                for zid in tuple(ns.coordinators.get(group, ()))]

    def _next_target(self):
        """(namespace, session) to ask for work next, and whether another one may have work now: in turn among the
        followed coordinators' sessions, skipping those that had no work (for :attr:`IDLE_S`, or
        :attr:`SESSION_IDLE_S` for one of several sessions of a namespace) while another one may have; None when no
        namespace has a coordinator.
        """
        now = time.monotonic()
        targets = self._targets()
        if not targets:
            return None, False
        n = len(targets)
        order = [targets[(self._turn + i) % n] for i in range(n)]
        ready = [t for t in order if t[0].idle_until.get(t[1], 0.0) <= now]
        target = ready[0] if ready else min(order, key=lambda t: t[0].idle_until.get(t[1], 0.0))
        self._turn = (targets.index(target) + 1) % n
        return target, len(ready) > 1

    def _request_lease(self):
        """Ask for work once: ("lease", Lease, invalid tasks, namespace, session), ("wait", seconds) or
        ("none", None).
        """
        target, others = self._next_target()
        if target is None:
            return ("none", None)
        ns, zid = target
        # another session may have work: answer at once instead of holding the request while this one has none
        request = WorkRequest(self.worker_id, self.max_tasks, self.seconds_per_task,
                              "" if self.alive == self.worker_id else self.alive, at_once=others)
        data, err = self._get(zid, ns.keys.lease(zid), request, timeout=5.0)
        if data is None:
            if err != "no coordinator":
                log.warning("lease request refused: %s", err)
            # skipped for a while (longer each time) while other sessions are there: it may be an impostor's
            failures = ns.failures.get(zid, 0)
            ns.failures[zid] = failures + 1
            ns.idle_until[zid] = time.monotonic() + min(self.UNANSWERED_MAX_S, 2.0**failures)
            return ("none", None)
        ns.failures.pop(zid, None)
        try:
            message, bad = protocol.decode_lease_tolerant(data)
        except ProtocolError as exc:
            log.warning("unreadable lease: %s", exc)
            return ("wait", 0.1)
        if isinstance(message, Wait):
            targets = self._targets()
            if len(targets) > 1:  # ask the other namespaces and sessions first, at once
                several = sum(t[0] is ns for t in targets) > 1
                ns.idle_until[zid] = time.monotonic() + (self.SESSION_IDLE_S if several else self.IDLE_S)
                return ("wait", 0.0)
            return ("wait", message.retry_s)
        if not isinstance(message, Lease):
            log.warning("unexpected reply %s to a lease request", type(message).__name__)
            return ("wait", 0.1)
        ns.idle_until[zid] = 0.0
        return ("lease", message, bad, ns, zid)

    def _watch_stop(self):
        """Once stopped: after :attr:`DRAIN_S`, stop the running task and hand the rest back."""
        self.stop.wait()
        with self._timer_lock:
            if self._serving and self._signals:
                signal.setitimer(signal.ITIMER_REAL, self.DRAIN_S)  # SIGALRM: _interrupt, in the main thread
                return
        if not self._drained.wait(self.DRAIN_S):
            self._drained.set()

    def _send_loop(self, outbox):
        while True:
            item = outbox.get()
            if item is None:
                return
            self._send_results(*item)

    def run(self):
        """Serve until :attr:`stop` is set.

        While a lease is evaluated the next one is already requested and the previous results are being sent
        (by two helper threads), so messaging overlaps with the rollouts.
        """
        import approxik  # noqa: F401 - loaded now, not inside the first lease: the statistics below count serving

        cpu0 = time.process_time()
        # the budget and the stop interrupt a task through signals, which only the main thread receives
        self._signals = threading.current_thread() is threading.main_thread()
        previous = {}
        if self._signals:
            for signum in (signal.SIGALRM, signal.SIGVTALRM):
                previous[signum] = signal.signal(signum, self._interrupt)
        self._serving = True
        watcher = threading.Thread(target=self._watch_stop, name="stop", daemon=True)
        watcher.start()
        liveliness = self.session.liveliness()
        # a token in every namespace: each coordinator re-queues this worker's leases at once if it dies
        tokens = [liveliness.declare_token(ns.keys.worker_alive(self.alive)) for ns in self.namespaces]
        watches = [liveliness.declare_subscriber(ns.keys.coordinators_alive,
                                                 lambda sample, ns=ns: self._on_coordinator(ns, sample), history=True)
                   for ns in self.namespaces]
        outbox = queue.Queue()
        sender = threading.Thread(target=self._send_loop, args=(outbox,), name="results", daemon=True)
        sender.start()
        fetcher = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lease")
        backoff = 0.05
        try:
            pending = fetcher.submit(self._request_lease)
            while pending is not None:
                reply = pending.result()  # a lease prefetched before the stop is still evaluated
                pending = None
                if reply[0] != "lease":
                    if self.stop.is_set():
                        break
                    if reply[0] == "none":
                        self._sleep(backoff)
                        backoff = min(1.0, backoff * 2)
                    else:
                        self._sleep(reply[1])
                    pending = fetcher.submit(self._request_lease)
                    continue
                backoff = 0.05
                _, lease, bad, ns, zid = reply
                if not self.stop.is_set():
                    pending = fetcher.submit(self._request_lease)  # prefetch while this lease runs
                results = [r for r in map(self._error_result, bad) if r is not None]
                for exc in bad:
                    log.warning("invalid task %s: %s", exc.key, exc)
                for task in lease.tasks:  # (once drained, each task is handed back unevaluated)
                    results.append(self.evaluate(task))
                if results:
                    outbox.put((ns, zid, (lease.lease_id, lease.token), results))
        finally:
            outbox.put(None)
            sender.join(30.0)  # deliver what was computed
            fetcher.shutdown(wait=True, cancel_futures=True)
            for entity in tokens + watches:
                entity.undeclare()
            with self._timer_lock:
                self._serving = False
                if self._signals:
                    signal.setitimer(signal.ITIMER_REAL, 0.0)
                    for signum, handler in previous.items():
                        signal.signal(signum, handler)
            cpu = time.process_time() - cpu0
            # what the messaging costs this worker: its CPU time outside the rollouts
            log.info("worker %s: %d tasks, %.2f s CPU in rollouts of %.2f s CPU (%.1f %% outside rollouts)",
                     self.worker_id, self.evaluated, self.rollout_cpu, cpu,
                     100.0 * max(0.0, cpu - self.rollout_cpu) / cpu if cpu > 0 else 0.0)


#: A task's CPU budget unless ``--task-cpu-seconds`` says otherwise [s]: far above any valid episode (the specs'
#: work bounds keep those to seconds), so only a runaway task meets it.
DEFAULT_TASK_CPU_S = 300.0

#: What the worker's exit codes mean.
EXIT_CODES = {ExitCode.OK: "stopped by a signal after serving (a clean shutdown)",
              ExitCode.USAGE: "bad input, named in one line on stderr",
              ExitCode.INTERRUPTED: "stopped by a signal before a router was reached"}


def build_parser():
    """The command line of ``approxik-worker``."""
    parser = CommandParser(prog="approxik-worker", description="Serve rollouts for a coordinator until SIGINT, "
                                                               "SIGTERM or SIGHUP.",
                           epilog=exit_codes_epilog(meanings=EXIT_CODES))
    add_zenoh_arguments(parser, "client", "tcp/127.0.0.1:7447",
                        namespace_help="namespace(s) to serve, comma-separated (a study's experiments, one coordinator "
                                       "each: asked for work in turn; default: $APPROXIK_NAMESPACE or default)")
    parser.add_argument("--id", default=None, help="worker id (default: hostname-pid)")
    parser.add_argument("--max-tasks", type=int, default=256, help="largest lease to accept (default: 256)")
    parser.add_argument("--coordinator", metavar="ZENOH_ID", default=None,
                        help="serve only this coordinator (the Zenoh session id it prints; default: the first one "
                             "that announces itself in the namespace)")
    parser.add_argument("--credential", metavar="FILE", default=None,
                        help="this worker's credential of the coordinator's cluster key (approxik credential): seal "
                             "every request with it and follow only a coordinator that holds the key (default: "
                             "the text in $APPROXIK_CREDENTIAL, else none)")
    parser.add_argument("--task-cpu-seconds", type=float, default=DEFAULT_TASK_CPU_S, metavar="SECONDS",
                        help=f"CPU budget of one task: past it the task is stopped and answered with an error "
                             f"(default: {DEFAULT_TASK_CPU_S:g}; 0: none)")
    add_log_argument(parser)
    return parser


def warm_up(prog="approxik-worker", out=sys.stderr):
    """Compile (first run, saying so on ``out``) or load the episode kernels before asking for work, so that no
    lease waits for a compilation.
    """
    import approxik.problems

    approxik.problems.warm_up(notice=lambda text: print(f"{prog}: {text}", file=out, flush=True))


def main(argv=None):
    """``approxik-worker``: serve rollouts for a coordinator."""
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(parser, args.log_level)
    try:
        keys = served_namespaces([Keys(name) for name in args.namespace.split(",")], args.coordinator)
        worker_id = protocol.check_namespace(args.id or default_worker_id())
        if not 1 <= args.max_tasks <= protocol.messages.MAX_TASKS:
            raise ValueError(f"Expected --max-tasks in [1, {protocol.messages.MAX_TASKS}], got {args.max_tasks}")
        if args.coordinator is not None:
            protocol.check_namespace(args.coordinator)
        if not (args.task_cpu_seconds >= 0 and args.task_cpu_seconds < float("inf")):
            raise ValueError(f"Expected --task-cpu-seconds >= 0, got {args.task_cpu_seconds}")
        credential = None
        if args.credential is not None:
            credential = read_credential(args.credential)
        elif os.environ.get("APPROXIK_CREDENTIAL"):
            credential = Credential.parse(os.environ["APPROXIK_CREDENTIAL"], "$APPROXIK_CREDENTIAL")
        if credential is not None and args.id is None:
            worker_id = credential.identity
    except ValueError as exc:
        parser.error(str(exc))
    check_zenoh_arguments(parser, args, "client")
    stop = threading.Event()
    install_stop_handlers(stop)
    warm_up(parser.prog)
    if stop.is_set():
        return ExitCode.INTERRUPTED
    try:
        session = open_session_waiting("client", args, stop, prog=parser.prog)
    except SessionInterrupted:
        return ExitCode.INTERRUPTED
    except SessionRefused as exc:
        return fail(parser, exc)
    with session:
        worker = Worker(session, keys, worker_id, max_tasks=args.max_tasks, coordinator=args.coordinator,
                        credential=credential, task_cpu_seconds=args.task_cpu_seconds or None)
        worker.stop = stop
        log.info("worker %s serving namespace %s", worker_id, ", ".join(k.namespace for k in keys))
        worker.run()
    return ExitCode.OK  # a stop signal is how a worker ends: a clean shutdown


if __name__ == "__main__":
    sys.exit(main())
