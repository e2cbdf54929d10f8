from dataclasses import dataclass

import pytest

from coordinator.scheduler import Scheduler


@dataclass
class T:
    space: str
    run: int
    generation: int
    index: int
    attempt: int = 0

    @property
    def key(self):
        return (self.space, self.run, self.generation, self.index)


@dataclass
class R:
    key: tuple
    error: str = ""


def tasks(n, run=0, gen=0):
    return [T("joint", run, gen, i) for i in range(n)]


def test_lease_complete_and_duplicates():
    s = Scheduler(batch_size=3)
    s.add(tasks(5))
    lid, deadline, got = s.lease("w0", 10, 0.0, 1, now=0.0)
    assert [t.index for t in got] == [0, 1, 2] and all(t.attempt == 1 for t in got)
    assert deadline == pytest.approx(60.0)
    assert s.queued == 2 and s.outstanding == 5
    assert s.complete(R(got[0].key), True).status == "accepted"
    assert s.complete(R(got[0].key), True).status == "duplicate"
    assert s.complete(R(("joint", 9, 9, 9)), True).status == "duplicate"
    assert s.duplicates == 2
    with pytest.raises(ValueError, match="already outstanding"):
        s.add([T("joint", 0, 0, 1)])


def test_adaptive_batch_sizes():
    s = Scheduler(target_lease_seconds=0.2)
    s.add(tasks(400))
    assert s.batch_for(256, 0.0, 1) == 1  # unknown speed
    assert s.batch_for(256, 0.001, 1) == 200  # 0.2 s of work
    assert s.batch_for(256, 0.0001, 1) == 200  # 2000 wanted: half the queue (the worker prefetches a lease)
    assert s.batch_for(256, 0.0001, 2) == 100  # and half of an even share with two workers
    assert s.batch_for(256, 0.1, 1) == 2
    assert s.batch_for(256, 1.0, 1) == 1
    assert s.batch_for(8, 0.001, 1) == 8  # the worker's own limit


def test_dead_worker_tasks_are_requeued_first():
    s = Scheduler(batch_size=2)
    s.add(tasks(4))
    _, _, a = s.lease("w0", 10, 0.0, 2, 0.0)
    _, _, b = s.lease("w1", 10, 0.0, 2, 0.0)
    lost = s.worker_gone("w0")
    assert [o.status for o in lost] == ["retry", "retry"]
    _, _, c = s.lease("w1", 10, 0.0, 2, 0.0)
    assert [t.index for t in c] == [0, 1] and all(t.attempt == 2 for t in c)
    assert s.worker_gone("w0") == []


def test_expired_leases_and_late_results():
    s = Scheduler(batch_size=1, lease_timeout=5.0)
    s.add(tasks(1))
    _, _, (t,) = s.lease("w0", 10, 0.0, 1, now=0.0)
    assert s.expire(4.9) == []
    (o,) = s.expire(5.0)
    assert o.status == "retry" and s.queued == 1
    _, _, (t2,) = s.lease("w1", 10, 0.0, 1, now=6.0)
    assert t2.attempt == 2
    # the frozen worker wakes up and answers first: its result wins, the second one is a duplicate
    assert s.complete(R(t.key), True).status == "accepted"
    assert s.complete(R(t2.key), True).status == "duplicate"
    assert s.outstanding == 0 and s.leases == {}


def test_failing_task_is_failed_after_max_attempts():
    s = Scheduler(batch_size=1, max_attempts=3)
    s.add(tasks(1))
    statuses = []
    for i in range(3):
        _, _, (t,) = s.lease(f"w{i}", 10, 0.0, 1, 0.0)
        statuses.append(s.complete(R(t.key, error=f"boom {i}"), False))
    assert [o.status for o in statuses] == ["retry", "retry", "failed"]
    assert statuses[-1].errors == ["boom 0", "boom 1", "boom 2"]
    assert s.outstanding == 0 and s.queued == 0
    # lost leases count as attempts too (a candidate that crashes every worker)
    s.add(tasks(1, run=1))
    outcomes = []
    for i in range(3):
        s.lease(f"w{i}", 10, 0.0, 1, 0.0)
        outcomes.extend(s.worker_gone(f"w{i}"))
    assert [o.status for o in outcomes] == ["retry", "retry", "failed"]


def test_lease_deadline_scales_with_predicted_work():
    s = Scheduler(batch_size=10, lease_timeout=1.0)
    s.add(tasks(10))
    _, deadline, got = s.lease("w0", 10, 0.5, 1, now=100.0)
    assert len(got) == 10 and deadline == pytest.approx(25.0)
