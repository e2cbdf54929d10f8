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


def test_settings_are_every_constructor_argument_but_trusted():
    import inspect

    custom = Scheduler(max_attempts=5, lease_timeout=9.0, target_lease_seconds=0.7, batch_size=11, max_losses=7,
                       min_lease_seconds=0.5, speculate=False, min_delivered=3, trusted=("me",))
    settings = custom.settings()
    assert set(settings) == set(inspect.signature(Scheduler).parameters) - {"trusted"}
    assert Scheduler(**settings).settings() == settings != Scheduler().settings()
    assert settings["batch_size"] == 11 and settings["speculate"] is False


def test_lease_complete_and_duplicates():
    s = Scheduler(min_delivered=1, batch_size=3)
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
    s = Scheduler(min_delivered=1, batch_size=2)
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
    s = Scheduler(min_delivered=1, target_lease_seconds=0.2)
    s.add(tasks(400))
    assert s.batch_for(256, 0.0, 1) == 1  # unknown speed
    assert s.batch_for(256, 0.001, 1) == 200  # 0.2 s of work
    assert s.batch_for(256, 0.0001, 1) == 200  # 2000 wanted: half the queue (the worker prefetches a lease)
    assert s.batch_for(256, 0.001, 2) == 100  # and half of an even share with two workers
    assert s.batch_for(256, 0.001, 8) == 25
    assert s.batch_for(256, 0.001, 100) == 20  # but never less than min_lease_seconds (0.02 s) of work
    assert s.batch_for(256, 0.0001, 2) == 200
    fine = Scheduler(min_delivered=1, target_lease_seconds=0.2, min_lease_seconds=0.0)
    fine.add(tasks(400))
    assert fine.batch_for(256, 0.0001, 100) == 2  # without the floor: half an even share of 100 workers
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="min_lease_seconds"):
            Scheduler(min_delivered=1, min_lease_seconds=bad)
    assert s.batch_for(256, 0.1, 1) == 2
    assert s.batch_for(256, 1.0, 1) == 1
    assert s.batch_for(8, 0.001, 1) == 8  # the worker's own limit
    # hostile speeds never raise and never exceed the limits
    for speed in (5e-324, 0.0, -1.0, float("inf"), float("nan"), 1e300):
        assert 1 <= s.batch_for(256, speed, 1) <= 256


def test_lease_deadline_is_the_lease_timeout_and_leases_fit_in_it():
    s = Scheduler(min_delivered=1, batch_size=10, lease_timeout=5.0)
    s.add(tasks(10))
    _, deadline, got, _ = s.lease("w0", 10, 0.5, 1, now=100.0)
    assert deadline == pytest.approx(5.0)
    assert len(got) == 2  # 0.5 s per task: at most a fifth of the timeout of work
    _, deadline, got, _ = s.lease("w0", 10, float("inf"), 1, now=100.0)
    assert deadline == pytest.approx(5.0) and len(got) == 1


def test_lost_leases_do_not_count_as_attempts():
    s = Scheduler(min_delivered=1, batch_size=2, lease_timeout=5.0, max_attempts=1, max_losses=5)
    s.add(tasks(2))
    for i in range(4):  # expiries and losses in infrastructure events: re-queued, not counted
        s.lease(f"w{i}", 10, 0.0, 1, now=10.0 * i)
        assert [o.status for o in s.expire(10.0 * i + 5.0, infrastructure=True)] == ["requeued"] * 2
    s.lease("w9", 10, 0.0, 1, now=100.0)
    (o, _) = s.expire(105.0, infrastructure=True)
    assert o.status == "failed" and "lost 5 times" in o.errors[-1]  # the separate, high cap


def _warm(s, worker, now=0.0):
    """Let ``worker`` deliver one result of a fresh task (it then counts as experienced: ``min_delivered=1``)."""
    s.add([T("warm", 0, 0, len(s._delivered))], front=True)
    lid, _, (t,), tok = s.lease(worker, 1, 0.0, 1, now)
    assert t.space == "warm" and s.complete(R(t.key), True, lid, tok).status == "accepted"


