"""The compiled reference L-BFGS-B (approxik._lbfgsb): objective, stopping rules, workarounds, and fidelity."""
import json
import os

import numba
import numpy as np
import pytest
from scipy.optimize import approx_fprime

import approxik
from approxik import ApproximateIK, _ik_kernels, _lbfgsb

# Also run with NUMBA_DISABLE_JIT=1 (make test-nojit): the kernels as plain Python.
pytestmark = pytest.mark.kernels

ROBOT = approxik.iiwa14()
SW = np.sqrt(np.array([1.0, 1.0, 1.0, 1e-3, 1e-3, 1e-3]))
FIXTURE = os.path.join(os.path.dirname(__file__), "fixtures", "reference_first_generation.json")
CHAIN = ROBOT.chain
LB = _lbfgsb.LBFGSBSettings(SW, 100000, False)


def _target(pose):
    Rd, pd = np.empty((3, 3)), np.empty(3)
    _ik_kernels.pose_target(np.asarray(pose, dtype=float), Rd, pd)
    return Rd, pd


def _quaternion_distance(q, pose, wp=1.0, wr=1e-3):
    """The reference's metric from its definition: theta = 2 acos(<q_cur, q_des>), d_rot = min(theta, 2 pi - theta)."""
    cur = ROBOT.forward(q)
    dot = np.clip(np.dot(cur[3:], pose[3:] / np.linalg.norm(pose[3:])), -1, 1)
    theta = 2 * np.arccos(dot)
    d_rot = min(theta, 2 * np.pi - theta)
    return wp * np.sum((cur[:3] - pose[:3]) ** 2) + wr * d_rot**2


@pytest.mark.parametrize("central", [False, True])
def test_objective_is_the_reference_metric_and_its_gradient(central):
    rng = np.random.default_rng(0)
    ws = _lbfgsb.workspace(7)
    g = np.empty(7)
    for _ in range(20):
        pose = ROBOT.forward(rng.uniform(ROBOT.lower, ROBOT.upper))
        q = rng.uniform(ROBOT.lower, ROBOT.upper)
        Rd, pd = _target(pose)
        f = _lbfgsb.objective(q, Rd, pd, SW, CHAIN, central, g, ws)
        assert f == pytest.approx(_quaternion_distance(q, pose), rel=1e-9, abs=1e-14)
        numeric = approx_fprime(q, lambda x, pose=pose: _quaternion_distance(x, pose), 1e-7)
        np.testing.assert_allclose(g, numeric, rtol=1e-4, atol=1e-6)


def test_analytic_and_central_gradients_agree():
    rng = np.random.default_rng(1)
    ws = _lbfgsb.workspace(7)
    ga, gc = np.empty(7), np.empty(7)
    for _ in range(50):
        pose = ROBOT.forward(rng.uniform(ROBOT.lower, ROBOT.upper))
        q = rng.uniform(ROBOT.lower, ROBOT.upper)
        Rd, pd = _target(pose)
        _lbfgsb.objective(q, Rd, pd, SW, CHAIN, False, ga, ws)
        _lbfgsb.objective(q, Rd, pd, SW, CHAIN, True, gc, ws)
        np.testing.assert_allclose(gc, ga, rtol=1e-6, atol=1e-9)


def test_stopping_rules_and_limits():
    rng = np.random.default_rng(2)
    for _ in range(40):
        q0 = rng.uniform(ROBOT.lower, ROBOT.upper)
        pose = ROBOT.forward(np.clip(q0 + rng.normal(0, 0.3, 7), ROBOT.lower, ROBOT.upper))
        Rd, pd = _target(pose)
        x = q0.copy()
        it, f = _lbfgsb.minimize(x, ROBOT.lower, ROBOT.upper, Rd, pd, CHAIN, LB, _lbfgsb.solver_workspace(7))
        g = np.empty(7)
        assert f == _lbfgsb.objective(x, Rd, pd, SW, CHAIN, False, g, _lbfgsb.workspace(7))
        # it stopped by one of its rules: projected gradient, small decrease (then it did not reach 1e-5)
        pg = np.max(np.abs(np.clip(x - g, ROBOT.lower, ROBOT.upper) - x))
        assert pg < 1e-4 or it < 100000
        q = np.empty(7)
        _lbfgsb.reference_ik(q0, ROBOT.lower, ROBOT.upper, Rd, pd, CHAIN, LB, q, _lbfgsb.solver_workspace(7))
        assert ROBOT.within_limits(q)


