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
    lid, deadline, got, token = s.lease("w0", 10, 0.0, 1, now=0.0)
    assert [t.index for t in got] == [0, 1, 2] and all(t.attempt == 1 for t in got)
    assert deadline == pytest.approx(60.0) and len(token) == 32
    assert s.queued == 2 and s.outstanding == 5
    assert s.complete(R(got[0].key), True, lid, token).status == "accepted"
    assert s.complete(R(got[0].key), True, lid, token).status == "duplicate"
    assert s.complete(R(("joint", 9, 9, 9)), True, lid, token).status == "duplicate"
    assert s.duplicates == 2
    with pytest.raises(ValueError, match="already outstanding"):
        s.add([T("joint", 0, 0, 1)])


def test_results_need_the_token_of_a_lease_holding_the_task():
    s = Scheduler(batch_size=2)
    s.add(tasks(4))
    lid_a, _, a, tok_a = s.lease("w0", 10, 0.0, 2, 0.0)
    lid_b, _, b, tok_b = s.lease("w1", 10, 0.0, 2, 0.0)
    assert tok_a != tok_b
    for lid, tok in ((None, None), (lid_a, None), (lid_a, "0" * 32), (lid_a, tok_b), (lid_b, tok_b), (lid_b, tok_a)):
        assert s.complete(R(a[0].key), True, lid, tok).status == "rejected"
    assert s.complete(R(a[0].key), True, 99, tok_a).status == "stale"  # an id it never issued
    # an error result from a non-holder pushes nothing towards "failed"
    for _ in range(5):
        assert s.complete(R(a[1].key, error="forged"), False, lid_b, tok_b).status == "rejected"
    assert s.rejected == 11 and s.outstanding == 4
    assert s.complete(R(a[1].key), True, lid_a, tok_a).status == "accepted"


def test_adaptive_batch_sizes():
    s = Scheduler(target_lease_seconds=0.2)
    s.add(tasks(400))
    assert s.batch_for(256, 0.0, 1) == 1  # unknown speed
    assert s.batch_for(256, 0.001, 1) == 200  # 0.2 s of work
    assert s.batch_for(256, 0.0001, 1) == 200  # 2000 wanted: half the queue (the worker prefetches a lease)
    assert s.batch_for(256, 0.001, 2) == 100  # and half of an even share with two workers
    assert s.batch_for(256, 0.001, 8) == 25
    assert s.batch_for(256, 0.001, 100) == 20  # but never less than min_lease_seconds (0.02 s) of work
    assert s.batch_for(256, 0.0001, 2) == 200
    fine = Scheduler(target_lease_seconds=0.2, min_lease_seconds=0.0)
    fine.add(tasks(400))
    assert fine.batch_for(256, 0.0001, 100) == 2  # without the floor: half an even share of 100 workers
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="min_lease_seconds"):
            Scheduler(min_lease_seconds=bad)
    assert s.batch_for(256, 0.1, 1) == 2
    assert s.batch_for(256, 1.0, 1) == 1
    assert s.batch_for(8, 0.001, 1) == 8  # the worker's own limit
    # hostile speeds never raise and never exceed the limits
    for speed in (5e-324, 0.0, -1.0, float("inf"), float("nan"), 1e300):
        assert 1 <= s.batch_for(256, speed, 1) <= 256


def test_lease_deadline_is_the_lease_timeout_and_leases_fit_in_it():
    s = Scheduler(batch_size=10, lease_timeout=5.0)
    s.add(tasks(10))
    _, deadline, got, _ = s.lease("w0", 10, 0.5, 1, now=100.0)
    assert deadline == pytest.approx(5.0)
    assert len(got) == 2  # 0.5 s per task: at most a fifth of the timeout of work
    _, deadline, got, _ = s.lease("w0", 10, float("inf"), 1, now=100.0)
    assert deadline == pytest.approx(5.0) and len(got) == 1


def test_lost_leases_do_not_count_as_attempts():
    s = Scheduler(batch_size=1, lease_timeout=5.0, max_attempts=2, max_losses=5)
    s.add(tasks(1))
    for i in range(4):  # expiries (frozen or partitioned workers, router restarts): re-queued, not counted
        s.lease(f"w{i}", 10, 0.0, 1, now=10.0 * i)
        (o,) = s.expire(10.0 * i + 5.0)
        assert o.status == "requeued"
    s.lease("w9", 10, 0.0, 1, now=100.0)
    (o,) = s.expire(105.0)
    assert o.status == "failed" and "lost 5 times" in o.errors[-1]  # the separate, high cap


