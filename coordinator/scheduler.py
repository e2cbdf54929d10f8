"""Work distribution by pull with leases: a queue of tasks, leases with deadlines, retries and deduplication.

Pure bookkeeping without I/O or clocks of its own (every call gets ``now``), so it is tested directly.

* ``lease(worker, ...)`` hands the oldest queued tasks to a free worker until a deadline; each hand-out is one
  attempt of the task.
* ``complete(result)`` accepts the first result for a task key (space, run, generation, index); duplicates and
  results for tasks that are not outstanding are dropped and counted.
* ``worker_gone(worker)`` (liveliness DELETE) and ``expire(now)`` (a frozen or partitioned worker) put the tasks of
  those leases back at the front of the queue.
* A task whose attempts end in an error or a lost lease ``max_attempts`` times is finalised as failed; the caller
  gives it a finite penalty reward.
"""
from __future__ import annotations

import math
from collections import OrderedDict, deque
from dataclasses import dataclass, field

__all__ = ["Scheduler", "LeaseRecord", "Outcome"]


@dataclass
class LeaseRecord:
    lease_id: int
    worker: str
    keys: list
    deadline: float


@dataclass
class _TaskState:
    task: object
    attempts: int = 0
    lease_id: int | None = None
    errors: list = field(default_factory=list)


@dataclass
class Outcome:
    """What ``complete``/``worker_gone``/``expire`` decided for one task."""

    key: tuple
    status: str  # "accepted", "duplicate", "retry", "failed"
    result: object = None
    errors: list = field(default_factory=list)


class Scheduler:
    """Task queue and lease table.

    Parameters
    ----------
    max_attempts : int, optional (default: 3)
        Attempts (hand-outs that ended in an error or a lost lease) before a task is failed.
    lease_timeout : float, optional (default: 60.0)
        Minimum lease duration [s]; leases last ``max(lease_timeout, 5 * predicted work)``.
    target_lease_seconds : float, optional (default: 0.1)
        Adaptive batching: a lease carries about this much work for the requesting worker [s].
    batch_size : int, optional
        A fixed number of tasks per lease instead of the adaptive rule.
    """

    def __init__(self, max_attempts=3, lease_timeout=60.0, target_lease_seconds=0.1, batch_size=None):
        self.max_attempts = int(max_attempts)
        self.lease_timeout = float(lease_timeout)
        self.target_lease_seconds = float(target_lease_seconds)
        self.batch_size = None if batch_size is None else int(batch_size)
        self._queue = deque()  # keys, oldest first
        self._tasks = OrderedDict()  # key -> _TaskState for every outstanding task
        self._leases = {}  # lease_id -> LeaseRecord
        self._next_lease = 1
        self.duplicates = 0
        self.stale = 0
        self.requeued = 0

    # -- queue --------------------------------------------------------------------------------------------------
    def add(self, tasks):
        """Queue new tasks (objects with a ``key``)."""
        for t in tasks:
            if t.key in self._tasks:
                raise ValueError(f"Task {t.key} is already outstanding")
            self._tasks[t.key] = _TaskState(t)
            self._queue.append(t.key)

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
        """How many tasks to put in a lease for a worker."""
        if self.batch_size is not None:
            return max(1, min(self.batch_size, max_tasks))
        if seconds_per_task > 0:
            n = int(self.target_lease_seconds / seconds_per_task)
        else:
            n = 1  # unknown speed: start small, the worker reports its speed with the next request
        # leave work for the others (workers prefetch one lease ahead): at most half an even share of the queue
        share = math.ceil(len(self._queue) / (2 * max(1, n_workers)))
        return max(1, min(n, max_tasks, share))

    def lease(self, worker, max_tasks, seconds_per_task, n_workers, now):
        """Lease queued tasks to ``worker``; returns (lease_id, deadline, tasks) or None when nothing is queued.

        Every task's ``attempt`` is set to its hand-out count (1 for the first).
        """
        if not self._queue:
            return None
        n = self.batch_for(max_tasks, seconds_per_task, n_workers)
        lease_id = self._next_lease
        self._next_lease += 1
        keys, tasks = [], []
        while self._queue and len(keys) < n:
            key = self._queue.popleft()
            st = self._tasks[key]
            st.attempts += 1
            st.lease_id = lease_id
            st.task.attempt = st.attempts
            keys.append(key)
            tasks.append(st.task)
        predicted = max(seconds_per_task, 0.0) * len(keys)
        deadline = now + max(self.lease_timeout, 5.0 * predicted)
        self._leases[lease_id] = LeaseRecord(lease_id, worker, keys, deadline)
        return lease_id, deadline - now, tasks

    # -- results ------------------------------------------------------------------------------------------------
    def _release(self, key):
        st = self._tasks[key]
        rec = self._leases.get(st.lease_id)
        if rec is not None:
            rec.keys = [k for k in rec.keys if k != key]
            if not rec.keys:
                del self._leases[rec.lease_id]
        st.lease_id = None
        return st

    def complete(self, result, ok):
        """Record a worker's result for ``result.key``.

        Parameters
        ----------
        result : object with ``key`` and ``error``
        ok : bool
            The worker evaluated the task (status ok); False for an error result.

        Returns
        -------
        Outcome
            "accepted" (ok, first result), "duplicate" (not outstanding: already done or never queued),
            "retry" (error, queued again) or "failed" (error on the last attempt).
        """
        key = result.key
        st = self._tasks.get(key)
        if st is None:
            self.duplicates += 1
            return Outcome(key, "duplicate", result)
        if st.lease_id is None and key in self._queue:
            # a late answer from an earlier, expired lease: still the first result, so take it
            self._queue.remove(key)
        if ok:
            self._release(key)
            del self._tasks[key]
            return Outcome(key, "accepted", result)
        st.errors.append(result.error)
        return self._retry_or_fail(key)

    def _retry_or_fail(self, key):
        st = self._release(key)
        if st.attempts >= self.max_attempts:
            del self._tasks[key]
            if key in self._queue:
                self._queue.remove(key)
            return Outcome(key, "failed", None, list(st.errors))
        if key not in self._queue:
            self._queue.appendleft(key)
            self.requeued += 1
        return Outcome(key, "retry", None, list(st.errors))

    def _lose(self, lease_ids, reason):
        outcomes = []
        for lid in lease_ids:
            rec = self._leases.get(lid)
            if rec is None:
                continue
            lease_outcomes = []
            for key in list(reversed(rec.keys)):  # re-queued at the front, in their original order
                st = self._tasks.get(key)
                if st is None or st.lease_id != lid:
                    continue
                st.errors.append(reason)
                lease_outcomes.append(self._retry_or_fail(key))
            outcomes.extend(reversed(lease_outcomes))
            self._leases.pop(lid, None)
        return outcomes

    def worker_gone(self, worker):
        """The worker's liveliness token disappeared: re-queue its leased tasks at once."""
        lids = [lid for lid, rec in self._leases.items() if rec.worker == worker]
        return self._lose(lids, f"worker {worker} disappeared")

    def expire(self, now):
        """Re-queue the tasks of leases whose deadline has passed."""
        lids = [lid for lid, rec in self._leases.items() if rec.deadline <= now]
        return self._lose(lids, "lease expired")

    def workers_with_leases(self):
        """Workers currently holding leases."""
        return {rec.worker for rec in self._leases.values()}