def test_orientation_is_traded_for_joint_motion_with_a_small_rotation_weight():
    # the reference's stopping rules leave degrees of orientation error when w_rot = 0.001 (the LM does not)
    rng = np.random.default_rng(3)
    lm, ref = ApproximateIK(ROBOT, method="lm"), ApproximateIK(ROBOT, method="lbfgsb")
    rot_ref, rot_lm, pos_ref = [], [], []
    for _ in range(30):
        q0 = rng.uniform(0.7 * ROBOT.lower, 0.7 * ROBOT.upper)
        pose = ROBOT.forward(q0 + rng.normal(0, 0.1, 7))
        a, b = ref.solve(pose, q0), lm.solve(pose, q0)
        rot_ref.append(a.rotation_error)
        rot_lm.append(b.rotation_error)
        pos_ref.append(a.position_error)
    assert np.median(rot_lm) < 1e-4
    assert np.median(rot_ref) > np.radians(0.5)
    assert np.median(pos_ref) < 1e-3


def test_stuck_workaround_moves_off_a_stationary_start():
    # a target equal to the seed's pose: the solver does not move, so the reference shifts the target by 1 mm,
    # solves, and solves again on the original target
    q0 = np.array([0.3, 0.5, -0.2, -1.0, 0.4, 0.8, 0.1])
    Rd, pd = _target(ROBOT.forward(q0))
    q = np.empty(7)
    it = _lbfgsb.reference_ik(q0, ROBOT.lower, ROBOT.upper, Rd, pd, CHAIN, LB, q, _lbfgsb.solver_workspace(7))
    assert it > 0 and not np.array_equal(q, q0)
    x = q0.copy()
    it_plain, _ = _lbfgsb.minimize(x, ROBOT.lower, ROBOT.upper, Rd, pd, CHAIN, LB, _lbfgsb.solver_workspace(7))
    assert it_plain == 0 and np.array_equal(x, q0)
    assert np.linalg.norm(ROBOT.forward(q)[:3] - pd) < 1e-3


def test_seed_outside_the_limits_is_clipped_first():
    q0 = ROBOT.upper + 0.5
    pose = ROBOT.forward(0.5 * ROBOT.upper)
    res = ApproximateIK(ROBOT, method="lbfgsb").solve(pose, q0)
    assert ROBOT.within_limits(res.q)


def test_compiled_and_scipy_lbfgsb_agree_on_near_targets():
    # two implementations of the same method with the same stopping rules: the same local solutions
    rng = np.random.default_rng(4)
    ours, oracle = ApproximateIK(ROBOT, method="lbfgsb"), ApproximateIK(ROBOT, method="scipy")
    d_ours, d_oracle, dq = [], [], []
    for _ in range(40):
        q0 = rng.uniform(0.8 * ROBOT.lower, 0.8 * ROBOT.upper)
        pose = ROBOT.forward(q0 + rng.normal(0, 0.03, 7))
        a, b = ours.solve(pose, q0), oracle.solve(pose, q0)
        d_ours.append(a.distance)
        d_oracle.append(b.distance)
        dq.append(np.max(np.abs(a.q - b.q)))
    assert np.median(dq) < 0.02
    assert np.median(d_ours) < 3 * np.median(d_oracle) + 1e-9


def _first_generation(problem):
    with open(FIXTURE) as f:
        case = json.load(f)["cases"][f"{problem}/approxik"]
    n, sigma = case["n_weights"], case["sigma"]
    X = np.random.RandomState(case["run"]).multivariate_normal(np.zeros(n), sigma**2 * np.eye(n), size=21)
    return X, np.array(case["rewards"])


@pytest.mark.parametrize("problem", ["viapoint", "obstacle"])
def test_central_differences_reproduce_the_reference_first_generation(problem):
    # with the reference's own gradient the approxik episodes of the published runs are reproduced to 1e-6
    X, reference = _first_generation(problem)
    p = approxik.make_problem(problem, "cartesian-approx", ik_gradient="central")
    rewards = np.array([p.evaluate(x) for x in X])
    np.testing.assert_allclose(rewards, reference, rtol=1e-5)


@pytest.mark.parametrize("problem", ["viapoint", "obstacle"])
def test_default_ik_is_closer_to_the_reference_than_the_lm(problem):
    X, reference = _first_generation(problem)
    errors = {}
    for method in ("lbfgsb", "lm"):
        p = approxik.make_problem(problem, "cartesian-approx", approx_method=method)
        errors[method] = np.abs(np.array([p.evaluate(x) for x in X]) - reference) / np.abs(reference)
    assert np.max(errors["lbfgsb"]) < 0.005
    assert np.median(errors["lbfgsb"]) < 0.2 * np.median(errors["lm"])


LEARNED = os.path.join(os.path.dirname(__file__), "fixtures", "learned_policies.npz")
LEARNED_REWARDS = os.path.join(os.path.dirname(__file__), "fixtures", "learned_policies_rewards.json")

