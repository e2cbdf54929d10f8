"""A stateless rollout worker: ask the coordinator for a lease, evaluate its tasks, return the results.

The worker announces itself with a Zenoh liveliness token, so the coordinator re-queues its leases at once if it
dies. It follows one coordinator: the one whose liveliness token it saw first (or the one given by
``--coordinator``), and takes leases and acknowledgements only from that session's replies. It rebuilds problems
from the specs in the tasks (caching them by a digest it computes itself), can join or leave at any time and serves
one experiment after another. Given several namespaces (``--namespace a,b,c``: the experiments of a study, one
coordinator each) it serves them all, asking them for work in turn; a namespace that has no work for it is asked
again only after the others. A malformed or invalid task is answered with an error result and the worker keeps
serving. SIGINT/SIGTERM/SIGHUP finish the work the worker holds (the lease it evaluates and the one it prefetched,
up to :attr:`Worker.DRAIN_S` seconds of it), deliver the results and close the session, so that leaving costs no
episode an attempt.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import queue
import re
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
    STATUS_UNSUPPORTED,
    Keys,
    Lease,
    ProtocolError,
    Result,
    ResultBatch,
    Wait,
    WorkRequest,
)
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


class _Namespace:
    """What a worker knows of one namespace: its keys, the live coordinators (in the order they appeared) and until
    when it is skipped (monotonic seconds; it had no work the last time).
    """

    def __init__(self, keys):
        self.keys = keys
        self.coordinators = OrderedDict()
        self.idle_until = 0.0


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
    """

    #: Seconds a namespace without work for this worker is skipped while another one is served.
    IDLE_S = 2.0
    #: Seconds of work a stopped worker still does: the rest of its leases (the one it evaluates, the one it
    #: prefetched), so that it leaves holding nothing and no episode is charged with its leaving.
    DRAIN_S = 10.0

    def __init__(self, session, keys, worker_id, max_tasks=256, cache_size=16, coordinator=None):
        self.session = session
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

    # -- the coordinator this worker follows ----------------------------------------------------------------------
    def _on_coordinator(self, ns, sample):
        zid = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT:
            if zid not in ns.coordinators:
                ns.coordinators[zid] = True
                ns.idle_until = 0.0
                self._wake.set()
                if self.followed(ns) == zid:
                    log.info("following coordinator %s in namespace %s", zid, ns.keys.namespace)
        else:
            ns.coordinators.pop(zid, None)

    def followed(self, ns=None):
        """The Zenoh id of the coordinator whose replies this worker accepts in namespace ``ns`` (default: the
        first), None while there is none.
        """
        ns = ns or self.namespaces[0]
        if self.pinned is not None:
            return self.pinned if self.pinned in ns.coordinators else None
        live = tuple(ns.coordinators)  # one step: a liveliness callback may change the dict from another thread
        return live[0] if live else None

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

    def evaluate(self, task):
        """Run one task; never raises (errors become error results)."""
        t0 = time.perf_counter()
        c0 = time.thread_time()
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
        dt = time.perf_counter() - t0
        self.rollout_cpu += time.thread_time() - c0
        self.evaluated += 1
        # running average of the evaluation time, for the coordinator's batch sizes
        self.seconds_per_task = dt if self.seconds_per_task == 0 else 0.8 * self.seconds_per_task + 0.2 * dt
        return Result(task.experiment, task.space, task.run, task.generation, task.index, task.attempt, status,
                      reward, error, self.worker_id, dt, trajectory)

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
    def _get(self, ns, key, payload, timeout):
        """The reply of namespace ``ns``'s followed coordinator to a query: (payload, None), (None, error text) or
        (None, "no coordinator"). Replies of every other session are ignored and counted.
        """
        zid = self.followed(ns)
        if zid is None:
            return None, "no coordinator"
        replies = self.session.get(key, payload=payload, timeout=timeout, target=zenoh.QueryTarget.ALL,
                                   consolidation=zenoh.ConsolidationMode.NONE)
        for reply in replies:
            try:
                source = str(reply.replier_id.zid) if reply.replier_id is not None else None
            except AttributeError:  # pragma: no cover - other zenoh versions
                source = None
            if source != zid:
                self.foreign_replies += 1
                if self.foreign_replies in (1, 10, 100, 1000):
                    log.warning("ignored %d replies from sessions other than coordinator %s (latest from %s)",
                                self.foreign_replies, zid, source)
                continue
            if reply.ok is not None:
                return reply.ok.payload.to_bytes(), None
            return None, reply.err.payload.to_bytes().decode(errors="replace")[:500]
        return None, "no coordinator"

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

    def _send_results(self, ns, lease, results):
        lease_id, token = lease
        payload = protocol.encode(ResultBatch(self.worker_id, lease_id, results, token))
        if len(payload) > protocol.MAX_MESSAGE_BYTES and len(results) > 1:
            # trajectories make results large: a big lease's results go in several batches the coordinator accepts
            half = len(results) // 2
            return self._send_results(ns, lease, results[:half]) & self._send_results(ns, lease, results[half:])
        for attempt in range(5):
            data, err = self._get(ns, ns.keys.results, payload, timeout=10.0)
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

    def _next_namespace(self):
        """The namespace to ask for work next: in turn among those with a coordinator, skipping the ones that had
        no work (for :attr:`IDLE_S`) while another one may have; None when no namespace has a coordinator.
        """
        now = time.monotonic()
        n = len(self.namespaces)
        order = [self.namespaces[(self._turn + i) % n] for i in range(n)]
        live = [ns for ns in order if self.followed(ns) is not None]
        if not live:
            return None
        ns = next((ns for ns in live if ns.idle_until <= now), None) or min(live, key=lambda ns: ns.idle_until)
        self._turn = (self.namespaces.index(ns) + 1) % n
        return ns

    def _request_lease(self):
        """Ask for work once: ("lease", Lease, invalid tasks, namespace), ("wait", seconds) or ("none", None)."""
        ns = self._next_namespace()
        if ns is None:
            return ("none", None)
        request = protocol.encode(WorkRequest(self.worker_id, self.max_tasks, self.seconds_per_task))
        data, err = self._get(ns, ns.keys.lease, request, timeout=5.0)
        if data is None:
            if err != "no coordinator":
                log.warning("lease request refused: %s", err)
            return ("none", None)
        try:
            message, bad = protocol.decode_lease_tolerant(data)
        except ProtocolError as exc:
            log.warning("unreadable lease: %s", exc)
            return ("wait", 0.1)
        if isinstance(message, Wait):
            if len(self.namespaces) > 1:  # ask the other namespaces first, at once
                ns.idle_until = time.monotonic() + self.IDLE_S
                return ("wait", 0.0)
            return ("wait", message.retry_s)
        if not isinstance(message, Lease):
            log.warning("unexpected reply %s to a lease request", type(message).__name__)
            return ("wait", 0.1)
        ns.idle_until = 0.0
        return ("lease", message, bad, ns)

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
        liveliness = self.session.liveliness()
        # a token in every namespace: each coordinator re-queues this worker's leases at once if it dies
        tokens = [liveliness.declare_token(ns.keys.worker_alive(self.worker_id)) for ns in self.namespaces]
        watches = [liveliness.declare_subscriber(ns.keys.coordinators_alive,
                                                 lambda sample, ns=ns: self._on_coordinator(ns, sample), history=True)
                   for ns in self.namespaces]
        outbox = queue.Queue()
        sender = threading.Thread(target=self._send_loop, args=(outbox,), name="results", daemon=True)
        sender.start()
        fetcher = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lease")
        backoff = 0.05
        drain_until = None  # once stopped: the time until which held work is still done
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
                _, lease, bad, ns = reply
                if not self.stop.is_set():
                    pending = fetcher.submit(self._request_lease)  # prefetch while this lease runs
                results = [r for r in map(self._error_result, bad) if r is not None]
                for exc in bad:
                    log.warning("invalid task %s: %s", exc.key, exc)
                for task in lease.tasks:
                    if self.stop.is_set():
                        if drain_until is None:
                            drain_until = time.monotonic() + self.DRAIN_S
                        if time.monotonic() > drain_until:
                            break  # too much held work: the rest is re-queued when the token goes
                    results.append(self.evaluate(task))
                if results:
                    outbox.put((ns, (lease.lease_id, lease.token), results))
        finally:
            outbox.put(None)
            sender.join(30.0)  # deliver what was computed
            fetcher.shutdown(wait=True, cancel_futures=True)
            for entity in tokens + watches:
                entity.undeclare()
            cpu = time.process_time() - cpu0
            # what the messaging costs this worker: its CPU time outside the rollouts
            log.info("worker %s: %d tasks, %.2f s CPU in rollouts of %.2f s CPU (%.1f %% outside rollouts)",
                     self.worker_id, self.evaluated, self.rollout_cpu, cpu,
                     100.0 * max(0.0, cpu - self.rollout_cpu) / cpu if cpu > 0 else 0.0)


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
                        help="serve only this coordinator (its Zenoh session id; default: the first one that "
                             "announces itself in the namespace)")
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
        worker = Worker(session, keys, worker_id, max_tasks=args.max_tasks, coordinator=args.coordinator)
        worker.stop = stop
        log.info("worker %s serving namespace %s", worker_id, ", ".join(k.namespace for k in keys))
        worker.run()
    return ExitCode.OK  # a stop signal is how a worker ends: a clean shutdown


if __name__ == "__main__":
    sys.exit(main())
