"""The worker's evaluation and result sending without Zenoh (a fake query function)."""
import time

import numpy as np
import pytest

import approxik
import protocol
from protocol import Keys
from worker.main import Worker
from worker.main import main as worker_main


def _task(index, trajectory):
    problem = approxik.make_problem("viapoint", "joint")
    w = np.full(problem.n_weights, 0.01 * index)
    return protocol.Task("e", "joint", 0, 0, index, 1, problem.spec, "k", w, trajectory), problem, w


def test_evaluate_fills_the_trajectory_only_when_asked():
    worker = Worker(None, Keys("t"), "w0")
    task, problem, w = _task(0, False)
    plain = worker.evaluate(task)
    assert plain.status == "ok" and plain.trajectory == {} and plain.reward == problem.evaluate(w)
    task.trajectory = True
    full = worker.evaluate(task)
    assert full.reward == plain.reward  # the same episode, the same reward
    rollout = problem.rollout(w)
    np.testing.assert_array_equal(full.trajectory["joints"], rollout.joints)
    np.testing.assert_array_equal(full.trajectory["positions"], rollout.poses[:, :3])


def test_results_too_large_for_one_message_go_in_several(monkeypatch):
    worker = Worker(None, Keys("t"), "w0")
    results = [worker.evaluate(_task(i, True)[0]) for i in range(4)]
    one = len(protocol.encode(protocol.ResultBatch("w0", 1, results[:1], protocol.new_token())))
    monkeypatch.setattr(protocol, "MAX_MESSAGE_BYTES", 2 * one + 100 + 4096)  # (4096: room for a seal)
    sent = []

    def get(zid, key, message, timeout):
        assert zid == "z1" and key == Keys("t").results("z1")  # to the session that granted the lease
        sent.append(message)
        return protocol.encode(protocol.Ack(len(message.results), 0)), None

    monkeypatch.setattr(worker, "_get", get)
    assert worker._send_results(worker.namespaces[0], "z1", (1, protocol.new_token()), results)
    assert [len(b.results) for b in sent] == [2, 2]
    assert [r.index for b in sent for r in b.results] == [0, 1, 2, 3]


class _Sample:
    """A liveliness sample as the worker's subscriber receives it."""

    def __init__(self, key, put=True):
        import zenoh

        self.key_expr = key
        self.kind = zenoh.SampleKind.PUT if put else zenoh.SampleKind.DELETE


def _announce(worker, ns, zid, group=None, put=True):
    worker._on_coordinator(ns, _Sample(ns.keys.coordinator_alive(zid, group), put))


def test_several_namespaces_are_asked_in_turn_and_idle_ones_after_the_others():
    worker = Worker(None, [Keys("a"), Keys("b"), Keys("c")], "w0")
    a, b, c = worker.namespaces
    assert worker._next_target() == (None, False)  # no coordinator anywhere yet
    _announce(worker, a, "za")
    _announce(worker, c, "zc")
    picks = [worker._next_target() for _ in range(4)]
    assert picks == [((a, "za"), True), ((c, "zc"), True)] * 2  # b has no coordinator
    a.idle_until["za"] = time.monotonic() + 60.0  # a had no work: c first, again and again
    assert [worker._next_target() for _ in range(2)] == [((c, "zc"), False)] * 2  # (c may hold the request)
    c.idle_until["zc"] = a.idle_until["za"] + 1.0  # all idle: the one idle the longest
    assert worker._next_target() == ((a, "za"), False)
    assert worker.followed(c) == "zc" and worker.followed(b) is None


def test_the_sessions_of_the_followed_coordinator_are_asked_in_turn():
    worker = Worker(None, Keys("a"), "w0")
    (a,) = worker.namespaces
    _announce(worker, a, "s1", group="g")
    _announce(worker, a, "s2", group="g")
    _announce(worker, a, "other")  # a second coordinator: not followed, never asked
    assert worker.followed(a) == "g" and worker.sessions(a) == ("s1", "s2")
    assert [worker._next_target()[0][1] for _ in range(4)] == ["s1", "s2", "s1", "s2"]
    a.idle_until["s1"] = time.monotonic() + 60.0
    assert worker._next_target() == ((a, "s2"), False)
    _announce(worker, a, "s2", group="g", put=False)  # a session ends: the rest of the group is still followed
    assert worker.sessions(a) == ("s1",)
    _announce(worker, a, "s1", group="g", put=False)
    assert worker.followed(a) == "other"
    pinned = Worker(None, Keys("a"), "w1", coordinator="g")
    _announce(pinned, pinned.namespaces[0], "x")
    assert pinned.followed() is None and pinned.sessions() == ()
    _announce(pinned, pinned.namespaces[0], "s3", group="g")
    assert pinned.sessions() == ("s3",)


