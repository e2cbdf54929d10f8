"""Work distribution by pull with leases: a queue of tasks, leases with deadlines, exact blame, stragglers.

Pure bookkeeping without I/O or clocks of its own (every call gets ``now``), so it is tested directly.

* ``lease(worker, ...)`` hands the oldest queued tasks to a worker until a deadline (never later than
  ``lease_timeout``), with an unguessable token.
* ``complete(result, ok, lease_id, token)`` accepts the first result for a task key (space, run, generation, index)
  from the holder of a lease that contains it (a current lease, or an earlier one that was lost while the task is
  still outstanding); results without that lease's token are rejected; duplicates and results for tasks that are
  not outstanding are dropped and counted.
* ``worker_gone(worker, now)`` (liveliness DELETE) and ``expire(now)`` (a lease past its deadline) put the tasks
  of those leases back in the queue.

What counts as an attempt (an evaluation failure):

1. An error result from the lease holder. The task is not leased to that identity again.
2. The death of a worker while it evaluated the task *alone*. A worker that dies holding ordinary leases (several
   tasks, perhaps a prefetched lease, perhaps results still in flight) says nothing about which task killed it, so
   its tasks are charged nothing: they become *suspects*, each handed out later in a lease of its own (an
   *isolated* lease) to a worker that holds no other lease and has delivered ``min_delivered`` results (a worker
   killed young, as in a crash-looping deployment, would otherwise take the blame; such an experienced worker is
   held back from new work until it holds nothing); after :attr:`Scheduler.YOUNG_WAIT_S` any worker may take it.
   Only a death, or a deadline passed, while a worker holds nothing but one isolated task charges that task.
Failures are charged only once they are confirmed: when two identities (workers holding different credentials,
or with different names where there are no credentials) failed the task, or one of the ``trusted`` identities (the
coordinator's own evaluations) did; then each failure so far counts. A single identity cannot fail a task by
itself, however often it reports an error or disappears. (When no other worker is there, the coordinator evaluates
a task that failed on the only one: :meth:`Scheduler.lease_excluded`.)

3. Nothing else. Deaths of different workers within :attr:`Scheduler.DEATH_WINDOW_S` of each other are one event
   of the infrastructure (a router restart, a partition, a pre-empted host, a frozen coordinator), unless the later
   one died evaluating alone a suspect it took after the earlier death: they isolate nothing, and strikes charged
   by the earlier ones are refunded. Suspects are handed out only :attr:`Scheduler.SETTLE_S` after the death that
   made them, so that the losses of one event arrive before any of them is evaluated alone. Callers that know a
   loss is the infrastructure's (the coordinator noticed that it was frozen) say so with ``infrastructure=True``.

A task that reaches ``max_attempts`` through a death is failed only when the lease of that death would have expired,
so that a worker that was frozen or cut off, not dead, can still deliver it. Other losses re-queue without counting,
up to the separate cap ``max_losses``.

When the queue is empty, an idle worker (holding no lease) that asks for work gets copies of the last tasks of
another worker's lease that is overdue (more than twice its predicted time and more than
:attr:`Scheduler.OVERDUE_S` past its predicted end) or that it would finish well before that holder's predicted
end (a *speculative* lease): the first result wins, the other is a duplicate, and the results do not change. An
idle worker whose speed is still unknown takes one copy at a time, and only of an overdue lease whose holder claimed
a speed (a hoarder that claims to be fast and never answers).
"""
from __future__ import annotations

import enum
import inspect
import math
import secrets
from collections import OrderedDict, deque
from dataclasses import dataclass, field

from protocol import new_token

__all__ = ["LeaseKind", "LeaseRecord", "Outcome", "OutcomeStatus", "Scheduler"]


class OutcomeStatus(enum.StrEnum):
    """What became of a result or a lost lease (a string enum: each member equals its value)."""

    ACCEPTED = "accepted"  # ok, the first result of an outstanding task
    DUPLICATE = "duplicate"  # not outstanding: already done or never queued
    REJECTED = "rejected"  # not from a holder of the task's lease
    RETRY = "retry"  # an attempt failed; queued again
    REQUEUED = "requeued"  # lost without counting an attempt; queued again
    ISOLATED = "isolated"  # lost with a worker that died; queued to be evaluated alone, without counting
    FAILED = "failed"  # no attempts left
    STALE = "stale"  # for another experiment (the engine's verdict) or a lease this coordinator never issued


class LeaseKind(enum.StrEnum):
    """What a lease is for."""

    NORMAL = "normal"
    ISOLATED = "isolated"  # one suspect task for a worker that holds no other lease
    SPECULATIVE = "speculative"  # copies of the last tasks of a straggler's lease


