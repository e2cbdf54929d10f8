"""The pouring scene (PyBullet): determinism and the reward's cases."""
import multiprocessing as mp
import os

import numpy as np
import pytest

import approxik
from approxik.problems.pouring import POURING, classify_marbles, demonstration


@pytest.fixture(scope="module")
def approx():
    return approxik.make_problem("pouring", "cartesian-approx")


def _evaluate_in_child(spec, weights, queue):
    queue.put(approxik.problem_from_spec(spec).evaluate(weights))


def _perturbed(approx):
    return approx.initial_weights + np.random.default_rng(0).normal(0, approx.initial_sigma, approx.n_weights)


def test_deterministic_in_one_process(approx):
    w = _perturbed(approx)
    assert approx.evaluate(w) == approx.evaluate(w)


@pytest.mark.slow
def test_deterministic_across_processes(approx):
    w = _perturbed(approx)
    a = approx.evaluate(w)
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_evaluate_in_child, args=(approx.spec, w, queue))
    proc.start()
    assert queue.get(timeout=180) == a
    proc.join(30)


def test_the_demonstration_pours_some_marbles_and_leaves_room_to_learn():
    for space in approxik.SPACES:
        p = approxik.make_problem("pouring", space)
        assert p.n_weights == (350 if space == "joint" else 300)
        assert np.any(p.initial_weights != 0)  # refinement starts from the imitated demonstration
        r = p.rollout(p.initial_weights)
        assert r.info["end"] == "done" and r.info["end_step"] == 101
        in_glass, in_bottle = r.info["where"].count("glass"), r.info["where"].count("bottle")
        assert -15 < r.reward < 15 and in_bottle < 15 and in_glass <= 5, (space, r.reward, in_glass, in_bottle)
        assert r.joints.shape == (101, 7) and r.info["marbles"].shape == (15, 3)


def test_the_classic_demonstration_tilting_to_two_radians_pours_into_the_glass():
    frames = [list(f) for f in POURING["keyframes"]]
    frames[2][4] = frames[3][4] = 2.0
    p = approxik.make_problem("pouring", "cartesian-approx", keyframes=frames)
    r = p.rollout(p.initial_weights)
    assert r.info["where"].count("glass") >= 8


def _keyframes(*frames):
    return [list(f) for f in frames]


def test_upright_bottle_keeps_every_marble():
    still = _keyframes((0.0, 0.54, -0.08, 0.6, 0.0), (1.0, 0.6, 0.0, 0.62, 0.0), (2.0, 0.6, 0.0, 0.62, 0.0))
    p = approxik.make_problem("pouring", "cartesian-approx", keyframes=still)
    r = p.rollout(p.initial_weights)
    assert r.info["end"] == "done"
    assert r.reward == -15.0 and r.info["where"] == ["bottle"] * 15  # -1 per marble left in the bottle (README)


def test_driving_into_an_obstacle_ends_the_episode_with_minus_100():
    vase = POURING["obstacle_boxes"][0]
    into = _keyframes((0.0, 0.54, -0.08, 0.6, 0.0), (1.2, vase[0], vase[1], vase[2] + 0.02, 0.0),
                      (2.0, vase[0], vase[1], vase[2] + 0.02, 0.0))
    p = approxik.make_problem("pouring", "cartesian-approx", keyframes=into)
    r = p.rollout(p.initial_weights)
    assert r.info["end"] == "collision" and r.reward == -100.0  # the collision penalty (README, pouring reward)
    assert r.info["end_step"] < 101


def test_marble_off_the_table_ends_the_episode_with_minus_1000():
    edge = _keyframes((0.0, 0.54, -0.08, 0.6, 0.0), (0.6, 0.6, -0.42, 0.6, 0.0), (1.4, 0.6, -0.42, 0.6, -2.2),
                      (2.0, 0.6, -0.42, 0.6, -2.2))
    p = approxik.make_problem("pouring", "cartesian-approx", keyframes=edge)
    r = p.rollout(p.initial_weights)
    assert r.info["end"] == "fell" and r.reward == -1000.0  # a marble off the table (README, pouring reward)


def test_spec_and_bad_input(approx):
    demo = demonstration(approx.spec)
    assert demo.shape == (101, 7)
    np.testing.assert_allclose(np.linalg.norm(demo[:, 3:], axis=1), 1.0)
    with pytest.raises(ValueError, match="keyframes"):
        approxik.make_problem("pouring", "joint", keyframes=[[0.0, 1.0, 2.0]])
    with pytest.raises(ValueError, match="marbles"):
        approxik.make_problem("pouring", "joint", marbles=0)
    with pytest.raises(ValueError, match="300 values"):
        approx.evaluate(np.zeros(350))
    R = np.eye(3)
    where = classify_marbles(approx.spec, np.array([[0.62, 0.15, 0.42], [0.0, 0.0, 0.05], [0.3, 0.0, 0.4]]), R,
                             np.zeros(3))
    assert where == ["glass", "bottle", "outside"]


def test_recording_shows_the_pouring_scene(tmp_path):
    from rerun.chunk import RrdReader

    from coordinator.experiment import ExperimentConfig
    from coordinator.service import Coordinator

    cfg = ExperimentConfig(problem="pouring", spaces=["joint"], runs=1, episodes=4, popsize=4)
    coord = Coordinator(cfg, str(tmp_path), progress=False, record=True)
    coord.finish(coord.run_in_process())
    entities = {ch.entity_path for ch in RrdReader(str(tmp_path / "recording.rrd")).stream().collect().stream()}
    for e in ("/scene/table", "/scene/glass", "/scene/obstacles", "/scene/marbles/joint", "/scene/bottle/joint",
              "/scene/paths/joint", "/learning/joint/mean"):
        assert e in entities, e


def test_scene_files_are_private_to_the_process():
    import stat

    from approxik.problems.pouring import _bottle_urdf

    p = approxik.make_problem("pouring", "joint")
    path = _bottle_urdf(p.spec, p.robot.urdf_path)
    folder = os.path.dirname(path)
    assert stat.S_IMODE(os.stat(folder).st_mode) == 0o700 and os.stat(folder).st_uid == os.getuid()
    assert os.path.basename(folder).startswith("approxik-") and folder != os.path.dirname(folder)


def test_a_killed_process_s_bottle_folder_is_removed_by_the_next_one(tmp_path, monkeypatch):
    import subprocess
    import sys
    import tempfile

    from approxik.problems import pouring

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(gone.stdout)
    orphan = tmp_path / f"approxik-pouring-{dead_pid}-abc123"
    orphan.mkdir()
    (orphan / "bottle.urdf").write_text("<robot/>")
    alive = tmp_path / f"approxik-pouring-{os.getpid()}-def456"  # a live process's folder stays
    alive.mkdir()
    other = tmp_path / "approxik-something-else"
    other.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.setattr(pouring, "_PRIVATE", None)
    mine = pouring._private_dir()
    assert not orphan.exists() and alive.exists() and other.exists()
    assert os.path.basename(mine).startswith(f"approxik-pouring-{os.getpid()}-")