def test_a_death_among_several_tasks_charges_none_and_isolates_them():
    s = Scheduler(min_delivered=1, batch_size=2, max_attempts=1)
    s.add(tasks(6))
    s.lease("w0", 10, 0.0, 1, 0.0)  # the lease it evaluates
    s.lease("w0", 10, 0.0, 1, 0.0)  # the lease it prefetched
    lost = s.worker_gone("w0", 1.0)
    assert [(o.key[3], o.status) for o in lost] == [(i, "isolated") for i in range(4)]
    assert s.suspects == 4 and s.queued == 6 and s.isolated == 4
    _warm(s, "w1", 1.0)
    lid, _, got, tok = s.lease("w1", 10, 0.0, 1, 1.5)  # within a second of the death (more losses may follow) ...
    assert [t.index for t in got] == [4, 5]  # ... ordinary work, not a suspect
    assert [s.complete(R(t.key), True, lid, tok).status for t in got] == ["accepted"] * 2
    # one suspect at a time, in a lease of its own, to a worker that holds nothing else
    lid, _, (t,), tok = s.lease("w1", 10, 0.0, 1, 1.0 + s.SETTLE_S)
    assert t.index == 0 and t.attempt == 2
    assert s.lease("w1", 10, 0.0, 1, 2.5) is None  # not even ordinary work while it evaluates the suspect alone
    assert s.complete(R(t.key), True, lid, tok).status == "accepted"
    # suspects go before ordinary work
    s.add([T("joint", 1, 0, 0)])
    _, _, (t,), _ = s.lease("w1", 10, 0.0, 1, 2.5)
    assert t.index == 1 and s.lease("w1", 10, 0.0, 1, 2.5) is None and s.suspects == 2
    assert s.worker_gone("w0", 2.0) == []


def test_a_poison_fails_after_max_attempts_deaths_while_evaluated_alone():
    s = Scheduler(min_delivered=1, batch_size=8, max_attempts=3, lease_timeout=10.0)
    s.YOUNG_WAIT_S = 1e9  # every worker here is warmed up first
    s.add(tasks(16))
    poison = ("joint", 0, 0, 5)
    s.lease("w0", 10, 0.0, 1, 0.0)
    s.lease("w0", 10, 0.0, 1, 0.0)
    s.worker_gone("w0", 0.5)  # died on the poison inside a lease of 8: nobody is charged
    now, deaths, outcomes = 0.5 + s.SETTLE_S, 0, []
    for i in range(1, 40):
        worker = f"w{i}"
        _warm(s, worker, now)
        granted = s.lease(worker, 10, 0.0, 1, now)
        if granted is None:
            break
        lid, _, (t,), tok = granted
        if t.key == poison:  # it kills every worker that evaluates it
            deaths += 1
            outcomes += s.worker_gone(worker, now + 0.01)
        else:
            assert s.complete(R(t.key), True, lid, tok).status == "accepted"
        outcomes += s.expire(now + 0.02)
        now += s.SETTLE_S  # deaths in quick succession: each worker took the poison after the death before
    assert deaths == 3 and s.outstanding == 1 and s.queued == 0  # condemned, not yet failed
    assert [o.status for o in outcomes if o.key == poison] == ["retry"] * 3
    (o,) = s.expire(now + 10.0)  # when the last death's lease would have expired
    assert o.key == poison and o.status == "failed" and len(o.errors) == 3
    assert "died" not in str(o.errors[:0]) and all("while evaluating it alone" in e for e in o.errors)
    assert s.outstanding == 0


def test_a_condemned_task_is_still_accepted_from_its_frozen_holder():
    s = Scheduler(min_delivered=1, batch_size=1, max_attempts=1, lease_timeout=10.0)
    s.add(tasks(1))
    s.lease("w0", 10, 0.0, 1, 0.0)
    s.worker_gone("w0", 0.0)
    _warm(s, "w1")
    lid, _, (t,), tok = s.lease("w1", 10, 0.0, 1, 1.5)
    (o,) = s.worker_gone("w1", 2.0)  # the router dropped it: frozen, not dead
    assert o.status == "retry" and s.expire(5.0) == []
    assert s.complete(R(t.key), True, lid, tok).status == "accepted"
    assert s.expire(20.0) == [] and s.outstanding == 0


