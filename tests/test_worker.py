"""The worker's evaluation and result sending without Zenoh (a fake query function)."""
import numpy as np

import approxik
import protocol
from protocol import Keys
from worker.main import Worker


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
    monkeypatch.setattr(protocol, "MAX_MESSAGE_BYTES", 2 * one + 100)
    sent = []

    def get(key, payload, timeout):
        sent.append(protocol.decode(payload))
        return protocol.encode(protocol.Ack(len(sent[-1].results), 0)), None

    monkeypatch.setattr(worker, "_get", get)
    assert worker._send_results((1, protocol.new_token()), results)
    assert [len(b.results) for b in sent] == [2, 2]
    assert [r.index for b in sent for r in b.results] == [0, 1, 2, 3]
