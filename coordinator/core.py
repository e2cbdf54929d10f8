"""The coordinator's core: one state machine for leases, results, blame and verification, without I/O.

The core takes typed *events* (a lease was requested, results arrived, a worker appeared or went, the strategies
made a generation ready, a local evaluation finished, time passed) with the time ``now`` (monotonic seconds) and
returns typed *instructions* (reply with a lease, a wait, an ack or an error; append a record to the journal; tell
the strategies a generation's rewards; evaluate an episode here; tell the observers). It owns every piece of state
of a running job: the :class:`coordinator.scheduler.Scheduler` (queue, leases, exact blame), the held lease
requests (long poll), the workers alive, the verification of results and the counters. It reads no clock, opens
no socket and writes no file, so a test drives it with a list of events and compares the instructions it gets
back; :class:`coordinator.server.Server` translates Zenoh queries into events and instructions into replies, and
:class:`coordinator.engine.Engine` carries out the rest (journal, strategies, observers, local evaluations).

Queries are opaque to the core: an event carries its query (whatever the translator uses to answer it) and the
instruction that answers it carries the same object back.
"""
from __future__ import annotations

import hashlib
import hmac
import logging
import math
import secrets
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from protocol import STATUS_OK, STATUS_RELEASED, STATUS_UNSUPPORTED, Ack, Lease, Result, ResultBatch, Wait, WorkRequest

from .scheduler import OutcomeStatus, Scheduler

__all__ = [
    "COORDINATOR",
    "IN_PROCESS",
    "AppendJournal",
    "Closing",
    "Core",
    "Distrusted",
    "EpisodeRecorded",
    "Evaluate",
    "Evaluated",
    "GenerationBooked",
    "GenerationCompleted",
    "LeaseRequested",
    "MessageMalformed",
    "Notice",
    "ReplyAck",
    "ReplyError",
    "ReplyLease",
    "ReplyWait",
    "ResultsArrived",
    "TasksReady",
    "Tell",
    "Tick",
    "Unsupported",
    "WorkerAppeared",
    "WorkerGone",
]

log = logging.getLogger("approxik.coordinator")

#: Worker names of the evaluations the coordinator's process does itself (never verified or distrusted).
IN_PROCESS = "in-process"
COORDINATOR = "coordinator"


# -- events ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class LeaseRequested:
    """A worker asks for work (a decoded :class:`protocol.WorkRequest`); answered by a lease or a wait.

    ``identity`` is who asks: the identity its sealed request proved (:mod:`protocol.auth`), or ``""`` for an
    unsealed request, whose identity is the name it gives.
    """

    query: object
    request: WorkRequest
    identity: str = ""


@dataclass(frozen=True, slots=True)
class ResultsArrived:
    """A worker delivers results (a decoded :class:`protocol.ResultBatch`); answered by an ack. ``identity`` as
    for :class:`LeaseRequested`: every result of the batch is that identity's, whatever names they carry.
    """

    query: object
    batch: ResultBatch
    identity: str = ""


@dataclass(frozen=True, slots=True)
class MessageMalformed:
    """A query's message could not be decoded (``what``: e.g. "lease request"); answered by an error."""

    query: object
    what: str
    error: str


@dataclass(frozen=True, slots=True)
class WorkerAppeared:
    """A worker's liveliness token appeared (``worker``: the last chunk of its key)."""

    worker: str


@dataclass(frozen=True, slots=True)
class WorkerGone:
    """A worker's liveliness token disappeared (the worker ended, died or lost its link). Counts only for the
    identity whose requests named that token (:attr:`protocol.WorkRequest.alive`).
    """

    worker: str


@dataclass(frozen=True, slots=True)
class TasksReady:
    """The strategies made tasks ready (the next generations of runs; :meth:`coordinator.engine.Job.poll`)."""

    tasks: tuple


@dataclass(frozen=True, slots=True)
class Evaluated:
    """The result of an :class:`Evaluate` instruction."""

    result: Result