#: How far the rewards of the same policies may lie apart in another numerical environment (other CPU, other C
#: library math variants). Measured on the 2 x 30 learned policies (README, "Reproducibility"): across CPUs the
#: median relative difference was 1e-11 and 58 of 60 policies agreed within 1.4e-9; with the C library's FMA/AVX2
#: variants switched off the median was 2e-11 and all but 2 within 1.3e-8. The 2 others took another branch of the
#: IK (0.6 % to 9.5 % apart). A change of rotation_weight by one part in 10^4 moves the median by 1e-5
#: (test_the_tolerance_catches_a_real_change).
MEDIAN_RTOL = 1e-8
POLICY_RTOL, POLICY_SHARE = 1e-6, 0.8


def agree_across_environments(rewards, reference):
    """Whether two reward vectors of the same policies agree as well as two numerical environments do."""
    rel = np.abs(np.asarray(rewards) - reference) / np.abs(reference)
    return bool(np.median(rel) <= MEDIAN_RTOL and np.mean(rel <= POLICY_RTOL) >= POLICY_SHARE)


def _learned_rewards(problem, **overrides):
    data = np.load(LEARNED)
    p = approxik.make_problem(problem, "cartesian-approx", **overrides)
    return np.array([p.evaluate(w) for w in data[f"{problem}/weights"]])


@pytest.mark.slow
@pytest.mark.parametrize("problem", ["viapoint", "obstacle"])
def test_learned_policies_reproduce_their_rewards(problem):
    # provenance: tests/fixtures/learned_policies.json and learned_policies_rewards.json
    from approxik.environment import numerical_environment, numerics_differences

    with open(LEARNED_REWARDS) as f:
        fixture = json.load(f)
    recorded = np.array(fixture["rewards"][problem])
    ours = _learned_rewards(problem)
    differences = numerics_differences(numerical_environment(), fixture["environment"])
    if not differences:  # the environment the fixture was made in: the same bits
        np.testing.assert_array_equal(ours, recorded)
    else:
        assert agree_across_environments(ours, recorded), differences
    # the rewards the study recorded while learning, in an environment it did not record
    assert agree_across_environments(ours, np.load(LEARNED)[f"{problem}/rewards"])


@pytest.mark.slow
@pytest.mark.parametrize("problem", ["viapoint", "obstacle"])
def test_the_tolerance_catches_a_real_change(problem):
    with open(LEARNED_REWARDS) as f:
        recorded = np.array(json.load(f)["rewards"][problem])
    for change in ({"rotation_weight": 1.0001e-3}, {"ik_gradient": "central"}):
        assert not agree_across_environments(_learned_rewards(problem, **change), recorded), change


@pytest.mark.slow
@pytest.mark.parametrize("problem", ["viapoint", "obstacle"])
def test_learned_policies_against_scipy(problem):
    data = np.load(LEARNED)
    W = data[f"{problem}/weights"][:12]
    ours = approxik.make_problem(problem, "cartesian-approx")
    oracle = approxik.make_problem(problem, "cartesian-approx", approx_method="oracle")
    lm = approxik.make_problem(problem, "cartesian-approx", approx_method="lm")
    r_ours = np.array([ours.evaluate(w) for w in W])
    r_oracle = np.array([oracle.evaluate(w) for w in W])
    r_lm = np.array([lm.evaluate(w) for w in W])
    # another implementation of the same optimiser: close, though not equal (see benchmarks/ik_fidelity.py);
    # the precise LM is much further away from the policies' own IK behaviour on the obstacle problem
    rel = np.abs(r_ours - r_oracle) / np.abs(r_oracle)
    assert np.median(rel) < 0.05 and abs(r_ours.mean() - r_oracle.mean()) < 0.02 * abs(r_oracle.mean())
    assert np.median(rel) < np.median(np.abs(r_lm - r_oracle) / np.abs(r_oracle))


@pytest.mark.skipif(numba.config.DISABLE_JIT, reason="300 solves of up to 4000 iterations: about 10 minutes as "
                                                   "plain Python")
def test_degenerate_starts_never_raise():
    # from q = 0 (a singular configuration) some targets give a zero curvature in the Cauchy step: IEEE semantics
    # as in the C++ reference (inf/NaN, no exception), and the API returns joints within the limits
    ik = ApproximateIK(ROBOT, 1.0, 1.0, method="lbfgsb", restarts=5)
    rng = np.random.default_rng(0)
    for _ in range(300):
        res = ik.solve(ROBOT.forward(rng.uniform(ROBOT.lower, ROBOT.upper)), np.zeros(7))
        assert np.all(np.isfinite(res.q)) and ROBOT.within_limits(res.q)
