"""Attacks on an authenticated cluster (a cluster key, one credential per worker): router, coordinator and workers
as separate sessions and processes on loopback, a hostile client beside them.

Each test asserts that the experiment's rewards are bit-identical to the same experiment evaluated in this
process (no lie kept, no healthy episode failed) and that the attack was met the way the README says.
"""
import signal
import threading

import attack_cluster as attacks
import numpy as np
import pytest
from conftest import client_session, start_worker, wait_for
from test_service import Served, rewards_in_process, table

import protocol
from coordinator.experiment import ExperimentConfig
from coordinator.scheduler import Scheduler
from coordinator.server import Server
from protocol import Keys
from protocol.auth import Credential, Keyring, new_cluster_key

pytestmark = pytest.mark.slow

EPISODES = 63


def _cluster():
    key = new_cluster_key()
    return Keyring(key), {name: Credential.issue(key, name) for name in ("honest", "hostile")}



@pytest.fixture(scope="module")
def expected(tmp_path_factory):
    return attacks.expected_rewards(tmp_path_factory.mktemp("expected"), EPISODES)


def _attack(name, tmp_path, expected, serve_processes=1, episodes=EPISODES):
    got = attacks.run_attack(name, tmp_path / "out", expected, keyed=True, episodes=episodes,
                             serve_processes=serve_processes)
    assert got["status"] == "done" and got["episodes"] == episodes, got
    assert got["kept"] == 0 and got["failed"] == 0, got  # no lie kept, no healthy episode failed
    return got


@pytest.mark.parametrize("name", ["liar, a new name every lease, --verify 1.0",
                                  "liar replaying the verification draws, --verify 0.1"])
def test_a_liar_keeps_no_lie(tmp_path, expected, name):
    got = _attack(name, tmp_path, expected)
    if "1.0" in name:  # every answer of its identity is checked by another identity, whatever names it uses
        assert got["lies"] > 0 and got["untrusted"] == {"compromised"} and got["counters"]["mismatches"] >= 1


def test_a_liar_caught_by_one_serve_process_is_distrusted_by_all(tmp_path):
    # 30 generations: the serve process starts after the workers, and the liar (a thread of this process, beside
    # the leader) must get leases before two honest workers are done, however loaded the machine
    episodes = 10 * EPISODES
    expected = attacks.expected_rewards(tmp_path / "expected", episodes)
    got = _attack("liar, a new name every lease, --verify 1.0", tmp_path, expected, serve_processes=2,
                  episodes=episodes)
    assert got["lies"] > 0 and got["untrusted"] == {"compromised"} and got["counters"]["mismatches"] >= 1


@pytest.mark.parametrize("name", ["errors for every task, --max-attempts 1",
                                  "token dropped holding every lease, --max-attempts 1"])
def test_one_identity_fails_no_episode(tmp_path, expected, name):
    got = _attack(name, tmp_path, expected)
    assert got["counters"]["lost_leases" if "token" in name else "retries"] >= 1  # the attack was met


def test_a_hoarder_holds_small_leases_and_stalls_nothing(tmp_path, expected):
    got = _attack("hoarder claiming 1 ns per task", tmp_path, expected)
    assert 0 < got["largest"] <= Scheduler.UNMEASURED_TASKS


def test_ghost_tokens_stall_no_second_opinion(tmp_path, expected):
    got = _attack("50 ghost tokens, --verify 1.0, one worker", tmp_path, expected)
    assert got["counters"]["verified"] == EPISODES  # each checked, by the coordinator: nobody else was there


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

        ql = s.declare_queryable(keys.lease(s.zid()), on_lease)
        qr = s.declare_queryable(keys.results(s.zid()), on_results)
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
