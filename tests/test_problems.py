import json
import multiprocessing as mp
import os

import numpy as np
import pytest

import approxik
from approxik import make_problem, problem_from_spec
from approxik.problems import _kinematic, check_problem, obstacle, pendulum, viapoint

FIXTURE = os.path.join(os.path.dirname(__file__), "fixtures", "reference_first_generation.json")
SPACE_OF = {"joint": "joint", "exactik": "cartesian-exact", "approxik": "cartesian-approx"}


def _reference_cases():
    with open(FIXTURE) as f:
        data = json.load(f)
    for key, case in data["cases"].items():
        problem, space = key.split("/")
        yield key, problem, SPACE_OF[space], case


def _candidates(case):
    n, sigma = case["n_weights"], case["sigma"]
    return np.random.RandomState(case["run"]).multivariate_normal(np.zeros(n), sigma**2 * np.eye(n), size=21)


@pytest.mark.parametrize("key,problem,space,case", list(_reference_cases()), ids=lambda v: v if isinstance(v, str) else "")
def test_first_generation_of_the_reference(key, problem, space, case):
    p = make_problem(problem, space)
    assert p.n_weights == case["n_weights"] and p.initial_sigma == case["sigma"]
    rewards = np.array([p.evaluate(theta) for theta in _candidates(case)])
    reference = np.array(case["rewards"])
    if space == "cartesian-approx":
        # depends on the optimiser's local solutions: within 3 % on at least 19 of 21
        relative = np.abs(rewards - reference) / np.abs(reference)
        assert np.sum(relative <= 0.03) >= 19, relative
    else:
        np.testing.assert_allclose(rewards, reference, rtol=0, atol=1e-6)


def test_api_shapes_and_rollout_contents():
    assert approxik.PROBLEMS == ("viapoint", "obstacle", "pendulum", "pouring")
    for name in ("viapoint", "obstacle", "pendulum"):  # pouring: tests/test_pouring.py
        for space in approxik.SPACES:
            p = make_problem(name, space)
            assert p.n_weights == (350 if space == "joint" else 300)
            np.testing.assert_array_equal(p.initial_weights, 0)
            w = np.random.default_rng(0).normal(0, p.initial_sigma, p.n_weights)
            r = p.rollout(w)
            assert r.joints.shape == (101, 7) and r.poses.shape == (101, 7)
            assert r.ik_position_error.shape == (101,) and r.ik_failed.dtype == bool
            assert r.reward == p.evaluate(w)
            np.testing.assert_allclose(r.poses, p.robot.forward_batch(r.joints), atol=1e-15)
            if p.spec["clip"]:
                assert p.robot.within_limits(r.joints)
            if space == "joint":
                assert not r.ik_failed.any() and not r.ik_position_error.any()
            if space == "cartesian-approx":
                assert not r.ik_failed.any()


def test_exact_ik_failures_hold_the_joints():
    p = make_problem("viapoint", "cartesian-exact")
    w = np.random.default_rng(3).normal(0, 300, 300)
    r = p.rollout(w)
    assert r.ik_failed.any()
    for t in np.nonzero(r.ik_failed)[0]:
        if t > 0:
            np.testing.assert_array_equal(r.joints[t], r.joints[t - 1])


def test_zero_weights_follow_the_straight_line():
    p = make_problem("viapoint", "cartesian-exact")
    r = p.rollout(np.zeros(300))
    np.testing.assert_allclose(r.poses[0, :3], [-0.2, -0.5, 0.8], atol=1e-5)
    np.testing.assert_allclose(r.poses[-1, :3], [0.2, -0.5, 0.8], atol=2e-3)
    assert np.abs(r.poses[:, 1] + 0.5).max() < 1e-3 and np.abs(r.poses[:, 2] - 0.8).max() < 1e-3
    joint = make_problem("viapoint", "joint").rollout(np.zeros(350))
    np.testing.assert_allclose(joint.joints[0], p.start.joint_start, atol=0)
    np.testing.assert_allclose(joint.joints[-1], p.start.joint_goal, atol=2e-3)


def _evaluate_in_child(spec, weights, queue):
    queue.put(approxik.problem_from_spec(spec).evaluate(weights))


def _obstacle_cases():
    rng = np.random.default_rng(4)
    for space in approxik.SPACES:
        p = make_problem("obstacle", space)
        yield p, rng.normal(0, p.initial_sigma, p.n_weights)


def test_deterministic_across_calls_and_specs():
    for p, w in _obstacle_cases():
        a = p.evaluate(w)
        assert p.evaluate(w) == a
        assert problem_from_spec(json.dumps(p.spec)).evaluate(w) == a