def test_dead_worker_counts_only_the_task_it_was_evaluating():
    s = Scheduler(batch_size=2, max_attempts=2)
    s.add(tasks(6))
    s.lease("w0", 10, 0.0, 1, 0.0)  # the lease it evaluates
    s.lease("w0", 10, 0.0, 1, 0.0)  # the lease it prefetched
    lost = s.worker_gone("w0")
    assert [(o.key[3], o.status) for o in lost] == [(0, "retry"), (1, "requeued"), (2, "requeued"),
                                                   (3, "requeued")]
    lid, _, c, _ = s.lease("w1", 10, 0.0, 2, 0.0)
    assert [t.index for t in c] == [0, 1] and all(t.attempt == 2 for t in c)
    assert s.worker_gone("w0") == []
    # a task that kills every worker that evaluates it fails after max_attempts
    (o0, o1) = s.worker_gone("w1")
    assert (o0.key[3], o0.status) == (0, "failed") and o1.status == "requeued"


def test_killed_twice_while_idle_costs_nothing():
    # a worker killed right after it took a lease, twice: only the first task of each lease is at risk, and with
    # results from the next holder nothing fails
    s = Scheduler(batch_size=3, max_attempts=2)
    s.add(tasks(3))
    s.lease("w0", 10, 0.0, 1, 0.0)
    s.worker_gone("w0")
    lid, _, got, tok = s.lease("w1", 10, 0.0, 1, 0.0)
    assert [s.complete(R(t.key), True, lid, tok).status for t in got] == ["accepted"] * 3


def test_expired_leases_and_late_results():
    s = Scheduler(batch_size=1, lease_timeout=5.0)
    s.add(tasks(1))
    lid, _, (t,), tok = s.lease("w0", 10, 0.0, 1, now=0.0)
    assert s.expire(4.9) == []
    (o,) = s.expire(5.0)
    assert o.status == "requeued" and s.queued == 1
    lid2, _, (t2,), tok2 = s.lease("w1", 10, 0.0, 1, now=6.0)
    assert t2.attempt == 2
    # the frozen worker wakes up and answers first with its (lost) lease's token: its result wins
    assert s.complete(R(t.key), True, lid, tok).status == "accepted"
    assert s.complete(R(t2.key), True, lid2, tok2).status == "duplicate"
    assert s.outstanding == 0 and s.leases == {}


def test_failing_task_is_failed_after_max_attempts():
    s = Scheduler(batch_size=1, max_attempts=3)
    s.add(tasks(1))
    statuses = []
    for i in range(3):
        lid, _, (t,), tok = s.lease(f"w{i}", 10, 0.0, 1, 0.0)
        statuses.append(s.complete(R(t.key, error=f"boom {i}"), False, lid, tok))
    assert [o.status for o in statuses] == ["retry", "retry", "failed"]
    assert statuses[-1].errors == ["boom 0", "boom 1", "boom 2"]
    assert s.outstanding == 0 and s.queued == 0


def test_results_for_leases_of_another_coordinator_are_stale_not_rejected():
    # after a resume, late results of the previous coordinator's leases are not forgeries
    from coordinator.scheduler import OutcomeStatus

    before, now = Scheduler(batch_size=2), Scheduler(batch_size=2)
    before.add(tasks(4))
    now.add(tasks(4))
    old_id, _, got, old_token = before.lease("w0", 4, 0.0, 2, 0.0)
    new_id, _, _, _ = now.lease("w1", 4, 0.0, 2, 0.0)
    assert not now.issued(old_id) and now.issued(new_id)
    assert now.complete(R(got[0].key), True, old_id, old_token).status == OutcomeStatus.STALE
    assert (now.stale, now.rejected) == (1, 0)
    # a lease of this coordinator with a wrong token is still rejected
    assert now.complete(R(got[0].key), True, new_id, "0" * 32).status == OutcomeStatus.REJECTED
    assert now.rejected == 1
