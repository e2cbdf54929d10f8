"""Work distribution by pull with leases: a queue of tasks, leases with deadlines, retries and deduplication.

Pure bookkeeping without I/O or clocks of its own (every call gets ``now``), so it is tested directly.

* ``lease(worker, ...)`` hands the oldest queued tasks to a free worker until a deadline (never later than
  ``lease_timeout``), with an unguessable token.
* ``complete(result, ok, lease_id, token)`` accepts the first result for a task key (space, run, generation, index)
  from the holder of a lease that contains it (the current lease, or an earlier one that was lost while the task is
  still outstanding); results without that lease's token are rejected; duplicates and results for tasks that are
  not outstanding are dropped and counted.
* ``worker_gone(worker)`` (liveliness DELETE) and ``expire(now)`` (a frozen or partitioned worker) put the tasks of
  those leases back at the front of the queue.
* Attempts are evaluation failures: an error result for the task, or the death of a worker while the task was the
  one it was executing (the first unfinished task of its oldest lease). A task that fails ``max_attempts`` times is
  finalised as failed; the caller gives it a finite penalty reward. Infrastructure losses (expired leases, the other
  tasks of a vanished worker, router restarts, partitions) re-queue a task without counting an attempt, up to the
  separate cap ``max_losses``.
"""
from __future__ import annotations

import enum
import math
import secrets
from collections import OrderedDict, deque
from dataclasses import dataclass, field

from protocol import new_token

__all__ = ["Scheduler", "LeaseRecord", "Outcome", "OutcomeStatus"]


class OutcomeStatus(enum.StrEnum):
    """What became of a result or a lost lease (a string enum: each member equals its value)."""

    ACCEPTED = "accepted"  # ok, the first result of an outstanding task
    DUPLICATE = "duplicate"  # not outstanding: already done or never queued
    REJECTED = "rejected"  # not from a holder of the task's lease
    RETRY = "retry"  # an attempt failed; queued again
    REQUEUED = "requeued"  # lost without counting an attempt; queued again
    FAILED = "failed"  # no attempts left
    STALE = "stale"  # for another experiment (the engine's verdict) or a lease this coordinator never issued


@dataclass
class LeaseRecord:
    """A lease: its id, holder, the keys it still holds (a dict used as an ordered set: in lease order, removal
    in constant time), its deadline (monotonic seconds) and token.
    """

    lease_id: int
    worker: str
    keys: dict
    deadline: float
    token: str = ""


@dataclass
class _TaskState:
    task: object
    exclude: frozenset = frozenset()  # workers that may not get this task (a verification must go elsewhere)
    handouts: int = 0
    failures: int = 0  # error results and worker deaths while evaluating it
    losses: int = 0  # leases lost for other reasons
    lease_id: int | None = None
    errors: list = field(default_factory=list)