@pytest.mark.slow
def test_deterministic_across_processes():
    ctx = mp.get_context("spawn")
    for p, w in _obstacle_cases():
        a = p.evaluate(w)
        queue = ctx.Queue()
        proc = ctx.Process(target=_evaluate_in_child, args=(p.spec, w, queue))
        proc.start()
        b = queue.get(timeout=120)
        proc.join(timeout=30)
        assert b == a  # bit for bit in a fresh process


def test_spec_is_plain_data_and_variants_need_no_code():
    p = make_problem("viapoint", "joint")
    text = json.dumps(p.spec)  # serialisable
    assert json.loads(text) == p.spec
    w = np.random.default_rng(5).normal(0, 200, 350)
    base = p.evaluate(w)
    # one via point only, no velocity penalty: the reward is exactly -100 * distance
    v = make_problem("viapoint", "joint", viapoints=[[0.5, 0.0, -0.5, 0.6]], penalty_vel=0.0, penalty_acc=0.0)
    r = v.rollout(w)
    assert r.reward != base
    assert r.reward == pytest.approx(-100 * np.linalg.norm(r.poses[50, :3] - [0.0, -0.5, 0.6]), rel=1e-12)
    o = make_problem("obstacle", "cartesian-approx", obstacles=[[0.0, -0.5, 0.8]], obstacle_dist=0.3)
    assert o.spec["obstacles"] == [[0.0, -0.5, 0.8]]


def test_reward_functions_as_coded():
    # The expected rewards follow the formulas of the README's problem table with the penalties of the default specs
    # (those of the reference's evaluation/*_config.py): joint speed 1 rad/s summed, acceleration 200 rad/s^2 summed.
    spec = make_problem("viapoint", "joint").spec
    Q = np.zeros((101, 7))
    Q[50:, 0] = 0.01  # one jump of 0.01 rad at step 50
    P = np.tile([0.0, -0.5, 0.8, 1, 0, 0, 0], (101, 1))
    vel, acc = _kinematic.joint_velocity_penalties(Q, 0.01)
    assert vel[50] == pytest.approx(1.0) and vel.sum() == pytest.approx(1.0)
    assert acc[50] == pytest.approx(100.0) and acc[51] == pytest.approx(100.0)
    via = np.array(spec["viapoints"])[:, 1:]
    expected = -1e-4 * 1.0 - 1e-5 * 200.0 - 100 * np.linalg.norm(via - [0.0, -0.5, 0.8], axis=1).sum()
    assert viapoint.viapoint_reward(spec, Q, P) == pytest.approx(expected, rel=1e-12)
    ospec = make_problem("obstacle", "joint").spec
    # resting on the centre obstacle for all 101 steps: 10 * 101 * (1 + overlap with neighbours at 0.2 m: none)
    expected = -0.01 * 1.0 - 1e-5 * 200.0 - 10 * 101 * 1.0 - 100 * np.linalg.norm([0.2, 0.0, 0.0])
    assert obstacle.obstacle_reward(ospec, Q, P) == pytest.approx(expected, rel=1e-12)
    pspec = make_problem("pendulum", "joint").spec
    assert abs(pendulum.pendulum_reward(pspec, Q, P) + 0.5) < 1e-12  # no hit: -0.5
    # a perfect hit: xy speed 1.618 m/s in direction 108 degrees lifts the bob to the target
    direction = np.array([np.cos(0.6 * np.pi), np.sin(0.6 * np.pi), 0.0])
    speed = np.sqrt(2 * 9.81 * 0.5) * 31 / 60
    P2 = np.tile([0.6, 0.0, 1.0, 1, 0, 0, 0], (101, 1)).astype(float)
    P2[:, :3] -= 0.5 * direction
    for t in range(101):
        P2[t, :3] += direction * speed * 0.01 * t
    assert pendulum.pendulum_reward(pspec, Q, P2) > -1e-6


