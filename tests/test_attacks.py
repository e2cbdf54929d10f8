"""Attacks on an authenticated cluster (a cluster key, one credential per worker): router, coordinator and workers
as separate sessions and processes on loopback, a hostile client beside them.

Each test asserts that the experiment's rewards are bit-identical to the same experiment evaluated in this
process (no lie kept, no healthy episode failed) and that the attack was met the way the README says.
"""
import signal
import threading

import numpy as np
import pytest
from conftest import client_session, start_worker, wait_for
from test_service import Served, rewards_in_process, table

import protocol
from coordinator.experiment import ExperimentConfig
from coordinator.server import Server
from protocol import Keys
from protocol.auth import Credential, Keyring, new_cluster_key, open_reply, seal_request

pytestmark = pytest.mark.slow


def _ask(session, key, credential, message):
    """A sealed query: the reply's message if one opens for ``credential`` (else None)."""
    data, nonce = seal_request(credential, message)
    for reply in session.get(key, payload=data, timeout=5.0):
        if reply.ok is not None:
            try:
                return protocol.decode(open_reply(credential, nonce, reply.ok.payload.to_bytes()))
            except protocol.ProtocolError:
                continue
    return None


def _hostile(endpoint, keys, credential, stop, answer, seen):
    """A client with a valid credential that takes leases under a new name each time and answers with
    ``answer(lease, step, session)`` (results to send, or None); ``seen`` collects the tasks it got.
    """
    with client_session(endpoint) as s:
        step = 0
        while not stop.is_set():
            step += 1
            alive = f"hostile-token-{step}"
            token = s.liveliness().declare_token(keys.worker_alive(alive))
            msg = _ask(s, keys.lease, credential, protocol.WorkRequest(f"name-{step}", 8, 0.001, alive))
            if isinstance(msg, protocol.Lease):
                seen.extend(msg.tasks)
                results = answer(msg, step, s)
                if results is not None:
                    batch = protocol.ResultBatch(f"other-name-{step}", msg.lease_id, results, msg.token)
                    _ask(s, keys.results, credential, batch)
            else:
                stop.wait(0.05)
            token.undeclare()  # a new token (and a new name) for every lease


def _result(task, status, reward, name):
    return protocol.Result(task.experiment, task.space, task.run, task.generation, task.index, task.attempt,
                           status, reward, "boom" if status == "error" else "", name, 0.001)


def _cluster():
    key = new_cluster_key()
    return Keyring(key), {name: Credential.issue(key, name) for name in ("honest", "hostile")}


def _run_with_hostile(tmp_path, router, processes, namespace, answer, episodes=63, verify=0.0, max_attempts=3):
    cfg = ExperimentConfig(problem="viapoint", spaces=["joint"], runs=1, episodes=episodes,
                           max_attempts=max_attempts)
    expected = rewards_in_process(cfg, tmp_path / "local")
    keyring, creds = _cluster()
    keys = Keys(namespace)
    served = Served(cfg, tmp_path / "dist", router, namespace, keyring=keyring, verify=verify)
    served.wait_serving(router)
    stop, seen = threading.Event(), []
    hostile = threading.Thread(target=_hostile, args=(router, keys, creds["hostile"], stop, answer, seen),
                               daemon=True)
    hostile.start()
    assert wait_for(lambda: len(seen) > 0, timeout=120)  # it took work before any honest worker was there
    start_worker(router, namespace, "honest", processes, credential=creds["honest"])
    try:
        data = served.wait()
    finally:
        stop.set()
        hostile.join(30)
    assert data["status"] == "done" and not data["failed_episodes"]
    assert table(tmp_path / "dist")["reward"] == expected["reward"]
    return served, data


def test_a_liar_under_a_new_name_every_lease_keeps_no_lie(tmp_path, router, processes):
    # --verify 1.0: every result of the liar's identity is checked by another identity, whatever names it uses
    def lie(lease, step, session):
        return [_result(t, "ok", -0.001, f"label-{step}") for t in lease.tasks]

    served, data = _run_with_hostile(tmp_path, router, processes, "atk1", lie, verify=1.0)
    assert served.coord.untrusted == {"hostile"} and data["counters"]["mismatches"] >= 1
    assert set(table(tmp_path / "dist")["worker"]) <= {"honest", "coordinator"}


