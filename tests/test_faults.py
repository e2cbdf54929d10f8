"""The fault suite: router, coordinator and workers as separate processes on loopback, one fault per scenario.

Each scenario asserts that the experiment finishes with no healthy episode failed (with one attempt per episode,
``--max-attempts 1``, where a fault could cost one), its rewards bit-identical to the same experiment evaluated in
this process, and the counters that show the fault was met the way the README says. ``benchmarks/faults.py`` runs
the same scenarios several times and prints their table with wall times.
"""
import signal

import pytest
from fault_cluster import POISON, check, config, expected_rewards, run_scenario

pytestmark = [pytest.mark.slow, pytest.mark.faults]


@pytest.fixture(scope="module")
def expected(tmp_path_factory):
    """In-process rewards: the plain experiment, and with the poison episode failing every attempt."""
    folder = tmp_path_factory.mktemp("expected")
    return {"plain": expected_rewards(config(1), folder / "plain"),
            "poison": expected_rewards(config(3), folder / "poison", poison=POISON)}


def _run(name, tmp_path, expected, max_attempts=1):
    got = run_scenario(name, tmp_path / "cluster", max_attempts=max_attempts)
    poison = POISON if name.startswith("poison") else None
    outs = got["out"] if isinstance(got["out"], list) else [got["out"]]
    summaries = [check(name, out, expected["poison" if poison else "plain"], poison)[1] for out in outs]
    assert got["rc"] == (3 if poison else 0), got  # 3: an episode failed every attempt
    return got, summaries


def test_router_restarts(tmp_path, expected):
    got, (summary,) = _run("router restart", tmp_path, expected)
    assert got["restarts"] >= 1
    assert summary["counters"]["retries"] == 0  # nothing was charged


def test_frozen_worker_past_the_router_lease(tmp_path, expected):
    # SIGSTOP for longer than the router keeps a silent session: the router drops the worker, which comes back
    got, (summary,) = _run("worker frozen", tmp_path, expected)
    assert got["frozen"] and summary["counters"]["retries"] == 0
    assert summary["counters"]["lost_leases"] >= 1  # its leases were taken back (and evaluated alone, or late)


def test_frozen_coordinator_past_the_router_lease(tmp_path, expected):
    got, (summary,) = _run("coordinator frozen", tmp_path, expected)
    assert got["frozen"] and summary["counters"]["freezes"] >= 1 and summary["counters"]["retries"] == 0


def test_partition_through_a_relay(tmp_path, expected):
    got, (summary,) = _run("partition", tmp_path, expected)
    assert got["partitioned"] and summary["counters"]["retries"] == 0


def test_workers_stopped_gracefully_charge_nothing(tmp_path, expected):
    got, (summary,) = _run("graceful stop", tmp_path, expected)
    assert got["stop_rc"] == 0 and summary["counters"]["isolated"] == 0


def test_young_workers_killed_one_after_another(tmp_path, expected):
    got, (summary,) = _run("young kills", tmp_path, expected)
    assert got["kills"] >= 3 and summary["counters"]["retries"] == 0
    assert summary["counters"]["isolated"] >= 1  # the tasks they held were evaluated alone, and charged nothing


@pytest.mark.parametrize("name", ["poison batch 8", "poison adaptive"])
def test_a_poison_episode_fails_and_nothing_else(tmp_path, expected, name):
    got, (summary,) = _run(name, tmp_path, expected, max_attempts=3)
    (failed,) = summary["failed_episodes"]
    assert (failed["space"], failed["run"], failed["generation"], failed["candidate"]) == POISON
    assert failed["attempts"] == 3
    # one death isolated it, then it killed three workers that evaluated it alone
    assert got["deaths"] == 4 and summary["counters"]["retries"] == 3


def test_a_straggler_is_overtaken(tmp_path, expected):
    got, (summary,) = _run("straggler", tmp_path, expected)
    assert summary["counters"]["speculated"] >= 1


def test_a_worker_of_two_namespaces_killed(tmp_path, expected):
    got, summaries = _run("two namespaces", tmp_path, expected)
    assert got["killed"] and all(s["counters"]["retries"] == 0 for s in summaries)
    assert got["workers"][0].returncode == -signal.SIGKILL