def test_bad_inputs():
    p = make_problem("viapoint", "cartesian-approx")
    with pytest.raises(ValueError, match="300 values"):
        p.evaluate(np.zeros(350))
    with pytest.raises(ValueError, match="finite"):
        p.evaluate(np.r_[np.nan, np.zeros(299)])
    with pytest.raises(ValueError, match="finite"):
        p.rollout(np.r_[np.inf, np.zeros(299)])
    with pytest.raises(ValueError, match="Unknown problem"):
        make_problem("juggling", "joint")
    with pytest.raises(ValueError, match="oracle"):  # one name per meaning: the oracle episode is "oracle"
        make_problem("viapoint", "cartesian-approx", approx_method="scipy")
    with pytest.raises(ValueError, match="Unknown policy space"):
        make_problem("viapoint", "task-space")
    with pytest.raises(ValueError, match="Unknown viapoint setting"):
        make_problem("viapoint", "joint", obstacles=[[0, 0, 0]])
    with pytest.raises(ValueError, match="viapoints"):
        make_problem("viapoint", "joint", viapoints=[[0.5, 0.0, 0.0]])
    with pytest.raises(ValueError, match="dt"):
        make_problem("viapoint", "joint", dt=-0.01)
    with pytest.raises(ValueError, match="dt <= execution_time"):
        make_problem("viapoint", "joint", dt=2.0)
    with pytest.raises(ValueError, match="clip"):
        make_problem("viapoint", "joint", clip="yes")
    with pytest.raises(ValueError, match="approx_method"):
        make_problem("viapoint", "joint", approx_method="newton")
    with pytest.raises(ValueError, match="n_features"):
        make_problem("viapoint", "joint", n_features=2.5)
    spec = dict(p.spec)
    del spec["goal"]
    with pytest.raises(ValueError, match="missing keys \\['goal'\\]"):
        problem_from_spec(spec)
    with pytest.raises(ValueError, match="Malformed problem spec"):
        problem_from_spec("{not json")
    with pytest.raises(ValueError, match="dict"):
        problem_from_spec([1, 2, 3])


# --- specs from the network ------------------------------------------------------------------------------------------
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from approxik.problems import _validate, default_spec  # noqa: E402

_leaf = st.one_of(st.none(), st.booleans(), st.integers(-10**12, 10**12), st.floats(allow_nan=True),
                  st.text(max_size=5))
_value = st.recursive(_leaf, lambda inner: st.lists(inner, max_size=6), max_leaves=30)


@settings(max_examples=400, deadline=None, suppress_health_check=list(HealthCheck))
@given(problem=st.sampled_from(["viapoint", "obstacle", "pendulum", "pouring"]),
       space=st.sampled_from(list(approxik.SPACES)), data=st.data())
def test_fuzzed_specs_raise_only_value_errors(problem, space, data):
    spec = default_spec(problem, space)
    key = data.draw(st.sampled_from(sorted(spec) + ["unknown_key"]))
    spec[key] = data.draw(_value)
    try:
        if problem == "pouring":
            _validate(spec)  # building a scene is slow; its schema is what guards it
        else:
            problem_from_spec(spec)
    except ValueError:
        pass


def test_costly_specs_are_refused():
    for key, value in [("exact_max_iter", 10**12), ("n_features", 5000), ("ik_max_iter", 10**9),
                       ("execution_time", 1e6), ("dt", 1e-7), ("viapoints", [[0.1, 0, 0, 0]] * 1000)]:
        with pytest.raises(ValueError, match=key if key != "dt" else "steps"):
            make_problem("viapoint", "joint", **{key: value})
    for key, value in [("marbles", 10**6), ("solver_iterations", 10**6), ("sim_dt", 1e-9), ("settle_time", 1e9)]:
        with pytest.raises(ValueError):
            _validate(dict(default_spec("pouring", "joint"), **{key: value}))


# --- the registry ----------------------------------------------------------------------------------------------------

from approxik import problems  # noqa: E402


def test_every_definition_declares_a_consistent_schema_and_a_plain_data_scene():
    for name in approxik.PROBLEMS:
        d = problems.definition(name)
        assert d.name == name and d.budget > 0 and len(d.thresholds) == 3
        assert set(d.initial_sigma) == set(approxik.SPACES)
        for key, f in d.schema().items():
            assert f.check(key, f.default) == f.default, key  # every default passes its own field
        spec = default_spec(name, "joint")
        assert set(spec) == set(d.schema()) | {"problem", "space"}
        items = d.scene(spec)
        assert items and all(item["kind"] in ("points", "spheres", "boxes", "cylinders") for item in items)
        json.dumps([{k: np.asarray(v).tolist() for k, v in item.items()} for item in items])
    with pytest.raises(ValueError, match="expected one of viapoint, obstacle, pendulum, pouring"):
        problems.definition("juggling")