def test_a_request_says_at_once_while_another_session_may_have_work(monkeypatch):
    worker = Worker(None, Keys("a"), "w0")
    (a,) = worker.namespaces
    _announce(worker, a, "s1", group="g")
    _announce(worker, a, "s2", group="g")
    asked = []

    def get(zid, key, message, timeout):
        asked.append((zid, key, message.at_once))
        return protocol.encode(protocol.Wait(0.5)), None

    monkeypatch.setattr(worker, "_get", get)
    assert worker._request_lease() == ("wait", 0.0)  # s1 has nothing: s2 next, at once
    assert a.idle_until["s1"] > time.monotonic()
    assert worker._request_lease() == ("wait", 0.0)
    assert asked == [("s1", Keys("a").lease("s1"), True), ("s2", Keys("a").lease("s2"), False)]


def test_namespaces_must_be_distinct_and_a_pinned_worker_serves_one():
    with pytest.raises(ValueError, match="distinct"):
        Worker(None, [Keys("a"), Keys("a")], "w0")
    with pytest.raises(ValueError, match="one namespace"):
        Worker(None, [Keys("a"), Keys("b")], "w0", coordinator="z")
    for argv in (["--namespace", "a,a"], ["--namespace", "a,b", "--coordinator", "z"], ["--namespace", "a,"]):
        with pytest.raises(SystemExit) as exc:
            worker_main(argv)
        assert exc.value.code == 2


class _Spinning:
    """A problem whose episode never ends (a runaway spec, a hung simulation)."""

    def evaluate(self, weights):
        while True:
            pass


@pytest.fixture
def interrupts():
    """What ``Worker.run`` sets up in the main thread for a worker: its signal handlers (restored afterwards)."""
    import signal

    saved = {}

    def install(worker):
        worker._problem = lambda task: _Spinning()
        worker._signals = True
        for signum in (signal.SIGALRM, signal.SIGVTALRM):
            saved[signum] = signal.signal(signum, worker._interrupt)

    yield install
    signal.setitimer(signal.ITIMER_REAL, 0.0)
    signal.setitimer(signal.ITIMER_VIRTUAL, 0.0)
    for signum, previous in saved.items():
        signal.signal(signum, previous)


def test_a_task_past_its_cpu_budget_is_stopped_with_an_error(interrupts):
    worker = Worker(None, Keys("t"), "w0", task_cpu_seconds=0.05)
    interrupts(worker)
    result = worker.evaluate(_task(0, False)[0])
    assert result.status == "error" and result.error.startswith("TaskCPUBudget: the task used more than 0.05 s")
    assert worker.evaluated == 1 and not worker._running


def test_a_task_running_when_the_worker_is_stopped_is_handed_back(interrupts):
    import signal

    worker = Worker(None, Keys("t"), "w0")  # no CPU budget: only the stop ends the episode
    interrupts(worker)
    signal.setitimer(signal.ITIMER_REAL, 0.2)  # what the stop watcher sets DRAIN_S after SIGTERM
    result = worker.evaluate(_task(0, False)[0])
    later = worker.evaluate(_task(1, False)[0])  # drained: handed back without running
    assert result.status == "released" and later.status == "released" and worker._drained.is_set()
    assert worker.evaluated == 0  # nothing was evaluated, nothing counts for its speed


def test_a_session_that_does_not_answer_is_skipped_for_longer_each_time(monkeypatch):
    worker = Worker(None, Keys("a"), "w0")
    (a,) = worker.namespaces
    _announce(worker, a, "real")
    _announce(worker, a, "silent")
    worker.credential = object()  # with a credential every announced session is asked (only the seal decides)
    assert [t[1] for t in worker._targets()] == ["real", "silent"]
    asked = []

    def get(zid, key, message, timeout):
        asked.append(zid)
        if zid == "silent":
            return None, "no coordinator"  # nothing that opens came back
        return protocol.encode(protocol.Wait(0.5)), None

    monkeypatch.setattr(worker, "_get", get)
    waits = []
    for _ in range(3):
        worker._turn, a.idle_until["silent"] = 1, 0.0  # the silent one's turn, its wait over
        assert worker._request_lease() == ("none", None)
        waits.append(a.idle_until["silent"] - time.monotonic())
    assert 0.5 < waits[0] <= 1.0 < waits[1] <= 2.0 < waits[2] <= 4.0  # 1 s, 2 s, 4 s
    worker._turn = 0
    assert worker._next_target() == ((a, "real"), False)  # the silent one is skipped meanwhile
    a.failures["silent"] = 50
    worker._turn, a.idle_until["silent"] = 1, 0.0
    worker._request_lease()
    assert a.idle_until["silent"] - time.monotonic() <= Worker.UNANSWERED_MAX_S
    _announce(worker, a, "silent", put=False)
    assert "silent" not in a.failures and "silent" not in a.idle_until