def test_deaths_in_one_infrastructure_event_charge_nothing():
    # a router restart: every worker's token goes at once; their leases were granted before the first loss
    s = Scheduler(min_delivered=1, batch_size=2, max_attempts=1)
    s.add(tasks(8))
    for w in ("w0", "w1"):
        _warm(s, w)
    s.lease("w0", 10, 0.0, 1, 0.0)
    s.lease("w1", 10, 0.0, 1, 0.0)
    first = s.worker_gone("w0", 5.0)
    assert [o.status for o in first] == ["isolated"] * 2
    second = s.worker_gone("w1", 5.2)
    assert [o.status for o in second] == ["requeued"] * 2
    assert s.suspects == 0 and s.queued == 8  # the first worker's tasks are ordinary again
    # an isolated lease lost in such an event is refunded
    s = Scheduler(min_delivered=1, batch_size=2, max_attempts=1, lease_timeout=10.0)
    s.add(tasks(3))
    for w in ("w0", "w1", "w2"):
        _warm(s, w)
    s.lease("w0", 10, 0.0, 1, 0.0)
    s.worker_gone("w0", 0.0)
    s.lease("w1", 10, 0.0, 1, 1.0)  # the suspect, alone
    s.lease("w2", 10, 0.0, 1, 1.0)  # the other suspect, alone
    assert s.worker_gone("w1", 20.0)[0].status == "retry"  # alone: a strike (of one identity: not charged yet)
    assert s.charged(tasks(3)[1].key) == 0 or s.charged(tasks(3)[2].key) == 0
    assert [o.status for o in s.worker_gone("w2", 20.5)] == ["requeued"]  # the same event: its strike refunded
    assert s.refunded == 1 and s.queued == 3 and s.suspects == 0 and s.expire(100.0) == []
    # the caller knows better (the coordinator was frozen): nothing is charged or isolated
    s = Scheduler(min_delivered=1, batch_size=2, max_attempts=1)
    s.add(tasks(2))
    s.lease("w0", 10, 0.0, 1, 0.0)
    assert [o.status for o in s.worker_gone("w0", 1.0, infrastructure=True)] == ["requeued"] * 2


def test_new_workers_get_suspects_only_when_nobody_else_took_them():
    s = Scheduler(min_delivered=1, batch_size=1, max_attempts=1)
    s.add(tasks(2))
    s.lease("w0", 10, 0.0, 1, 0.0)
    s.worker_gone("w0", 0.0)  # task 0 is a suspect, task 1 ordinary
    _, _, (t,), _ = s.lease("fresh", 10, 0.0, 1, 1.0)
    assert t.index == 1  # a brand-new worker gets ordinary work first
    assert s.lease("fresh2", 10, 0.0, 1, 1.0) is None  # and not the suspect while it is young
    _, _, (t,), _ = s.lease("fresh2", 10, 0.0, 1, 1.0 + s.YOUNG_WAIT_S)
    assert t.index == 0  # unless the suspect waited for long


def test_hung_task_evaluated_alone_is_charged():
    s = Scheduler(min_delivered=1, batch_size=1, max_attempts=2, lease_timeout=5.0)
    s.add(tasks(1))
    s.lease("w0", 10, 0.0, 1, 0.0)
    (o,) = s.expire(5.0)
    assert o.status == "isolated"
    _warm(s, "w1", 5.0)
    s.lease("w1", 10, 0.0, 1, 5.0)
    (o,) = s.expire(10.0)
    assert o.status == "retry" and "no answer within the lease timeout" in o.errors[-1]


def test_stragglers_get_a_copy_and_the_first_result_wins():
    s = Scheduler(min_delivered=1)
    s.add(tasks(4))
    slow_lid, _, slow, slow_tok = s.lease("slow", 10, 0.001, 1, 0.0)  # predicted at 1 ms per task ...
    assert len(slow) == 4 and s.queued == 0
    assert s.lease("fast", 10, 0.001, 2, 0.001) is None  # not overdue, and not sooner
    assert s.lease("fast", 10, 0.001, 2, 0.5) is None  # a moment late is not overdue
    lid, _, copies, tok = s.lease("fast", 10, 0.001, 2, 1.5)  # ... but still busy after 1.5 s
    assert [t.index for t in copies] == [0, 1, 2, 3] and s.speculated == 4
    assert all(t.attempt == 1 for t in copies)  # a copy is not another attempt
    assert s.lease("other", 10, 0.001, 3, 1.5) is None  # one copy only
    assert s.complete(R(copies[3].key), True, lid, tok).status == "accepted"
    assert s.complete(R(slow[3].key), True, slow_lid, slow_tok).status == "duplicate"
    assert s.worker_gone("fast", 1.6) == []  # the straggler still holds tasks 0-2: nothing is re-queued
    assert s.queued == 0 and s.outstanding == 3
    assert s.complete(R(slow[0].key), True, slow_lid, slow_tok).status == "accepted"
    # a worker that reports itself much faster than a slow holder takes over the holder's last tasks at once
    s = Scheduler(min_delivered=1, batch_size=1)
    s.add(tasks(2))
    s.lease("slow", 10, 0.5, 1, 0.0)
    lid, _, (mine,), tok = s.lease("fast", 10, 0.001, 2, 0.0)
    assert s.lease("fast", 10, 0.001, 2, 0.01) is None  # not while it holds a lease (a prefetch)
    s.complete(R(mine.key), True, lid, tok)
    _, _, (c,), _ = s.lease("fast", 10, 0.001, 2, 0.05)
    assert c.index == 0
    s = Scheduler(min_delivered=1, speculate=False)
    s.add(tasks(1))
    s.lease("slow", 10, 0.5, 1, 0.0)
    assert s.lease("fast", 10, 0.001, 2, 100.0) is None