@dataclass(frozen=True, slots=True)
class Distrusted:
    """Another part of the coordinator (a serve process of the same job) stopped trusting worker identity
    ``worker``: this core stops too.
    """

    worker: str
    why: str = "another serve process of this coordinator caught it"


@dataclass(frozen=True, slots=True)
class GenerationBooked:
    """A generation completed by another part of the coordinator (a serve process of the same job, which holds the
    run's strategy) was booked into the job: count its episodes, journal it. ``trajectories`` (candidate index ->
    trajectory) are what came with it (the recording needs its best one).
    """

    record: dict
    trajectories: dict = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Tick:
    """Time passed without a message (the translator sends one at least every ``poll_s``)."""


@dataclass(frozen=True, slots=True)
class Closing:
    """The job stops being served: release the held requests; later requests are told to wait."""


# -- instructions ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class ReplyLease:
    """Answer ``query`` with a lease."""

    query: object
    lease: Lease


@dataclass(frozen=True, slots=True)
class ReplyWait:
    """Answer ``query``: no work now, ask again later."""

    query: object
    wait: Wait


@dataclass(frozen=True, slots=True)
class ReplyAck:
    """``statuses``: what became of each result of the batch (:class:`coordinator.scheduler.OutcomeStatus`)."""

    query: object
    ack: Ack
    statuses: tuple = ()


@dataclass(frozen=True, slots=True)
class ReplyError:
    """Answer ``query`` with an error naming what was wrong."""

    query: object
    text: str


@dataclass(frozen=True, slots=True)
class AppendJournal:
    """A generation completed: write its record (before anything else learns of it)."""

    record: dict


@dataclass(frozen=True, slots=True)
class Tell:
    """Give a completed generation's rewards to its strategy (:meth:`coordinator.engine.Job.tell`)."""

    record: dict


@dataclass(frozen=True, slots=True)
class Evaluate:
    """Evaluate ``task`` in the coordinator's process (a second opinion no worker can give, or a referee) and
    answer with :class:`Evaluated`.
    """

    task: object


@dataclass(frozen=True, slots=True)
class EpisodeRecorded:
    """An episode's reward counts (for the observers); ``trajectory`` is empty unless the task asked for it."""

    key: tuple
    reward: float
    trajectory: dict = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class GenerationCompleted:
    """A generation completed and is journalled (for the observers)."""

    record: dict


@dataclass(frozen=True, slots=True)
class Notice:
    """Something the person running the job should see (e.g. no worker has been there for a while)."""

    text: str


@dataclass(frozen=True, slots=True)
class Unsupported:
    """A lease holder cannot run the job's problem at all (a plug-in or robot its installation lacks): the job
    cannot go on as the cluster is, so its coordination stops (the task is not charged an attempt).
    """

    worker: str
    text: str


_REPLIES = (ReplyLease, ReplyWait, ReplyAck, ReplyError)


def _accepted(result, attempts):
    """The journal's info of an accepted result."""
    return {"status": "ok", "worker": result.worker, "eval_seconds": result.eval_seconds, "attempts": attempts}


def _path(key):
    return "/".join(map(str, key))


def _session(request):
    """The last chunk of the liveliness token a lease request names (its sender's session)."""
    return request.alive or request.worker