def test_errors_and_token_churn_of_one_identity_fail_no_episode(tmp_path, router, processes):
    # --max-attempts 1: the attacker answers every other lease with errors and drops its token holding the others
    def fail(lease, step, session):
        if step % 2:
            return [_result(t, "error", 0.0, "x") for t in lease.tasks]
        return None  # the token goes (and with it, for the coordinator, the lease's holder)

    served, data = _run_with_hostile(tmp_path, router, processes, "atk2", fail, max_attempts=1)
    assert data["counters"]["retries"] >= 1 and data["counters"]["failed"] == 0


def test_a_fake_coordinator_before_during_and_after_the_real_one_is_ignored(tmp_path, router, processes):
    cfg = ExperimentConfig(problem="viapoint", spaces=["joint"], runs=1, episodes=63)
    expected = rewards_in_process(cfg, tmp_path / "local")
    keyring, creds = _cluster()
    keys = Keys("atk3")
    bad_leases, batches_for_them, asked = set(), [], threading.Event()
    with client_session(router) as s:
        # before: its token is there first (without the ACL anyone may declare one)
        fake_token = s.liveliness().declare_token(keys.coordinator_alive(s.zid()))

        def on_lease(q):  # during and after: it answers every lease request with a lease of its own
            asked.set()
            lease_id = 10**6 + len(bad_leases)
            bad_leases.add(lease_id)
            task = protocol.Task("fake", "joint", 0, 0, 0, 1, {"problem": "viapoint"}, "k", np.full(350, 1e3))
            q.reply(q.key_expr, protocol.encode(protocol.Lease(lease_id, 60.0, [task], protocol.new_token())))

        def on_results(q):
            try:
                sealed = protocol.decode(q.payload.to_bytes(), expect=protocol.Sealed)
                batch = protocol.decode(sealed.body, expect=protocol.ResultBatch)
                if batch.lease_id in bad_leases:
                    batches_for_them.append(batch)
            except protocol.ProtocolError:
                pass
            q.reply(q.key_expr, protocol.encode(protocol.Ack(0, 0, 0)))

        ql = s.declare_queryable(keys.lease, on_lease)
        qr = s.declare_queryable(keys.results, on_results)
        try:
            with client_session(router) as probe:  # the impostor is seen, and proves nothing
                assert wait_for(lambda: bool(Server.live_coordinators(probe, keys)), timeout=60)
                assert Server.live_coordinators(probe, keys, keyring) == []
            # the real coordinator starts in spite of the fake token
            served = Served(cfg, tmp_path / "dist", router, "atk3", keyring=keyring)
            served.wait_serving(router)
            worker = start_worker(router, "atk3", "honest", processes, credential=creds["honest"])
            data = served.wait()
            assert data["status"] == "done" and not data["failed_episodes"]
            assert table(tmp_path / "dist")["reward"] == expected["reward"]
            # after: the real coordinator is gone, the worker asks the impostor and takes nothing from it
            asked.clear()
            assert wait_for(asked.is_set, timeout=60)
            assert worker.poll() is None and not batches_for_them
        finally:
            for entity in (ql, qr, fake_token):
                entity.undeclare()
    worker.send_signal(signal.SIGTERM)
    assert worker.wait(60) == 0


def test_a_stopped_worker_hands_back_the_task_it_is_in_and_leaves_at_once(tmp_path, router, processes):
    # every episode of this worker takes 600 s more (a runaway task); SIGTERM while it holds one
    cfg = ExperimentConfig(problem="viapoint", spaces=["joint"], runs=1, episodes=42, max_attempts=1)
    expected = rewards_in_process(cfg, tmp_path / "local")
    keyring, creds = _cluster()
    served = Served(cfg, tmp_path / "dist", router, "atk4", keyring=keyring)
    served.wait_serving(router)
    slow = start_worker(router, "atk4", "hostile", processes, credential=creds["hostile"],
                        fault=["--slow-after", "0", "--slow-s", "600"])
    assert wait_for(lambda: "hostile" in served.coord.scheduler.workers_with_leases(), timeout=120)
    slow.send_signal(signal.SIGTERM)
    assert slow.wait(120) == 0  # far less than one of its episodes: the running one was stopped
    assert wait_for(lambda: served.coord.counters["released"] >= 1, timeout=60)
    start_worker(router, "atk4", "honest", processes, credential=creds["honest"])
    data = served.wait()
    assert data["status"] == "done" and not data["failed_episodes"] and data["counters"]["retries"] == 0
    assert table(tmp_path / "dist")["reward"] == expected["reward"]
