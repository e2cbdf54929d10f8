"""Sharded CMA-ES engines: the strategies of an experiment's runs in engine processes give bit-identical results for
every number of engines, also across a resume with another number."""
import os

import numpy as np
import pyarrow.parquet as pq
import pytest
from test_experiment import run_in_process, small

from coordinator.strategies import LocalPool, ProcessPool, Strategies, candidates_digest, default_engines, make_pool

pytestmark = pytest.mark.slow  # engine processes are started


def table(out):
    """episodes.parquet without its timing column."""
    columns = pq.read_table(os.path.join(str(out), "episodes.parquet")).to_pydict()
    columns.pop("eval_seconds")
    return columns


def _drive(pool, keys, generations):
    """Feed each run a deterministic reward (minus the squared norm) for ``generations`` generations; returns the
    candidate matrices in the order each run asked them."""
    asked = {k: [X] for k, X in pool.start().items()}
    for g in range(generations):
        for key in keys:
            X = asked[key][-1]
            pool.tell(key, g, [-float(x @ x) for x in X])
        got = 0
        while got < len(keys):
            for key, generation, X, digest in pool.collect(timeout=30.0):
                assert generation == g + 1 and digest == candidates_digest(X)  # taken where X was asked
                asked[key].append(X)
                got += 1
    return asked


def test_sharded_strategies_ask_exactly_what_one_process_asks():
    config = {"cma": "reference", "cma_options": {}, "popsize": 6, "episodes": 60}
    starts = {(space, run): (np.full(12, 0.5), 1.0) for space in ("a", "b") for run in range(3)}
    keys = list(starts)
    local = _drive(LocalPool(config, starts), keys, 5)
    pool = ProcessPool(config, starts, engines=2)
    try:
        assert set(pool.owner.values()) == {0, 1}  # both engines own runs
        sharded = _drive(pool, keys, 5)
    finally:
        pool.close()
    for key in keys:
        for a, b in zip(local[key], sharded[key]):
            assert np.array_equal(a, b)
    # the last generation's tell asks nothing
    pool = make_pool(dict(config, episodes=6), {keys[0]: starts[keys[0]]}, engines=1)
    try:
        X = pool.start()[keys[0]]
        pool.tell(keys[0], 0, [0.0] * len(X))
        assert pool.collect(timeout=30.0) == [(keys[0], 1, None, None)]
    finally:
        pool.close()


def test_a_replay_that_asks_other_candidates_is_refused_by_the_engine():
    config = {"cma": "reference", "cma_options": {}, "popsize": 4, "episodes": 40}
    key = ("a", 0)
    pool = ProcessPool(config, {key: (np.zeros(5), 1.0)}, engines=1)
    try:
        pool.start()
        with pytest.raises(ValueError, match="other candidates"):
            pool.replay({key: [{"digest": "0" * 16, "rewards": [0.0] * 4}]})
    finally:
        pool.close()
    assert Strategies(config, {key: (np.zeros(5), 1.0)}).n_generations == 10
    assert [default_engines(n) for n in (1, 2, 3, 4, 5, 16, 200)] == [0, 0, 1, 2, 3, 4, 4]


def test_results_do_not_depend_on_the_number_of_engines_nor_change_across_a_resume(tmp_path):
    cfg = small(runs=3, episodes=63)
    expected, _ = run_in_process(cfg, tmp_path / "e0")
    sharded, coord = run_in_process(cfg, tmp_path / "e2", engines=2)
    assert coord.experiment.engines == 2 and sharded["status"] == "done"
    assert table(tmp_path / "e2") == table(tmp_path / "e0")
    assert sharded["cma"] == expected["cma"]  # the effective settings come out the same
    # interrupted with 2 engines, resumed with 1 and then with none
    part, _ = run_in_process(cfg, tmp_path / "mixed", stop_after=80, engines=2)
    assert part["status"] == "interrupted"
    part, _ = run_in_process(cfg, tmp_path / "mixed", resume=True, stop_after=150, engines=1)
    assert part["status"] == "interrupted"
    done, _ = run_in_process(cfg, tmp_path / "mixed", resume=True, engines=0)
    assert done["status"] == "done" and done["processes"] == 3
    a, b = table(tmp_path / "e0"), table(tmp_path / "mixed")
    assert a["reward"] == b["reward"] and a["episode"] == b["episode"] and a["run"] == b["run"]
    best_a, best_b = np.load(tmp_path / "e0" / "best.npz"), np.load(tmp_path / "mixed" / "best.npz")
    assert sorted(best_a.files) == sorted(best_b.files)
    for name in best_a.files:
        assert np.array_equal(best_a[name], best_b[name])


def test_a_killed_engine_ends_the_run_with_its_journal_intact(tmp_path):
    import signal

    from coordinator.service import Coordinator
    from coordinator.strategies import EngineFailed

    cfg = small(runs=2, episodes=63)
    run_in_process(cfg, tmp_path / "e0")
    coord = Coordinator(cfg, str(tmp_path / "killed"), progress=False, engines=1)
    original, count = coord.handle_result, [0]

    def counting(result, *lease):
        count[0] += 1
        if count[0] == 60:  # mid-run: the engine process is killed
            os.kill(coord.experiment.pool._procs[0].pid, signal.SIGKILL)
        return original(result, *lease)

    coord.handle_result = counting
    with pytest.raises(EngineFailed, match="engine process 0"):
        coord.run_in_process()
    coord.release()
    done, _ = run_in_process(cfg, tmp_path / "killed", resume=True)
    assert done["status"] == "done"
    assert table(tmp_path / "killed") == table(tmp_path / "e0")


def test_a_hung_engine_ends_the_run_with_a_clear_message(tmp_path):
    # a stopped (or deadlocked) engine process never ends by itself: the pool notices that it does not answer
    import signal

    from coordinator.service import Coordinator
    from coordinator.strategies import EngineFailed

    cfg = small(runs=2, episodes=63)
    run_in_process(cfg, tmp_path / "e0")
    coord = Coordinator(cfg, str(tmp_path / "hung"), progress=False, engines=1)
    pool = coord.experiment.pool
    pool.answer_timeout = 1.0
    original, count = coord.handle_result, [0]

    def counting(result, *lease):
        count[0] += 1
        if count[0] == 21:  # the first generation is done: its tell will not be answered
            os.kill(pool._procs[0].pid, signal.SIGSTOP)
        return original(result, *lease)

    coord.handle_result = counting
    try:
        with pytest.raises(EngineFailed, match=r"engine process 0 \(pid \d+\) has not answered for \d+ s"):
            coord.run_in_process()
    finally:
        os.kill(pool._procs[0].pid, signal.SIGCONT)
    coord.release()
    done, _ = run_in_process(cfg, tmp_path / "hung", resume=True)  # resumable, same results
    assert done["status"] == "done"
    assert table(tmp_path / "hung") == table(tmp_path / "e0")