_REACH = """
import numpy as np
from approxik.problems._kinematic import REACHING_FIELDS, REACHING_SIGMA, check_reaching, kinematic_rollout, scene_item
from approxik.problems._kinematic import start_from_poses
from approxik.problems._schema import ProblemDefinition, default_trajectory

def reward(spec, Q, P):
    return -float(np.linalg.norm(P[-1, :3] - np.asarray(spec['goal'][:3])))

def trajectory(problem, rollout):  # its own: plus where the flange ended
    return {**default_trajectory(problem, rollout), 'end': np.asarray(rollout.poses[-1, :3])}

def final_scene(problem, trajectory):
    return [scene_item('points', 'reached', positions=[trajectory['end']], radius=0.02, color=None)]

DEFINITION = ProblemDefinition(
    name='reach', fields=dict(REACHING_FIELDS), initial_sigma=REACHING_SIGMA, budget=100,
    thresholds=(-0.1, -0.05, -0.01), axes=('linear', None), start=start_from_poses, rollout=kinematic_rollout(reward),
    scene=lambda spec: [scene_item('points', 'target', positions=[spec['goal'][:3]], radius=0.02, color=(0, 0, 0))],
    check=check_reaching, trajectory=trajectory, final_scene=final_scene, rank=10)
"""


def test_a_problem_is_one_module(tmp_path, monkeypatch):
    # a new problem: reach the goal, reward = minus the final distance, its own scene, trajectory and final scene;
    # nothing else is touched, and the service evaluates and records it
    from rerun.chunk import RrdReader

    from coordinator.experiment import ExperimentConfig
    from coordinator.service import Coordinator

    (tmp_path / "reach.py").write_text(_REACH)
    monkeypatch.setattr(problems, "__path__", list(problems.__path__) + [str(tmp_path)])
    registry = problems._discover()
    assert list(registry) == ["viapoint", "obstacle", "pendulum", "pouring", "reach"]  # by rank
    monkeypatch.setattr(problems, "_REGISTRY", registry)
    for space in approxik.SPACES:
        p = make_problem("reach", space)
        w = np.zeros(p.n_weights)
        assert p.evaluate(w) == pytest.approx(-np.linalg.norm(p.rollout(w).poses[-1, :3] - p.start.goal[:3]))
        assert p.evaluate(w) > -0.01  # the DMP with zero weights ends at the goal
        assert set(p.trajectory(p.rollout(w))) == {"joints", "positions", "end"}
    assert problem_from_spec(make_problem("reach", "joint").spec).name == "reach"
    out = tmp_path / "out"
    cfg = ExperimentConfig(problem="reach", spaces=["joint", "cartesian-approx"], runs=1, episodes=8, popsize=4)
    coord = Coordinator(cfg, str(out), progress=False, record=True)
    coord.finish(coord.run_in_process())
    entities = {ch.entity_path for ch in RrdReader(str(out / "recording.rrd")).stream().collect().stream()}
    for e in ("/scene/target", "/scene/start", "/scene/reached/joint", "/scene/reached/cartesian-approx",
              "/scene/paths/joint", "/learning/cartesian-approx/mean"):
        assert e in entities, e


@pytest.mark.parametrize("times, match", [([1.2], r"via-point times in \[0, execution_time = 1\] s, got \[1.2\]"),
                                          ([-0.1], r"got \[-0.1\]")])
def test_via_point_times_lie_within_the_episode(times, match):
    with pytest.raises(ValueError, match=match):
        check_problem("viapoint", "joint", viapoints=[[t, 0.0, -0.5, 0.8] for t in times])
    # the last step is a valid time
    p = make_problem("viapoint", "joint", viapoints=[[1.0, 0.0, -0.5, 0.8]])
    assert np.isfinite(p.evaluate(p.initial_weights))


@pytest.mark.parametrize("name, space, overrides, match", [
    ("viapoint", "cartesian-approx", {"execution_time": 50.0, "dt": 0.01},
     r"lbfgsb_max_iter x steps <= 101000000 .* got 100000 x 5001"),
    ("viapoint", "cartesian-approx", {"approx_method": "lm", "execution_time": 50.0, "dt": 0.01, "ik_max_iter": 10000},
     r"ik_max_iter x steps <= 10100000"),
    ("obstacle", "cartesian-exact", {"execution_time": 50.0, "dt": 0.01, "exact_max_iter": 1000},
     r"exact_max_iter x steps <= 1010000"),
    ("pouring", "joint", {"execution_time": 1e-12, "dt": 1e-12, "sim_dt": 1e-14},
     r"at most 100000 physics steps x solver iterations"),
])
def test_no_valid_spec_costs_much_more_than_the_reference_episode(name, space, overrides, match):
    with pytest.raises(ValueError, match=match):
        check_problem(name, space, **overrides)
    # the reference's own settings, and longer episodes with lower caps, stay valid
    check_problem(name, space)
    if name != "pouring":
        check_problem(name, space, execution_time=50.0, dt=0.01, lbfgsb_max_iter=10000, exact_max_iter=150)