@dataclass
class LeaseRecord:
    """A lease: its id, holder, the keys it still holds (a dict used as an ordered set: in lease order, removal in
    constant time), its deadline (monotonic seconds), token and kind; when it was granted and when its holder
    should be done with it by its own reported speed (``expected_end``, monotonic seconds); the keys it held when
    it was lost (for late results).
    """

    lease_id: int
    worker: str
    keys: dict
    deadline: float
    token: str = ""
    kind: LeaseKind = LeaseKind.NORMAL
    issued: float = 0.0
    expected_end: float = 0.0
    lost_keys: frozenset = frozenset()
    size: int = 0
    session: str | None = None  # the holder's session (its liveliness token), when it named one


@dataclass(slots=True)
class _TaskState:
    task: object
    exclude: frozenset = frozenset()  # workers that may not get this task (a verification must go elsewhere)
    handouts: int = 0
    failed_by: list = field(default_factory=list)  # the identities of its error results
    losses: int = 0  # leases lost without blame
    leases: set = field(default_factory=set)  # ids of the active leases holding it (two while speculated)
    errors: list = field(default_factory=list)
    killers: list = field(default_factory=list)  # workers that died (or hung) while evaluating it alone
    suspect: bool = False  # waits for an isolated lease
    queued_at: float = 0.0  # when it was last queued (monotonic seconds)
    cause: tuple | None = None  # (worker, time) of the death that made it a suspect


@dataclass
class Outcome:
    """What ``complete``/``worker_gone``/``expire`` decided for one task.

    ``status``: one of :class:`OutcomeStatus`. ``attempts`` is the number of hand-outs of the task.
    """

    key: tuple
    status: str
    result: object = None
    errors: list = field(default_factory=list)
    attempts: int = 0
    task: object = None