def test_killed_twice_while_idle_costs_nothing():
    # two new workers killed right after they took their leases: nothing is charged, and with results from the next
    # holder nothing fails
    s = Scheduler(min_delivered=1, batch_size=3, max_attempts=1)
    s.add(tasks(6))
    s.lease("w0", 10, 0.0, 1, 0.0)
    s.lease("w1", 10, 0.0, 1, 0.0)
    for i in range(2):
        assert {o.status for o in s.worker_gone(f"w{i}", 10.0 * i + 1)} == {"isolated"}
    for _ in range(6):  # they waited long enough for any worker, one at a time
        lid, _, (t,), tok = s.lease("w9", 10, 0.0, 1, 30.0)
        assert s.complete(R(t.key), True, lid, tok).status == "accepted"
    assert s.outstanding == 0


def test_expired_leases_and_late_results():
    s = Scheduler(min_delivered=1, batch_size=1, lease_timeout=5.0)
    s.add(tasks(1))
    lid, _, (t,), tok = s.lease("w0", 10, 0.0, 1, now=0.0)
    assert s.expire(4.9) == []
    (o,) = s.expire(5.0)
    assert o.status == "isolated" and s.queued == 1
    lid2, _, (t2,), tok2 = s.lease("w1", 10, 0.0, 1, now=11.0)
    assert t2.attempt == 2
    # the frozen worker wakes up and answers first with its (lost) lease's token: its result wins
    assert s.complete(R(t.key), True, lid, tok).status == "accepted"
    assert s.complete(R(t2.key), True, lid2, tok2).status == "duplicate"
    assert s.outstanding == 0 and s.leases == {}


def test_failing_task_is_failed_after_max_attempts():
    s = Scheduler(min_delivered=1, batch_size=1, max_attempts=3)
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

    before, now = Scheduler(min_delivered=1, batch_size=2), Scheduler(min_delivered=1, batch_size=2)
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


def test_suspects_wait_for_an_experienced_worker():
    # a worker killed young after a few results must not be the one that evaluates a suspect alone
    s = Scheduler(batch_size=1, max_attempts=1)
    s.add(tasks(40))

    def deliver(worker, n, now):
        for _ in range(n):
            lid, _, (t,), tok = s.lease(worker, 1, 0.0, 1, now)
            assert s.complete(R(t.key), True, lid, tok).status == "accepted"

    deliver("old", s.min_delivered, 0.0)  # experienced
    deliver("young", 1, 0.0)  # not yet
    old_lid, _, (held,), old_tok = s.lease("old", 1, 0.0, 1, 0.0)  # an ordinary lease it holds
    s.lease("dead", 1, 0.0, 1, 0.0)
    s.worker_gone("dead", 0.0)  # its task is a suspect
    now = s.SETTLE_S
    lid, _, _, _ = s.lease("young", 1, 0.0, 1, now)
    assert s.leases[lid].kind == "normal" and s.suspects == 1  # ordinary work for the young worker
    assert s.lease("old", 1, 0.0, 1, now) is None  # the experienced one gets nothing more while it holds a lease
    s.complete(R(held.key), True, old_lid, old_tok)
    lid, _, _, _ = s.lease("old", 1, 0.0, 1, now)  # and then the suspect, alone
    assert s.leases[lid].kind == "isolated" and s.suspects == 0


def test_a_worker_claiming_to_be_very_fast_cannot_hoard_the_queue():
    s = Scheduler(min_delivered=1)
    s.add(tasks(4096))
    held = 0
    for _ in range(10):  # it asks again and again, never delivering
        granted = s.lease("hoarder", 4096, 1e-9, 2, now=0.0)
        if granted is not None:
            held += len(granted[2])
    # at most 3 leases, each at most half an even share of what is queued (the share of an honest worker that fast):
    # never the whole queue, and the others always find work
    assert held <= 1024 + 768 + 576 < 4096 and len(s.lease("honest", 256, 0.001, 2, now=0.0)[2]) > 0
    assert s.lease("hoarder", 4096, 1e-9, 2, now=0.0) is None