@dataclass
class Outcome:
    """What ``complete``/``worker_gone``/``expire`` decided for one task.

    ``status``: "accepted", "duplicate", "rejected" (not from the lease's holder), "retry" (an attempt failed,
    queued again), "requeued" (lost without counting an attempt) or "failed" (no attempts left). ``attempts`` is
    the number of hand-outs of the task.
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
        Evaluation failures (error results, deaths of the evaluating worker) before a task is failed.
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
        Infrastructure losses of one task (expired leases, vanished workers) before it is failed.
    """

    #: Lost leases remembered so that their holder's late results are still accepted.
    RETIRED_LEASES = 4096

    def __init__(self, max_attempts=3, lease_timeout=60.0, target_lease_seconds=0.3, batch_size=None,
                 max_losses=100, min_lease_seconds=0.02):
        self.max_attempts = int(max_attempts)
        self.lease_timeout = float(lease_timeout)
        if not (math.isfinite(self.lease_timeout) and self.lease_timeout > 0):
            raise ValueError(f"Expected a finite lease_timeout > 0, got {lease_timeout!r}")
        self.target_lease_seconds = float(target_lease_seconds)
        self.min_lease_seconds = float(min_lease_seconds)
        if not (math.isfinite(self.min_lease_seconds) and self.min_lease_seconds >= 0):
            raise ValueError(f"Expected a finite min_lease_seconds >= 0, got {min_lease_seconds!r}")
        self.batch_size = None if batch_size is None else int(batch_size)
        self.max_losses = int(max_losses)
        self._queue = deque()  # keys, oldest first
        self._tasks = OrderedDict()  # key -> _TaskState for every outstanding task
        self._leases = {}  # lease_id -> LeaseRecord
        self._retired = OrderedDict()  # lease_id -> LeaseRecord of lost leases (bounded)
        # lease ids start at a random point of their 63-bit range, so that results for the leases of another
        # coordinator (the one before a resume) are told apart from forged ones: they name ids never issued here
        self._first_lease = self._next_lease = 1 + secrets.randbelow(2**40) * 2**20
        self.stale = 0
        self.duplicates = 0
        self.requeued = 0
        self.rejected = 0
        self._excluding = 0  # outstanding tasks with an exclusion

    # -- queue --------------------------------------------------------------------------------------------------
    def add(self, tasks, exclude=(), front=False):
        """Queue new tasks (objects with a ``key``), optionally never to be leased to the workers in ``exclude``
        and at the front of the queue.
        """
        exclude = frozenset(exclude)
        for t in tasks:
            if t.key in self._tasks:
                raise ValueError(f"Task {t.key} is already outstanding")
            self._tasks[t.key] = _TaskState(t, exclude)
            if exclude:
                self._excluding += 1
            if front:
                self._queue.appendleft(t.key)
            else:
                self._queue.append(t.key)

    def take_excluded(self, worker):
        """Remove and return a queued task that ``worker`` may not get (for the caller to evaluate itself when no
        other worker is there), or None.
        """
        for key in list(self._queue):
            st = self._tasks[key]
            if worker in st.exclude:
                self._queue.remove(key)
                del self._tasks[key]
                self._excluding -= 1
                return st.task
        return None

    def eligible(self, worker):
        """Whether any queued task may be leased to ``worker``."""
        if not self._excluding:
            return bool(self._queue)
        return any(worker not in self._tasks[k].exclude for k in self._queue)

    def has(self, key):
        """Whether the task ``key`` is outstanding (queued or leased)."""
        return key in self._tasks

    @property
    def queued(self):
        """Number of tasks waiting for a worker."""
        return len(self._queue)

    @property
    def outstanding(self):
        """Number of tasks not yet completed (queued or leased)."""
        return len(self._tasks)

    @property
    def leases(self):
        """The active leases (lease_id -> LeaseRecord)."""
        return self._leases

    def batch_for(self, max_tasks, seconds_per_task, n_workers):
        """How many tasks to put in a lease for a worker (reported speeds are clamped to [0, lease_timeout])."""
        if math.isnan(seconds_per_task) or seconds_per_task < 0:
            seconds_per_task = 0.0  # unknown
        seconds_per_task = min(seconds_per_task, self.lease_timeout)  # inf: as slow as a lease allows
        max_tasks = max(1, int(max_tasks))
        # a lease must be done well within its deadline
        fit = int(min(0.2 * self.lease_timeout / seconds_per_task, max_tasks)) if seconds_per_task > 0 else max_tasks
        if self.batch_size is not None:
            return max(1, min(self.batch_size, max_tasks, fit))
        if seconds_per_task > 0:
            n = int(min(self.target_lease_seconds / seconds_per_task, 1 << 20))
        else:
            n = 1  # unknown speed: start small, the worker reports its speed with the next request
        # leave work for the others (workers prefetch one lease ahead): at most half an even share of the queue,
        # unless that share is less than min_lease_seconds of work
        share = math.ceil(len(self._queue) / (2 * max(1, n_workers)))
        if seconds_per_task > 0:
            share = max(share, int(min(self.min_lease_seconds / seconds_per_task, 1 << 20)))
        return max(1, min(n, max_tasks, share, fit))

    def lease(self, worker, max_tasks, seconds_per_task, n_workers, now):
        """Lease queued tasks to ``worker``; returns (lease_id, deadline_s, tasks, token) or None when nothing is
        queued.

        Every task's ``attempt`` is set to its hand-out count (1 for the first).
        """
        if not self._queue or not self.eligible(worker):
            return None
        n = self.batch_for(max_tasks, seconds_per_task, n_workers)
        lease_id = self._next_lease
        self._next_lease += 1
        keys, tasks = [], []
        skipped = []
        while self._queue and len(keys) < n:
            key = self._queue.popleft()
            st = self._tasks[key]
            if worker in st.exclude:
                skipped.append(key)
                continue
            st.handouts += 1
            st.lease_id = lease_id
            st.task.attempt = st.handouts
            keys.append(key)
            tasks.append(st.task)
        self._queue.extendleft(reversed(skipped))  # they keep their place for the other workers
        token = new_token()
        self._leases[lease_id] = LeaseRecord(lease_id, worker, dict.fromkeys(keys), now + self.lease_timeout, token)
        return lease_id, self.lease_timeout, tasks, token

    # -- results ------------------------------------------------------------------------------------------------
    def _release(self, key):
        st = self._tasks[key]
        rec = self._leases.get(st.lease_id)
        if rec is not None:
            rec.keys.pop(key, None)
            if not rec.keys:
                del self._leases[rec.lease_id]
        st.lease_id = None
        return st

    def issued(self, lease_id):
        """Whether this scheduler handed out lease ``lease_id`` (else it is another coordinator's, or made up)."""
        return self._first_lease <= lease_id < self._next_lease

    def holds(self, key, lease_id, token):
        """Whether ``(lease_id, token)`` is a lease that contains task ``key``: the task's current lease, or a lost
        earlier lease of it (whose holder may still deliver).
        """
        rec = self._leases.get(lease_id) or self._retired.get(lease_id)
        if rec is None or not token or rec.token != token:
            return False
        return key in rec.keys or (rec.lease_id in self._retired and key in rec.lost_keys)

    def complete(self, result, ok, lease_id=None, token=None):
        """Record a worker's result for ``result.key``.

        Parameters
        ----------
        result : object with ``key`` and ``error``
        ok : bool
            The worker evaluated the task (status ok); False for an error result.
        lease_id, token : int, str
            The lease the result claims to answer; it must contain the task and carry this token.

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
        if not self.holds(key, lease_id, token):
            self.rejected += 1
            return Outcome(key, OutcomeStatus.REJECTED, result, attempts=st.handouts)
        if st.lease_id is None and key in self._queue:
            # a late answer from an earlier, lost lease: still the first result, so take it
            self._queue.remove(key)
        if ok:
            self._release(key)
            del self._tasks[key]
            if st.exclude:
                self._excluding -= 1
            return Outcome(key, OutcomeStatus.ACCEPTED, result, attempts=st.handouts, task=st.task)
        st.errors.append(result.error)
        st.failures += 1
        return self._retry_or_fail(key)

    def _retry_or_fail(self, key, counted=True):
        st = self._release(key)
        if st.failures >= self.max_attempts or st.losses >= self.max_losses:
            del self._tasks[key]
            if st.exclude:
                self._excluding -= 1
            if key in self._queue:
                self._queue.remove(key)
            return Outcome(key, OutcomeStatus.FAILED, None, list(st.errors), st.handouts)
        if key not in self._queue:
            self._queue.appendleft(key)
            self.requeued += 1
        status = OutcomeStatus.RETRY if counted else OutcomeStatus.REQUEUED
        return Outcome(key, status, None, list(st.errors), st.handouts)

    def _retire(self, rec, lost_keys):
        rec.lost_keys = set(lost_keys)
        self._retired[rec.lease_id] = rec
        while len(self._retired) > self.RETIRED_LEASES:
            self._retired.popitem(last=False)

    def _lose(self, lease_ids, reason, executing=None):
        """Re-queue the outstanding tasks of these leases; the task in ``executing`` counts as a failure."""
        per_lease = {}
        for lid in sorted(lease_ids, reverse=True):  # the oldest lease's tasks end up at the very front
            rec = self._leases.get(lid)
            if rec is None:
                continue
            lease_outcomes = []
            lost = []
            for key in list(reversed(rec.keys)):  # re-queued at the front, in their original order
                st = self._tasks.get(key)
                if st is None or st.lease_id != lid:
                    continue
                lost.append(key)
                if key == executing:
                    st.failures += 1
                    st.errors.append(f"{reason} while evaluating it")
                    lease_outcomes.append(self._retry_or_fail(key))
                else:
                    st.losses += 1
                    if st.losses >= self.max_losses:
                        st.errors.append(f"lost {st.losses} times ({reason})")
                    lease_outcomes.append(self._retry_or_fail(key, counted=False))
            per_lease[lid] = list(reversed(lease_outcomes))
            self._leases.pop(lid, None)
            self._retire(rec, lost)
        return [o for lid in sorted(per_lease) for o in per_lease[lid]]

    def worker_gone(self, worker):
        """The worker's liveliness token disappeared: re-queue its leased tasks at once.

        The first unfinished task of its oldest lease is the one it was evaluating: that counts as an attempt.
        """
        lids = sorted(lid for lid, rec in self._leases.items() if rec.worker == worker)
        executing = None
        if lids:
            keys = [k for k in self._leases[lids[0]].keys if k in self._tasks]
            executing = keys[0] if keys else None
        return self._lose(lids, f"worker {worker} disappeared", executing)

    def revoke(self, worker):
        """Take back every lease of ``worker`` (no longer trusted) without counting attempts."""
        lids = [lid for lid, rec in self._leases.items() if rec.worker == worker]
        outcomes = self._lose(lids, f"worker {worker} is not trusted")
        for lid in lids:  # its late results must not count either
            self._retired.pop(lid, None)
        return outcomes

    def expire(self, now):
        """Re-queue the tasks of leases whose deadline has passed."""
        lids = [lid for lid, rec in self._leases.items() if rec.deadline <= now]
        return self._lose(lids, "lease expired")

    def workers_with_leases(self):
        """Workers currently holding leases."""
        return {rec.worker for rec in self._leases.values()}