class Scheduler:
    """Task queue and lease table.

    Parameters
    ----------
    max_attempts : int, optional (default: 3)
        Evaluation failures (error results, deaths of a worker evaluating the task alone) before a task is failed.
    lease_timeout : float, optional (default: 60.0)
        Lease duration [s]: a worker that has not answered by then is taken as lost. A lease never carries more
        predicted work than a fifth of it.
    target_lease_seconds : float, optional (default: 0.3)
        Adaptive batching: a lease carries about this much work for the requesting worker [s] (measured: a
        Cartesian worker spends 4.7 % of its CPU outside rollouts with 0.1 s, 2.5 % with 0.3 s).
    min_lease_seconds : float, optional (default: 0.02)
        The queue is shared out among the workers only in leases of at least this much work [s]: splitting a
        few milliseconds of work over many workers costs more in messages than it gains in parallelism. (A worker
        that understates its time per task gets larger leases; like any client that takes leases and sits on them,
        it delays those tasks by at most a lease timeout, after which they are re-queued, and changes no result.)
    batch_size : int, optional
        A fixed number of tasks per lease instead of the adaptive rule (still capped by the lease timeout).
    max_losses : int, optional (default: 100)
        Losses of one task without blame (expired leases, vanished workers) before it is failed.
    speculate : bool, optional (default: True)
        Hand copies of a straggler's tasks to idle workers.
    min_delivered : int, optional (default: 20)
        Results a worker must have delivered before it evaluates suspects alone (a worker killed young, e.g. by a
        crash-looping deployment, would otherwise be charged with its death).
    """

    #: Lost leases remembered so that their holder's late results are still accepted.
    RETIRED_LEASES = 4096
    #: Deaths of different workers closer than this [s] (holding leases granted before the first) are one event.
    DEATH_WINDOW_S = 3.0
    #: A suspect waits this long [s] for an experienced worker (``min_delivered``) before any worker may take it.
    YOUNG_WAIT_S = 5.0
    #: Suspects of a death are handed out only this long [s] after it: the losses of one infrastructure event (a
    #: router's sessions all closing) arrive within milliseconds, and a worker whose lease request was waiting
    #: must not take a suspect in between and then be charged with the event.
    SETTLE_S = 1.0
    #: Messaging allowance [s] when predicting whether a copy of a lease would finish first.
    SPECULATE_SLACK_S = 0.1
    #: A lease is overdue once it took this long [s] (and twice its predicted time) past its predicted end: a holder
    #: that is only starved of CPU for a moment (many workers on few cores) is not a straggler.
    OVERDUE_S = 1.0
    #: A worker asks for copies at most this often [s] (each attempt scans the lease table).
    SPECULATE_EVERY_S = 0.1

    #: Leases one worker name may hold at once.
    MAX_LEASES_PER_WORKER = 3
    #: Largest lease for a worker whose speed was not measured yet (it claims one, the coordinator measures it
    #: from its first lease's answer: a claim to be much faster than measured buys nothing).
    UNMEASURED_TASKS = 16
    #: Seconds per task below which a claimed speed counts as this (a joint-space episode takes 0.26 ms): a worker
    #: that claims to be faster does not get a larger share of the queue.
    FASTEST_TASK_S = 1e-4

    def __init__(self, max_attempts=3, lease_timeout=60.0, target_lease_seconds=0.3, batch_size=None,
                 max_losses=100, min_lease_seconds=0.02, speculate=True, min_delivered=20, trusted=()):
        self.max_attempts = int(max_attempts)
        self.trusted = frozenset(trusted)
        self.lease_timeout = float(lease_timeout)
        if not (math.isfinite(self.lease_timeout) and self.lease_timeout > 0):
            raise ValueError(f"Expected a finite lease_timeout > 0, got {lease_timeout!r}")
        self.target_lease_seconds = float(target_lease_seconds)
        self.min_lease_seconds = float(min_lease_seconds)
        if not (math.isfinite(self.min_lease_seconds) and self.min_lease_seconds >= 0):
            raise ValueError(f"Expected a finite min_lease_seconds >= 0, got {min_lease_seconds!r}")
        self.batch_size = None if batch_size is None else int(batch_size)
        self.max_losses = int(max_losses)
        self.speculate = bool(speculate)
        self.min_delivered = int(min_delivered)
        self._queue = deque()  # keys of ordinary queued tasks, oldest first
        self._suspects = deque()  # keys of tasks waiting for an isolated lease
        self._tasks = OrderedDict()  # key -> _TaskState for every outstanding task
        self._leases = {}  # lease_id -> LeaseRecord, in grant order
        self._by_worker = {}  # worker -> {lease_id: None} of its active leases, in grant order
        self._retired = OrderedDict()  # lease_id -> LeaseRecord of lost leases (bounded)
        self._condemned = {}  # key -> time at which the task is failed unless a result comes first
        self._deaths = deque()  # (time, worker) of recent deaths
        self._strikes = deque()  # (time, worker, key) of recent charges for deaths
        self._delivered = {}  # worker -> results accepted from its leases (bounded like the retired leases)
        self._speculated_at = {}  # worker -> when it last looked for a straggler's tasks
        self._measured = {}  # worker -> seconds per task measured from its leases' answers (moving average)
        self._answered = {}  # worker -> when its last lease was answered in full
        # lease ids start at a random point of their 63-bit range, so that results for the leases of another
        # coordinator (the one before a resume) are told apart from forged ones: they name ids never issued here
        self._first_lease = self._next_lease = 1 + secrets.randbelow(2**40) * 2**20
        self.stale = 0
        self.duplicates = 0
        self.requeued = 0
        self.rejected = 0
        self.isolated = 0  # tasks made suspects
        self.speculated = 0  # task copies handed out
        self.refunded = 0  # strikes taken back (the death was part of an infrastructure event)
        self._excluding = 0  # outstanding tasks with an exclusion

    # -- queue --------------------------------------------------------------------------------------------------
    def add(self, tasks, exclude=(), front=False):
        """Queue new tasks (objects with a ``key``), optionally never to be leased to the workers in ``exclude``
        and at the front of the queue.
        """
        exclude = frozenset(exclude)
        table, put = self._tasks, self._queue.appendleft if front else self._queue.append
        for t in tasks:
            key = t.key
            if key in table:
                raise ValueError(f"Task {key} is already outstanding")
            table[key] = _TaskState(t, exclude)
            put(key)
            if exclude:
                self._excluding += 1

    def _forget(self, key, queued=True):
        """Remove an outstanding task from every table (and from the queues, unless ``queued`` is False: it is
        known to be leased); returns its state.
        """
        st = self._tasks.pop(key)
        if st.exclude:
            self._excluding -= 1
        if queued:
            queue = self._suspects if st.suspect else self._queue
            if key in queue:
                queue.remove(key)
        self._condemned.pop(key, None)
        return st

    def take_excluded(self, worker, among):
        """Remove and return a queued task of ``among`` (a container of keys) that ``worker`` may not get (for the
        caller to evaluate itself when no other worker is there), or None.
        """
        for key in list(self._queue) + list(self._suspects):
            st = self._tasks[key]
            if worker in st.exclude and key in among:
                return self._forget(key).task
        return None

    def lease_excluded(self, worker, holder, now):
        """Lease to ``holder`` (a trusted identity: the coordinator itself) one queued task that ``worker`` may
        not get because it failed there, when no other worker is there to take it; returns (lease_id,
        deadline_s, tasks, token) or None.
        """
        for key in list(self._queue) + list(self._suspects):
            st = self._tasks[key]
            if worker in st.exclude and (st.failed_by or st.killers):
                (self._suspects if st.suspect else self._queue).remove(key)
                return self._grant(holder, [key], LeaseKind.NORMAL, 0.0, now)
        return None

    def _exclude(self, st, worker):
        if not st.exclude:
            self._excluding += 1
        st.exclude = st.exclude | {worker}

    def charged(self, key):
        """The failures charged to the outstanding task ``key`` (see the module docstring)."""
        return self._charged(self._tasks[key])

    def _charged(self, st):
        by = st.failed_by + st.killers
        if by and (len(set(by)) >= 2 or not self.trusted.isdisjoint(by)):
            return len(by)
        return 0

    def measured_speed(self, worker):
        """Seconds per task measured from ``worker``'s answers (None until its first lease is answered)."""
        return self._measured.get(worker)

    def eligible(self, worker):
        """Whether any queued task may be leased to ``worker`` (exclusions only; see :meth:`lease`)."""
        if not self._excluding:
            return bool(self._queue or self._suspects)
        return any(worker not in self._tasks[k].exclude for q in (self._queue, self._suspects) for k in q)

    def has(self, key):
        """Whether the task ``key`` is outstanding (queued, leased or about to be failed)."""
        return key in self._tasks

    @property
    def queued(self):
        """Number of tasks waiting for a worker (suspects included)."""
        return len(self._queue) + len(self._suspects)

    @property
    def suspects(self):
        """Number of tasks waiting for an isolated lease."""
        return len(self._suspects)

    def settings(self):
        """The constructor arguments this scheduler was made with (but ``trusted``, which its core sets), as plain
        data: ``Scheduler(**s.settings())`` schedules alike (a serve process builds its own from them).
        """
        # every argument is kept under its own name
        return {name: getattr(self, name) for name in inspect.signature(Scheduler).parameters if name != "trusted"}

    @property
    def outstanding(self):
        """Number of tasks not yet completed (queued, leased or about to be failed)."""
        return len(self._tasks)

    @property
    def leases(self):
        """The active leases (lease_id -> LeaseRecord)."""
        return self._leases

    def batch_for(self, max_tasks, seconds_per_task, n_workers):
        """How many tasks to put in a lease for a worker (reported speeds are clamped to [0, lease_timeout])."""
        seconds_per_task = self._speed(seconds_per_task)
        max_tasks = max(1, int(max_tasks))
        # a lease must be done well within its deadline
        fit = int(min(0.2 * self.lease_timeout / seconds_per_task, max_tasks)) if seconds_per_task > 0 else max_tasks
        if self.batch_size is not None:
            return max(1, min(self.batch_size, max_tasks, fit))
        if seconds_per_task > 0:
            n = int(self.target_lease_seconds / max(seconds_per_task, self.FASTEST_TASK_S))
        else:
            n = 1  # unknown speed: start small, the worker reports its speed with the next request
        # leave work for the others (workers prefetch one lease ahead): at most half an even share of the queue,
        # unless that share is less than min_lease_seconds of work
        share = math.ceil(len(self._queue) / (2 * max(1, n_workers)))
        if seconds_per_task > 0:  # (a claimed speed above the fastest real episode's buys no larger share)
            share = max(share, int(self.min_lease_seconds / max(seconds_per_task, self.FASTEST_TASK_S)))
        return max(1, min(n, max_tasks, share, fit))

    def _speed(self, seconds_per_task):
        """A reported time per task clamped to [0, lease_timeout] (0: unknown)."""
        if math.isnan(seconds_per_task) or seconds_per_task < 0:
            return 0.0
        return min(seconds_per_task, self.lease_timeout)  # inf: as slow as a lease allows

    # -- leases -------------------------------------------------------------------------------------------------
    def lease(self, worker, max_tasks, seconds_per_task, n_workers, now, session=None):
        """Lease tasks to ``worker``; returns (lease_id, deadline_s, tasks, token) or None when there is nothing
        for it now.

        In this order: one suspect (only to a worker holding no lease; a worker holding an isolated lease gets
        nothing else until it answers), ordinary queued tasks, copies of a straggler's tasks. Every task's
        ``attempt`` is set to its hand-out count (1 for the first). ``session`` names the holder's session (see
        :meth:`worker_gone`).
        """
        held = self._by_worker.get(worker, {})
        measured = self._measured.get(worker)
        if measured is None:
            if self.batch_size is None and worker not in self.trusted:  # (a fixed --batch is the operator's)
                max_tasks = min(max_tasks, self.UNMEASURED_TASKS)
        else:  # a worker gets no larger share than 4x its measured speed allows, whatever it claims (measured
            # from the answers, a time that includes the messages: only a claim far off the answers counts)
            seconds_per_task = max(self._speed(seconds_per_task), 0.25 * measured)
        if any(self._leases[lid].kind == LeaseKind.ISOLATED for lid in held):
            return None  # its death must name one task
        if len(held) >= self.MAX_LEASES_PER_WORKER:
            return None  # the one it computes, the one it prefetched, one whose results are on their way
        if self._suspects:
            if not held:
                key = self._pick_suspect(worker, now)
                if key is not None:
                    return self._grant(worker, [key], LeaseKind.ISOLATED, seconds_per_task, now, session=session)
            elif self._experienced(worker) and self._pick_suspect(worker, now, take=False) is not None:
                return None  # an experienced worker finishes what it holds, then takes the suspect alone
        if self._queue and self.eligible(worker):
            keys = self._take_queued(worker, self.batch_for(max_tasks, seconds_per_task, n_workers))
            if keys:
                return self._grant(worker, keys, LeaseKind.NORMAL, seconds_per_task, now, session=session)
        if self.speculate and not self._queue and not held:  # only an idle worker: not while it prefetches
            if now - self._speculated_at.get(worker, -math.inf) >= self.SPECULATE_EVERY_S:
                self._remember(self._speculated_at, worker, now)
                return self._speculate(worker, max_tasks, seconds_per_task, now, session)
        return None

    def _experienced(self, worker):
        return self._delivered.get(worker, 0) >= self.min_delivered

    def _pick_suspect(self, worker, now, take=True):
        """The first suspect ``worker`` may evaluate alone (removed from the queue when ``take``), or None."""
        warm = self._experienced(worker)
        for key in self._suspects:
            st = self._tasks[key]
            if worker in st.exclude:
                continue
            if st.cause is not None and now - st.cause[1] < self.SETTLE_S:
                continue
            waited = now - st.queued_at >= self.YOUNG_WAIT_S
            if (warm or waited) and (worker not in st.killers or waited):
                if take:
                    self._suspects.remove(key)
                return key
        return None

    def _take_queued(self, worker, n):
        keys, skipped = [], []
        while self._queue and len(keys) < n:
            key = self._queue.popleft()
            if worker in self._tasks[key].exclude:
                skipped.append(key)
                continue
            keys.append(key)
        self._queue.extendleft(reversed(skipped))  # they keep their place for the other workers
        return keys

    def _busy_until(self, worker, now):
        """When ``worker`` should be done with the leases it holds, by its reported speed (monotonic seconds)."""
        return max([now] + [self._leases[lid].expected_end for lid in self._by_worker.get(worker, ())])

    def _grant(self, worker, keys, kind, seconds_per_task, now, count=True, session=None):
        lease_id = self._next_lease
        self._next_lease += 1
        tasks = []
        for key in keys:
            st = self._tasks[key]
            if count:
                st.handouts += 1
            st.leases.add(lease_id)
            st.suspect = False
            st.task.attempt = st.handouts
            tasks.append(st.task)
        start = self._busy_until(worker, now)
        token = new_token()
        self._leases[lease_id] = LeaseRecord(lease_id, worker, dict.fromkeys(keys), now + self.lease_timeout, token,
                                             kind, now, start + len(keys) * self._speed(seconds_per_task),
                                             size=len(keys), session=session)
        self._by_worker.setdefault(worker, {})[lease_id] = None
        return lease_id, self.lease_timeout, tasks, token

    def _speculate(self, worker, max_tasks, seconds_per_task, now, session=None):
        """A lease of copies of the last tasks of another worker's lease that this worker would finish first."""
        speed = self._speed(seconds_per_task)
        start = self._busy_until(worker, now)
        # a worker of unknown speed may be slower than the holder: it takes one copy of an overdue lease
        n_max = 1 if speed <= 0 else max(1, min(int(max_tasks), int(min(self.target_lease_seconds / speed, 1 << 20))))
        for rec in self._leases.values():
            if rec.worker == worker or rec.kind != LeaseKind.NORMAL:
                continue
            n = min(len(rec.keys), n_max)
            overdue = now > rec.expected_end + max(self.OVERDUE_S, rec.expected_end - rec.issued)
            sooner = speed > 0 and start + 2.0 * n * speed + self.SPECULATE_SLACK_S < rec.expected_end
            if not (overdue or sooner) or (speed <= 0 and rec.expected_end <= rec.issued):
                continue  # (an unknown worker copies only from a holder that promised a time and broke it)
            keys = []
            for k in reversed(rec.keys):  # the holder reaches its last tasks last
                st = self._tasks[k]
                if len(st.leases) == 1 and worker not in st.exclude:
                    keys.append(k)
                    if len(keys) == n:
                        break
            if keys:
                keys.reverse()
                self.speculated += len(keys)
                return self._grant(worker, keys, LeaseKind.SPECULATIVE, seconds_per_task, now, count=False,
                                   session=session)
        return None

    # -- results ------------------------------------------------------------------------------------------------
    def _drop_claim(self, key, lease_id):
        """Take ``key`` out of active lease ``lease_id`` (deleting the lease when it holds nothing more)."""
        rec = self._leases.get(lease_id)
        if rec is None:
            return
        rec.keys.pop(key, None)
        self._tasks[key].leases.discard(lease_id)
        if not rec.keys:
            self._end_lease(rec)

    def _end_lease(self, rec):
        self._leases.pop(rec.lease_id, None)
        mine = self._by_worker.get(rec.worker)
        if mine is not None:
            mine.pop(rec.lease_id, None)
            if not mine:
                del self._by_worker[rec.worker]

    def _release(self, key):
        """Take ``key`` out of every active lease."""
        for lid in list(self._tasks[key].leases):
            self._drop_claim(key, lid)

    def issued(self, lease_id):
        """Whether this scheduler handed out lease ``lease_id`` (else it is another coordinator's, or made up)."""
        return self._first_lease <= lease_id < self._next_lease

    def _holding(self, key, lease_id, token):
        """The lease ``(lease_id, token)`` if it contains task ``key`` (active, or lost while the task is still
        outstanding), else None.
        """
        rec = self._leases.get(lease_id) or self._retired.get(lease_id)
        if rec is None or not token or rec.token != token:
            return None
        if key in rec.keys or (rec.lease_id in self._retired and key in rec.lost_keys):
            return rec
        return None

    def holds(self, key, lease_id, token, worker=None):
        """Whether ``(lease_id, token)`` is a lease (of ``worker``, if given) that contains task ``key``: one of
        its active leases, or a lost earlier lease of it (whose holder may still deliver).
        """
        rec = self._holding(key, lease_id, token)
        return rec is not None and (worker is None or rec.worker == worker)

    def complete(self, result, ok, lease_id=None, token=None, worker=None, now=None):
        """Record a worker's result for ``result.key``.

        Parameters
        ----------
        result : object with ``key`` and ``error``
        ok : bool
            The worker evaluated the task (status ok); False for an error result.
        lease_id, token : int, str
            The lease the result claims to answer; it must contain the task and carry this token.
        worker : str, optional
            The identity that delivered it; it must hold that lease.
        now : float, optional
            When it arrived (monotonic seconds): the last result of a lease measures its holder's speed.

        Returns
        -------
        Outcome
            "accepted" (ok, first result), "duplicate" (not outstanding: already done or never queued), "stale"
            (for a lease this scheduler never issued: another coordinator's, e.g. the one before a resume),
            "rejected" (a lease of this scheduler, not holding the task or with another token), "retry" (error,
            queued again) or "failed" (error on the last attempt).
        """
        key = result.key
        st = self._tasks.get(key)
        if st is None:
            self.duplicates += 1
            return Outcome(key, OutcomeStatus.DUPLICATE, result)
        if lease_id is not None and not self.issued(lease_id):
            self.stale += 1
            return Outcome(key, OutcomeStatus.STALE, result, attempts=st.handouts)
        rec = self._holding(key, lease_id, token)
        if rec is None or (worker is not None and rec.worker != worker):
            self.rejected += 1
            return Outcome(key, OutcomeStatus.REJECTED, result, attempts=st.handouts)
        if ok:
            if now is not None and len(rec.keys) == 1 and key in rec.keys and rec.size:
                self._measure(rec, now)
            leased = bool(st.leases)
            self._release(key)
            # a late answer from a lost lease is still the first result: the task leaves the queue
            self._forget(key, queued=not leased)
            self._remember(self._delivered, rec.worker, self._delivered.get(rec.worker, 0) + 1)
            return Outcome(key, OutcomeStatus.ACCEPTED, result, attempts=st.handouts, task=st.task)
        st.errors.append(result.error)
        st.failed_by.append(rec.worker)
        if rec.worker not in self.trusted:
            self._exclude(st, rec.worker)  # another identity tries it: an error alone proves nothing
        self._drop_claim(key, lease_id)
        if st.leases:  # a copy is still being evaluated elsewhere: its result may yet count
            if self._charged(st) < self.max_attempts:
                return Outcome(key, OutcomeStatus.RETRY, None, list(st.errors), st.handouts)
            self._release(key)
        return self._retry_or_fail(key)

    def complete_lease(self, keys, lease_id, token, worker, now):
        """Accept ok results for ``keys`` of the active lease ``lease_id`` in one step: what :meth:`complete` does
        for each of them in turn (the usual case of a lease answered by its holder, taken without a call per task).

        Returns
        -------
        list of (task, attempts) or None
            In the order of ``keys``; None, and nothing changed, unless the keys are distinct, the lease is active
            with this ``token`` and held by ``worker``, and it holds each key alone (no copy elsewhere): the caller
            then completes them one by one.
        """
        rec = self._leases.get(lease_id)
        if rec is None or not token or rec.token != token or rec.worker != worker or len(set(keys)) != len(keys):
            return None
        held, tasks = rec.keys, self._tasks
        states = [tasks.get(key) for key in keys]
        if not all(st is not None and key in held and len(st.leases) == 1 for key, st in zip(keys, states)):
            return None
        if len(keys) == len(held) and rec.size:  # the last results of the lease: they measure its holder
            self._measure(rec, now)
        for key in keys:
            del held[key]
            self._forget(key, queued=False)
        if not held:
            self._end_lease(rec)
        self._remember(self._delivered, worker, self._delivered.get(worker, 0) + len(keys))
        return [(st.task, st.handouts) for st in states]

    def _measure(self, rec, now):
        """The holder's time per task from lease ``rec`` answered in full at ``now``: from when its holder could
        start it (not before it finished the one before); an answer within OVERDUE_S says nothing against its
        claim (messages take that long when the coordinator is busy), a later one measures the holder's pace.
        """
        start = max(rec.issued, self._answered.get(rec.worker, -math.inf))
        elapsed = max(0.0, now - start)
        per_task = elapsed / rec.size if elapsed > self.OVERDUE_S else 0.0
        m = self._measured.get(rec.worker)
        self._remember(self._measured, rec.worker, per_task if m is None else 0.7 * m + 0.3 * per_task)
        self._remember(self._answered, rec.worker, now)

    def _retry_or_fail(self, key):
        """Queue ``key`` (held by no active lease) again at the front of the ordinary queue, or fail it."""
        st = self._tasks[key]
        if self._charged(st) >= self.max_attempts or st.losses >= self.max_losses:
            self._forget(key)
            return Outcome(key, OutcomeStatus.FAILED, None, list(st.errors), st.handouts)
        self._enqueue_front([key], False, None)
        return Outcome(key, OutcomeStatus.RETRY, None, list(st.errors), st.handouts)

    def _remember(self, table, worker, value):
        """Set ``table[worker]``, keeping the table to :attr:`RETIRED_LEASES` workers (the oldest go)."""
        table[worker] = value
        if len(table) > self.RETIRED_LEASES:
            table.pop(next(iter(table)))

    def _enqueue_front(self, keys, suspect, now, cause=None):
        for key in keys:
            st = self._tasks[key]
            queue = self._suspects if st.suspect else self._queue
            if key in queue:
                queue.remove(key)
            st.suspect, st.cause = suspect, cause
            if now is not None:
                st.queued_at = now
        (self._suspects if suspect else self._queue).extendleft(reversed(keys))
        self.requeued += len(keys)
        if suspect:
            self.isolated += len(keys)

    # -- losses -------------------------------------------------------------------------------------------------
    def _retire(self, rec, keys):
        rec.lost_keys = frozenset(keys)
        self._retired[rec.lease_id] = rec
        while len(self._retired) > self.RETIRED_LEASES:
            self._retired.popitem(last=False)

    def _lose(self, lease_ids, mode, now, reason):
        """Take back these leases' tasks. ``mode``: "death" (the holder died alone), "hang" (deadline passed),
        or "plain" (no blame, no isolation: infrastructure, revocation).
        """
        outcomes, ordinary, suspects = [], [], []
        for lid in sorted(lease_ids):
            rec = self._leases.get(lid)
            if rec is None:
                continue
            held = list(rec.keys)
            self._end_lease(rec)
            self._retire(rec, held)
            for key in held:
                st = self._tasks.get(key)
                if st is None:
                    continue
                st.leases.discard(lid)
                if st.leases:
                    continue  # a copy is still being evaluated elsewhere
                if rec.kind == LeaseKind.ISOLATED and mode != "plain":
                    outcomes.append(self._strike(key, rec, now, reason))
                    continue
                st.losses += 1
                if st.losses >= self.max_losses:
                    st.errors.append(f"lost {st.losses} times ({reason})")
                    self._forget(key)
                    outcomes.append(Outcome(key, OutcomeStatus.FAILED, None, list(st.errors), st.handouts))
                elif mode == "plain":
                    ordinary.append(key)
                    outcomes.append(Outcome(key, OutcomeStatus.REQUEUED, None, list(st.errors), st.handouts))
                else:
                    suspects.append(key)
                    outcomes.append(Outcome(key, OutcomeStatus.ISOLATED, None, list(st.errors), st.handouts))
        self._enqueue_front(ordinary, False, now)
        self._enqueue_front(suspects, True, now, (rec.worker, now) if suspects and mode == "death" else None)
        return outcomes

    def _strike(self, key, rec, now, reason):
        """Charge ``key`` with the loss of the isolated lease ``rec``."""
        st = self._tasks[key]
        if rec.worker in st.killers and rec.worker not in self.trusted:
            # the same identity again: one identity cannot fail a task by itself (a loss, capped by max_losses)
            st.losses += 1
            if st.losses >= self.max_losses:
                st.errors.append(f"lost {st.losses} times ({reason})")
                self._forget(key)
                return Outcome(key, OutcomeStatus.FAILED, None, list(st.errors), st.handouts)
            self._enqueue_front([key], True, now, (rec.worker, now))
            return Outcome(key, OutcomeStatus.ISOLATED, None, list(st.errors), st.handouts)
        st.killers.append(rec.worker)
        st.errors.append(f"{reason} while evaluating it alone")
        self._strikes.append((now, rec.worker, key))
        if self._charged(st) >= self.max_attempts:
            # failed when the lease would have expired (a hang: one lease timeout later), unless its holder was only
            # frozen or cut off and still delivers
            self._condemned[key] = rec.deadline if rec.deadline > now else now + self.lease_timeout
        else:
            self._enqueue_front([key], True, now, (rec.worker, now))
        return Outcome(key, OutcomeStatus.RETRY, None, list(st.errors), st.handouts)

    def _prune(self, now):
        while self._deaths and now - self._deaths[0][0] > self.DEATH_WINDOW_S:
            self._deaths.popleft()
        while self._strikes and now - self._strikes[0][0] > self.DEATH_WINDOW_S:
            self._strikes.popleft()

    def _refund(self, workers, now):
        """The recent deaths of ``workers`` were the infrastructure's: take back their strikes and isolations."""
        outcomes = []
        for t, w, key in list(self._strikes):
            st = self._tasks.get(key)
            if w not in workers or st is None or w not in st.killers:
                continue
            self._strikes.remove((t, w, key))
            st.killers.remove(w)
            self.refunded += 1
            if key in self._condemned:
                del self._condemned[key]
                self._enqueue_front([key], False, now)
                outcomes.append(Outcome(key, OutcomeStatus.REQUEUED, None, list(st.errors), st.handouts))
        cleared = [k for k in self._suspects if (c := self._tasks[k].cause) is not None and c[0] in workers
                   and now - c[1] <= self.DEATH_WINDOW_S]
        if cleared:
            self._enqueue_front(cleared, False, now)
        return outcomes

    def worker_gone(self, worker, now, infrastructure=False, session=None):
        """The worker's liveliness token disappeared at ``now``: take its leases back at once (given a
        ``session``, only the leases granted to that session: another session of the same identity, e.g. the
        worker restarted, keeps its own).

        A death while it held an isolated lease charges that task, its other tasks become suspects, unless other
        workers died within :attr:`DEATH_WINDOW_S` before (then those deaths and this one charge and isolate
        nothing: an infrastructure event), which does not hold for a worker that took its suspect after them.
        """
        self._prune(now)
        lids = [lid for lid in self._by_worker.get(worker, ())
                if session is None or self._leases[lid].session in (None, session)]
        alone = [self._leases[lid].issued for lid in lids if self._leases[lid].kind == LeaseKind.ISOLATED]
        # another death shortly before is the same event, unless this worker took a suspect alone after it (a poison
        # that goes on killing)
        earlier = {w for t, w in self._deaths if w != worker and lids and not (alone and alone[0] > t)}
        self._deaths.append((now, worker))
        outcomes = []
        if earlier:
            outcomes += self._refund(earlier, now)
        plain = infrastructure or bool(earlier)
        outcomes += self._lose(lids, "plain" if plain else "death", now, f"worker {worker} disappeared")
        return outcomes

    def release(self, key, lease_id, token, worker=None):
        """The holder of lease ``(lease_id, token)`` hands task ``key`` back unevaluated (it was stopped): queued
        again at the front, charged nothing. Returns the outcome ("requeued", "rejected" or "duplicate").
        """
        st = self._tasks.get(key)
        rec = self._holding(key, lease_id, token) if st is not None else None
        if st is None or rec is None or (worker is not None and rec.worker != worker) or lease_id not in st.leases:
            status = OutcomeStatus.DUPLICATE if st is None else OutcomeStatus.REJECTED
            return Outcome(key, status, None, attempts=st.handouts if st else 0)
        self._drop_claim(key, lease_id)
        if not st.leases:
            self._enqueue_front([key], st.suspect, None, st.cause)
        return Outcome(key, OutcomeStatus.REQUEUED, None, list(st.errors), st.handouts)

    def revoke(self, worker, now=0.0):
        """Take back every lease of ``worker`` (no longer trusted) without counting attempts."""
        lids = list(self._by_worker.get(worker, ()))
        outcomes = self._lose(lids, "plain", now, f"worker {worker} is not trusted")
        for lid in lids:  # its late results must not count either
            self._retired.pop(lid, None)
        return outcomes

    def expire(self, now, infrastructure=False):
        """Re-queue the tasks of leases whose deadline has passed, and fail the tasks condemned by a death whose
        lease would have expired by now.
        """
        self._prune(now)
        lids = [lid for lid, rec in self._leases.items() if rec.deadline <= now]
        outcomes = self._lose(lids, "plain" if infrastructure else "hang", now,
                              "no answer within the lease timeout") if lids else []
        for key in [k for k, t in self._condemned.items() if t <= now]:
            st = self._forget(key)
            outcomes.append(Outcome(key, OutcomeStatus.FAILED, None, list(st.errors), st.handouts))
        return outcomes

    def workers_with_leases(self):
        """Workers currently holding leases."""
        return set(self._by_worker)