class Core:
    """A job's coordination as a state machine: :meth:`handle` an event at ``now``, get the instructions.

    Parameters
    ----------
    job : coordinator.engine.Job
        The job's tasks and their bookkeeping; the core calls only its pure methods (``pending_tasks``,
        ``record``, ``unrecord_by``, ``done``), never ``poll`` or ``tell``.
    scheduler : coordinator.scheduler.Scheduler, optional
    verify : float
        Share of episodes evaluated a second time by another worker before their reward counts (rollouts are
        bit-deterministic). On a mismatch the coordinator evaluates the episode itself (an :class:`Evaluate`); a
        worker that delivered a wrong reward is no longer trusted: its results of the current generations are
        dropped and evaluated again, its leases are taken back and its later results rejected. Which episodes are
        checked follows from ``verify_secret`` (:meth:`checked`); the first :attr:`PROBATION` results of every
        identity are all checked.
    trajectories : bool
        Tasks ask for the trajectory of their episode (for a recording).
    hold_s : float
        A lease request that finds no work is held this long [s] (long poll), then answered with a wait (at once
        when the request says ``at_once``).
    poll_s : float
        The translator's longest interval between two events [s] (it sends :class:`Tick` when nothing arrives).
    namespace : str
        Named in notices.
    verify_secret : bytes, optional
        The job's key for choosing the checked episodes (kept in its journal, never sent; default: a new random
        one).

    Attributes
    ----------
    counters : dict
        Event counts for ``summary.json`` (with the scheduler's own: :meth:`summary_counters`).
    live_workers : set
        The worker identities alive: those whose liveliness token (the one their requests name) is declared
        (:class:`WorkerAppeared`, :class:`WorkerGone`).
    untrusted : set
        Worker identities whose results are rejected.
    best : dict
        (space, run) -> best reward so far.
    episodes_done : int
        Episodes whose reward counts.
    """

    #: An interval between two events this much longer than ``poll_s`` [s] means the coordinator's process was
    #: stopped or starved (SIGSTOP, a suspended VM): its session may have been dropped by the router, and the
    #: losses that follow are not the workers' fault.
    FREEZE_S = 2.0
    #: Seconds after a freeze during which lost workers and expired leases charge nothing.
    AFTER_FREEZE_S = 15.0
    #: Seconds without any worker before (and between) the "waiting for workers" notices.
    NOTICE_S = 5.0
    #: A worker identity can give a second opinion while it asked for work this recently [s] (or holds a lease):
    #: one that keeps a token but never asks must not make the others' second opinions wait for it.
    ACTIVE_S = 30.0
    #: Most liveliness tokens and worker identities remembered (the oldest that hold nothing go first).
    MAX_TOKENS = 100_000
    #: With ``verify``, the first results of every identity all get a second opinion.
    PROBATION = 20

    def __init__(self, job, scheduler=None, verify=0.0, trajectories=False, hold_s=1.0, poll_s=0.05,
                 namespace="", verify_secret=None):
        if not 0.0 <= float(verify) <= 1.0:
            raise ValueError(f"Expected --verify in [0, 1], got {verify!r}")
        self.job = job
        self.scheduler = scheduler if scheduler is not None else Scheduler()
        self.verify = float(verify)
        self.trajectories = bool(trajectories)
        self.hold_s = float(hold_s)
        self.poll_s = float(poll_s)
        self.namespace = namespace
        self.counters = {"accepted": 0, "duplicates": 0, "retries": 0, "failed": 0, "malformed": 0,
                         "lost_leases": 0, "stale": 0, "rejected": 0, "requeued_lost": 0, "handler_errors": 0,
                         "verified": 0, "mismatches": 0, "untrusted_results": 0, "isolated": 0, "freezes": 0,
                         "unsupported": 0, "released": 0, "evaluated_here": 0}
        # the coordinator's own evaluations: their failures count without a second identity
        self.scheduler.trusted = frozenset({IN_PROCESS, COORDINATOR})
        self.live_workers = set()
        self._tokens = OrderedDict()  # last chunks of the declared worker tokens (as an ordered set)
        self._chunk_of = OrderedDict()  # identity -> the chunk of the token its latest requests name
        self._owner = OrderedDict()  # chunk -> the identity that named it first (also its earlier sessions')
        self._asked = {}  # identity -> when it last asked for work
        self._results_of = {}  # identity -> its accepted first results (for the probation of verify)
        self.untrusted = set()
        self.best = {key: (max(st.history) if st.history else -np.inf) for key, st in job.runs.items()}
        self.episodes_done = job.episodes_done()
        self.episodes_at_start = self.episodes_done
        self.closing = False
        self._warned = {}
        # which episodes are checked: a keyed hash of the episode, so the same ones in every process of the job
        # (resume, any arrival order) and unpredictable to a worker, which never sees the key
        self._verify_key = secrets.token_bytes(32) if verify_secret is None else bytes(verify_secret)
        self._second = {}  # key -> (first result, its task): waiting for a second opinion
        self._local = {}  # key -> (first result or None, second result or None, task): an Evaluate in flight
        self._confirm = {}  # key -> (lease id, token): a failure evaluated here (leased to COORDINATOR)
        self._held = []  # (arrival time, query, request): lease requests waiting for work
        self._last = None  # time of the previous event
        self._blameless_until = -math.inf  # losses before this time are the infrastructure's
        self._alone_since = None  # since when no worker is alive
        self._out = []
        self._told = False  # the event being handled completed a generation
        self._handlers = {LeaseRequested: self._on_lease, ResultsArrived: self._on_results,
                          MessageMalformed: self._on_malformed, WorkerAppeared: self._on_appeared,
                          WorkerGone: self._on_gone, TasksReady: self._on_tasks, Evaluated: self._on_evaluated,
                          Tick: lambda event, now: None, Closing: self._on_closing,
                          Distrusted: lambda event, now: self._untrust(event.worker, event.why),
                          GenerationBooked: self._on_booked}
        self._queue(job.pending_tasks())

    @property
    def done(self):
        return self.job.done

    @property
    def episodes_this_process(self):
        return self.episodes_done - self.episodes_at_start

    @property
    def held(self):
        """Lease requests waiting for work, as (arrival time, query, request, identity)."""
        return list(self._held)

    def summary_counters(self):
        """Every counter of ``summary.json``: the core's and the scheduler's (requeued, speculated, refunded)."""
        s = self.scheduler
        return dict(self.counters, requeued=s.requeued, speculated=s.speculated, refunded=s.refunded)

    # -- the state machine ----------------------------------------------------------------------------------------
    def handle(self, event, now):
        """Apply ``event`` at ``now`` (monotonic seconds); returns the instructions, in the order to carry out.

        No event ends the job's coordination: a handler that fails is counted (``handler_errors``), logged, and
        its query answered with an error.
        """
        self._out = out = []
        self._told = False
        if self._last is not None and now - self._last > self.poll_s + self.FREEZE_S:
            self._blameless_until = now + self.AFTER_FREEZE_S
            self.counters["freezes"] += 1
            log.warning("the coordinator did not run for %.1f s (stopped or starved); workers lost and leases "
                        "expired in the next %.0f s charge no attempt", now - self._last, self.AFTER_FREEZE_S)
        self._last = now
        try:
            self._handlers[type(event)](event, now)
        except Exception as exc:  # no message ends the coordinator
            self.counters["handler_errors"] += 1
            self.warn_once("handler", "dropped a %s: %s: %s", type(event).__name__, type(exc).__name__,
                           str(exc)[:200])
            query = getattr(event, "query", None)
            if query is not None and not any(isinstance(i, _REPLIES) and i.query is query for i in out):
                out.append(ReplyError(query, "internal error"))
        self._maintain(now)
        return out

    def _emit(self, instruction):
        self._out.append(instruction)

    def _maintain(self, now):
        """What time alone decides: expired leases, held requests that can be answered, the lonely notice.

        After a generation completed (a :class:`Tell`), the held requests wait for the next event: the successor's
        tasks (:class:`TasksReady`), at once when the strategies live in the coordinator's process. Served now, they
        would find the queue empty and take small leases or copies of other workers' tasks.
        """
        self._lost(self.scheduler.expire(now, infrastructure=now < self._blameless_until))
        if not self._told:
            self._serve_held(now)
        if self.live_workers:
            self._alone_since = None
        elif self._alone_since is None:
            self._alone_since = now
        elif now - self._alone_since >= self.NOTICE_S:
            self._alone_since = now
            self._emit(Notice(f"waiting for workers in namespace {self.namespace}"))

    # -- handlers -------------------------------------------------------------------------------------------------
    def _on_lease(self, event, now):
        if self.closing:
            self._emit(ReplyWait(event.query, Wait(1.0)))
            return
        # who asks is the request's identity; it is alive while the token its request names is declared (a name
        # alone, or a token no request named, is no worker that second opinions could wait for)
        who = event.identity or event.request.worker
        self._register(who, _session(event.request), now)
        self._held.append((now, event.query, event.request, who))

    def _register(self, who, chunk, now):
        """``who`` asked for work naming its token ``chunk``."""
        self._asked[who] = now
        if self._chunk_of.get(who) == chunk:
            self._chunk_of.move_to_end(who)
            return
        if self._owner.get(chunk, who) != who:
            return  # another identity named this token first: it stays that identity's
        # (an earlier session's token stays the identity's: its disappearance takes back that session's leases)
        if self._chunk_of.pop(who, None) is not None:
            self.live_workers.discard(who)
        self._chunk_of[who] = chunk
        self._owner[chunk] = who
        if chunk in self._tokens:
            self.live_workers.add(who)
        while len(self._owner) > self.MAX_TOKENS:  # forget the oldest session
            old, identity = self._owner.popitem(last=False)
            if self._chunk_of.get(identity) == old:
                del self._chunk_of[identity]
                self._asked.pop(identity, None)
                self.live_workers.discard(identity)

    def _others(self, who, now):
        """Trusted identities other than ``who`` that can take work now (alive, and asking or holding a lease)."""
        holding = self.scheduler.workers_with_leases()
        return [i for i in self.live_workers - self.untrusted - {who}
                if now - self._asked.get(i, -math.inf) < self.ACTIVE_S or i in holding]

    def _serve_held(self, now):
        remaining = []
        for arrived, query, req, who in self._held:
            if who in self.untrusted:
                self._emit(ReplyError(query, "this worker is not trusted by the coordinator"))
                continue
            if self.scheduler.queued and not self.scheduler.eligible(who) and not self._others(who, now):
                self._verify_here(who, now)  # nobody else can give the second opinion, or try what failed on it
            # (the share of the queue counts every token: one that has not asked yet is most likely a worker
            # that is about to; a flood of tokens cannot shrink a lease below min_lease_seconds of work)
            n_workers = max(1, len(self.live_workers), len(self._tokens))
            granted = None if self.done else self.scheduler.lease(who, req.max_tasks, req.seconds_per_task,
                                                                  n_workers, now, _session(req))
            if granted is not None:
                self._emit(ReplyLease(query, Lease(*granted)))
            elif req.at_once or now - arrived >= self.hold_s or self.done:
                self._emit(ReplyWait(query, Wait(0.0)))
            else:
                remaining.append((arrived, query, req, who))
        self._held = remaining

    def _on_results(self, event, now):
        batch = event.batch
        who = event.identity or batch.worker
        for result in batch.results:
            result.worker = who  # the sender's identity: a name in a result is a label anyone can choose
        statuses = self._whole_lease(batch, who, now)
        if statuses is None:
            statuses = []
            for result in batch.results:
                try:
                    status = self._result(result, batch.lease_id, batch.token, who, now)
                except (KeyError, ValueError) as exc:  # a result naming a run or candidate that does not exist
                    status = self._malformed_result(result, exc)
                statuses.append(status)
        accepted = statuses.count(OutcomeStatus.ACCEPTED)
        duplicates = statuses.count(OutcomeStatus.DUPLICATE) + statuses.count(OutcomeStatus.STALE)
        rejected = statuses.count(OutcomeStatus.REJECTED)
        self._emit(ReplyAck(event.query, Ack(accepted, duplicates, rejected), tuple(statuses)))

    def _whole_lease(self, batch, who, now):
        """The statuses of a batch of ok results of one lease taken in one step by the scheduler
        (:meth:`coordinator.scheduler.Scheduler.complete_lease`: every result the first of its task, from the
        lease's holder, none to verify), as :meth:`_result` would give them one by one, without the per-task calls;
        None when the batch is not that simple case.
        """
        results = batch.results
        if not results or self.verify or self._second or who in self.untrusted:
            return None
        job_id = self.job.id
        if not all(r.status == STATUS_OK and r.experiment == job_id for r in results):
            return None
        taken = self.scheduler.complete_lease([r.key for r in results], batch.lease_id, batch.token, who, now)
        if taken is None:
            return None
        statuses = []
        for result, (_, attempts) in zip(results, taken):
            self.counters["accepted"] += 1
            try:
                self._record(result.key, result.reward, _accepted(result, attempts), result.trajectory)
                statuses.append(OutcomeStatus.ACCEPTED)
            except (KeyError, ValueError) as exc:
                statuses.append(self._malformed_result(result, exc))
        return statuses

    def _malformed_result(self, result, exc):
        self.counters["malformed"] += 1
        self.warn_once("bad-result", "result %s rejected: %s", result.key, exc)
        return "malformed"

    def _on_malformed(self, event, now):
        self.counters["malformed"] += 1
        self.warn_once("malformed", "malformed %s: %s", event.what, event.error)  # a flood logs once per 1000
        self._emit(ReplyError(event.query, f"malformed {event.what}: {event.error}"))

    def _on_appeared(self, event, now):
        chunk = event.worker
        self._tokens[chunk] = None
        while len(self._tokens) > self.MAX_TOKENS:
            self._tokens.popitem(last=False)
        owner = self._owner.get(chunk)
        if owner is not None:
            self.live_workers.add(owner)

    def _on_gone(self, event, now):
        chunk = event.worker
        self._tokens.pop(chunk, None)
        worker = self._owner.get(chunk)
        if worker is None:
            return  # a token no request named: nothing was leased for it
        if self._chunk_of.get(worker) == chunk:
            self.live_workers.discard(worker)
        else:  # an earlier session of the identity: forget it once its leases are taken back
            del self._owner[chunk]
        # its waiting requests died with it: a lease granted to one would be lost (and, for a task it would have
        # evaluated alone, charged to that task when the lease expires)
        gone = [h for h in self._held if h[3] == worker and _session(h[2]) == chunk]
        for _, query, _, _ in gone:
            self._emit(ReplyWait(query, Wait(0.0)))
        self._held = [h for h in self._held if h not in gone]
        lost = self.scheduler.worker_gone(worker, now, infrastructure=now < self._blameless_until, session=chunk)
        if lost:
            log.warning("worker %s disappeared; %d leased tasks re-queued", worker, len(lost))
        self._lost(lost)

    def _on_tasks(self, event, now):
        self._queue(event.tasks)

    def _on_evaluated(self, event, now):
        result = event.result
        key = result.key
        if key in self._confirm:  # a task that failed on the only worker there, tried here
            lease_id, token = self._confirm.pop(key)
            self._apply(self.scheduler.complete(result, result.status == STATUS_OK, lease_id, token, COORDINATOR,
                                                now))
            return
        first, second, task = self._local.pop(key)
        if second is None:  # a second opinion of ours
            self._settle(key, first, task, result)
        else:  # the referee of a mismatch
            self._referee(key, first, second, result)

    def _on_booked(self, event, now):
        rec = event.record
        space, run, generation = rec["space"], rec["run"], rec["generation"]
        for index, reward in enumerate(rec["rewards"]):  # as if recorded here, without a tell
            self._recorded((space, run, generation, index), reward, event.trajectories.get(index))
        self._emit(AppendJournal(rec))
        self._emit(GenerationCompleted(rec))

    def _on_closing(self, event, now):
        self.closing = True
        for _, query, _, _ in self._held:
            self._emit(ReplyWait(query, Wait(1.0)))  # release workers waiting for work
        self._held = []

    # -- results --------------------------------------------------------------------------------------------------
    def _queue(self, tasks, **kw):
        for task in tasks:
            task.trajectory = self.trajectories
        self.scheduler.add(tasks, **kw)

    def _result(self, result, lease_id, token, who, now):
        if result.experiment != self.job.id:
            self.counters["stale"] += 1
            return OutcomeStatus.STALE
        if who in self.untrusted:
            self.counters["untrusted_results"] += 1
            return OutcomeStatus.REJECTED
        if result.status == STATUS_UNSUPPORTED:
            if not self.scheduler.holds(result.key, lease_id, token, who):
                self.counters["rejected"] += 1
                return OutcomeStatus.REJECTED
            self.counters["unsupported"] += 1
            self._emit(Unsupported(result.worker, result.error))
            return OutcomeStatus.REQUEUED
        if result.status == STATUS_RELEASED:  # handed back unevaluated by a worker that was stopped
            status = self.scheduler.release(result.key, lease_id, token, who).status
            self.counters["released" if status == OutcomeStatus.REQUEUED else
                          "rejected" if status == OutcomeStatus.REJECTED else "duplicates"] += 1
            return status
        outcome = self.scheduler.complete(result, result.status == STATUS_OK, lease_id, token, who, now)
        if outcome.status == OutcomeStatus.RETRY and result.status != STATUS_OK:
            log.warning("worker %s: %s", result.worker, result.error)
        self._apply(outcome)
        return outcome.status

    def _lost(self, outcomes):
        """Apply the outcomes of lost leases (a vanished worker, an expired or revoked lease)."""
        if outcomes:
            self.counters["lost_leases"] += 1
            self.warn_once("lost", "a lease was lost (worker gone, expired or no longer trusted): %d task(s) "
                           "re-queued; a lost lease counts as an attempt only for a task evaluated alone",
                           len(outcomes))
        for outcome in outcomes:
            self._apply(outcome)

    def _record(self, key, reward, info, trajectory=None):
        space, run, generation, index = key
        rec = self.job.record(space, run, generation, index, reward, info)
        self._recorded(key, reward, trajectory)
        if rec is not None:
            self._emit(AppendJournal(rec))
            self._emit(Tell(rec))
            self._told = True
            self._emit(GenerationCompleted(rec))

    def _recorded(self, key, reward, trajectory=None):
        self.best[key[:2]] = max(self.best[key[:2]], reward)
        self.episodes_done += 1
        self._emit(EpisodeRecorded(key, reward, trajectory or {}))

    def _apply(self, outcome):
        status = outcome.status
        if status == OutcomeStatus.ACCEPTED:
            r = outcome.result
            self.counters["accepted"] += 1
            if outcome.key in self._second:
                first, task = self._second.pop(outcome.key)
                self._settle(outcome.key, first, task, r)
            elif self.verify and r.worker not in (IN_PROCESS, COORDINATOR) and (self._on_probation(r.worker)
                                                                              or self.checked(outcome.key)):
                self._second[outcome.key] = (r, outcome.task)
                self._queue([outcome.task], exclude={r.worker}, front=True)  # a second opinion, elsewhere
            else:
                self._record(outcome.key, r.reward, _accepted(r, outcome.attempts), r.trajectory)
        elif status == OutcomeStatus.DUPLICATE:
            self.counters["duplicates"] += 1
        elif status == OutcomeStatus.REJECTED:
            self.counters["rejected"] += 1
            self.warn_once("rejected", "rejected a result for %s from %r: not from the holder of its lease "
                           "(counted in summary.json as 'rejected')", _path(outcome.key), outcome.result.worker)
        elif status == OutcomeStatus.STALE:  # a late answer to another coordinator (before a resume)
            self.counters["stale"] += 1
            self.warn_once("stale", "ignored a result for %s from %r: for a lease of another coordinator (e.g. the "
                           "one before this resume; counted in summary.json as 'stale')", _path(outcome.key),
                           outcome.result.worker)
        elif status == OutcomeStatus.REQUEUED:
            self.counters["requeued_lost"] += 1
        elif status == OutcomeStatus.ISOLATED:
            self.counters["isolated"] += 1
        elif status == OutcomeStatus.RETRY:
            self.counters["retries"] += 1
            log.warning("task %s: attempt %d failed (%s)", _path(outcome.key), outcome.attempts, outcome.errors[-1])
        elif status == OutcomeStatus.FAILED:
            self.counters["failed"] += 1
            failure_reward = self.job.config.failure_reward
            log.error("task %s failed %d times (%s); recorded with reward %g", _path(outcome.key),
                      len(outcome.errors), outcome.errors[-1], failure_reward)
            self._record(outcome.key, failure_reward,
                         {"status": "failed", "worker": "", "eval_seconds": 0.0, "attempts": len(outcome.errors),
                          "error": outcome.errors[-1][:500]})

    def warn_once(self, topic, message, *args):
        """Log a warning the first time (and every 1000th time) a kind of event happens."""
        n = self._warned.get(topic, 0)
        self._warned[topic] = n + 1
        if n % 1000 == 0:
            log.warning(message + (f" [{n + 1} so far]" if n else ""), *args)

    # -- verification ---------------------------------------------------------------------------------------------
    def _settle(self, key, first, task, second):
        """Compare a result with its second opinion: record the agreed reward, or ask for a referee."""
        if first.reward == second.reward:
            self.counters["verified"] += 1
            info = {"status": "ok", "worker": first.worker, "eval_seconds": first.eval_seconds, "attempts": 2,
                    "verified_by": second.worker}
            self._record(key, first.reward, info, first.trajectory or second.trajectory)
            return
        self.counters["mismatches"] += 1
        self._local[key] = (first, second, task)
        self._emit(Evaluate(task))  # the coordinator referees

    def _referee(self, key, first, second, referee):
        reward = referee.reward
        for r in (first, second):
            if r.reward != reward and r.worker not in (COORDINATOR, IN_PROCESS):
                self._untrust(r.worker, f"reward {r.reward!r} for {_path(key)}, expected {reward!r}")
        info = {"status": "ok", "worker": COORDINATOR, "eval_seconds": first.eval_seconds, "attempts": 2,
                "verified_by": "referee"}
        self._record(key, reward, info, referee.trajectory)

    def _untrust(self, worker, why):
        if worker in self.untrusted:
            return
        self.untrusted.add(worker)
        log.warning("worker %s is no longer trusted (%s): its results of the current generations are evaluated "
                    "again", worker, why)
        for key in [k for k, (r, _) in self._second.items() if r.worker == worker]:
            self._second.pop(key)  # its second-opinion task is queued already and now counts as a first result
        self._lost(self.scheduler.revoke(worker))
        tasks = [t for t in self.job.unrecord_by(worker) if not self.scheduler.has(t.key)]
        self.episodes_done -= len(tasks)
        self._queue(tasks, front=True)

    def _on_probation(self, worker):
        """Whether ``worker``'s result is among its first :attr:`PROBATION` (each checked, whatever the share):
        trust is earned, so a liar is caught before any of its answers counts, and a new name for every lease buys
        nothing but checks.
        """
        n = self._results_of.get(worker, 0)
        self._results_of[worker] = n + 1
        if len(self._results_of) > self.MAX_TOKENS:
            self._results_of.pop(next(iter(self._results_of)))
        return n < self.PROBATION

    def checked(self, key):
        """Whether the episode ``key`` gets a second opinion at the current ``verify`` share: HMAC-SHA256 of the
        episode under the job's secret, as a number in [0, 1), below the share.
        """
        digest = hmac.new(self._verify_key, _path(key).encode(), hashlib.sha256).digest()
        return int.from_bytes(digest[:8], "big") / 2.0**64 < self.verify

    def _verify_here(self, worker, now):
        """Evaluate here a task only ``worker`` could take (no other worker is there): a second opinion on its own
        result, or a task that failed on it (its failure counts only once confirmed elsewhere).
        """
        task = self.scheduler.take_excluded(worker, self._second)
        if task is not None:
            first, _ = self._second.pop(task.key)
            self._local[task.key] = (first, None, task)
            self._emit(Evaluate(task))
            return
        granted = self.scheduler.lease_excluded(worker, COORDINATOR, now)
        if granted is not None:
            lease_id, _, (task,), token = granted
            self.counters["evaluated_here"] += 1
            self._confirm[task.key] = (lease_id, token)
            self._emit(Evaluate(task))
