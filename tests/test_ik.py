import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import approxik
from approxik import ApproximateIK, ExactIK, _ik_kernels
from approxik.ik import LBFGSB, ScipyLBFGSB
from approxik.rotations import matrix_from_quaternion

# Also run with NUMBA_DISABLE_JIT=1 (make test-nojit): the kernels as plain Python.
pytestmark = pytest.mark.kernels

ROBOT = approxik.iiwa14()
# Start and goal of the reference viapoint problem (rock-learning/approxik, evaluation/viapoint_config.py: x0, g).
X0 = np.array([-0.2, -0.5, 0.8, 0.0, 1.0, 0.0, 0.0])
G = np.array([0.2, -0.5, 0.8, 0.0, 1.0, 0.0, 0.0])
# The reference's joint-space start and goal for them (viapoint_config.py, make_joint_dmp: KDL's Newton-Raphson,
# eps 1e-5, at most 150 iterations, solves x0 from q = 0 and then g from the start joints), rounded to 6 decimals;
# tests/test_oracles.py checks with pinocchio that they reach x0 and g.
Q_START = np.array([-2.508305, 0.597590, 1.281440, -0.836910, -0.641904, 2.020247, 1.544395])
Q_GOAL = np.array([-1.715370, 0.551481, 1.140466, -0.836904, -0.548733, 1.991237, 2.258185])


def _weighted_distance(pose_a, pose_b, wp, wr):
    ang = 2 * np.arccos(min(1.0, abs(float(pose_a[3:] @ pose_b[3:]))))
    return wp * np.sum((pose_a[:3] - pose_b[:3]) ** 2) + wr * ang**2


def test_exact_ik_reproduces_reference_start_and_goal_joints():
    ik = ExactIK(ROBOT, eps=1e-5, max_iter=150)
    start = ik.solve(X0, np.zeros(7))  # needs the 180-degree axis rule: identity -> half turn about x
    assert start.success and start.iterations == 13
    np.testing.assert_allclose(start.q, Q_START, atol=2e-6)
    goal = ik.solve(G, start.q)
    assert goal.success and goal.iterations == 6
    np.testing.assert_allclose(goal.q, Q_GOAL, atol=2e-6)


def test_exact_ik_reports_failure_with_last_iterate():
    ik = ExactIK(ROBOT, eps=1e-6, max_iter=1000)
    q = 0.3 * np.ones(7)
    target = ROBOT.forward(q)
    target[2] += 0.1
    far = np.array([1.5, 0.0, 0.36, 1, 0, 0, 0])
    for pose in (target, far):
        res = ik.solve(pose, np.zeros(7))
        assert not res.success and res.iterations == 1000
        assert ROBOT.within_limits(res.q)
        assert res.position_error > 1e-4


@pytest.mark.parametrize("method", ["lm", "lbfgsb", "scipy"])
def test_reachable_targets_are_reached(method):
    rng = np.random.default_rng(0)
    how = ScipyLBFGSB(gradient_tolerance=1e-10, function_tolerance=1e-16) if method == "scipy" else method
    ik = ApproximateIK(ROBOT, 1.0, 1.0, method=how, restarts=10)
    for _ in range(20):
        q_goal = rng.uniform(ROBOT.lower, ROBOT.upper)
        target = ROBOT.forward(q_goal)
        seed = np.clip(q_goal + rng.uniform(-0.3, 0.3, 7), ROBOT.lower, ROBOT.upper)
        res = ik.solve(target, seed)
        assert ROBOT.within_limits(res.q)
        if method == "lm":
            assert res.success
        if res.success:
            assert res.position_error < 1e-4 and res.rotation_error < 1e-4
            np.testing.assert_allclose(ROBOT.forward(res.q)[:3], target[:3], atol=2e-5)


#: As plain Python (NUMBA_DISABLE_JIT=1) a solve is about 100 times slower, and a singular seed can keep the
#: reference L-BFGS-B busy for its 100000 iterations: there fewer examples and a capped iteration count.
NO_JIT = bool(numba.config.DISABLE_JIT)


@settings(max_examples=20 if NO_JIT else 60, deadline=None)
@given(
    q_target=st.lists(st.floats(-3.5, 3.5), min_size=7, max_size=7),
    q_seed=st.lists(st.floats(-4.0, 4.0), min_size=7, max_size=7),
    offset=st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
    method=st.sampled_from(["lm", "lbfgsb", "scipy"]),
    max_step=st.sampled_from([None, 0.05, 0.5]),
)
def test_results_never_leave_the_joint_limits(q_target, q_seed, offset, method, max_step):
    target = ROBOT.forward(ROBOT.clip(q_target))
    target[:3] += offset  # often unreachable
    how = LBFGSB(max_iter=1000) if NO_JIT and method == "lbfgsb" else method
    ik = ApproximateIK(ROBOT, method=how, max_step=max_step, restarts=2)
    res = ik.solve(target, np.array(q_seed))
    assert np.all(res.q >= ROBOT.lower) and np.all(res.q <= ROBOT.upper)
    if max_step is not None:
        assert np.all(np.abs(res.q - ROBOT.clip(q_seed)) <= max_step + 1e-12)
    exact = ExactIK(ROBOT, max_iter=30).solve(target, ROBOT.clip(q_seed))
    assert np.all(exact.q >= ROBOT.lower) and np.all(exact.q <= ROBOT.upper)


def test_unreachable_target_approximate_ik_is_closer_than_exact_ik():
    # the reference's test_unreachable_pose: 10 cm above a reachable pose, both start from q = 0
    q = 0.3 * np.ones(7)
    target = ROBOT.forward(q)
    target[2] += 0.1
    approx = ApproximateIK(ROBOT, 1.0, 1.0).solve(target, np.zeros(7))
    exact = ExactIK(ROBOT, 1e-6, 1000).solve(target, np.zeros(7))
    assert not exact.success and not approx.success
    pa, pe = ROBOT.forward(approx.q), ROBOT.forward(exact.q)
    assert _weighted_distance(pa, target, 1, 1) < _weighted_distance(pe, target, 1, 1)
    # the same over random unreachable positions 1.5 m from the shoulder, default weights
    rng = np.random.default_rng(1)
    shoulder = np.array([0, 0, 0.36])
    ik = ApproximateIK(ROBOT)
    for _ in range(20):
        u = rng.normal(size=3)
        u[2] = abs(u[2])
        target = np.r_[shoulder + 1.5 * u / np.linalg.norm(u), 1, 0, 0, 0]
        a = ik.solve(target, np.zeros(7))
        e = ExactIK(ROBOT).solve(target, np.zeros(7))
        da = _weighted_distance(ROBOT.forward(a.q), target, 1, 0.001)
        de = _weighted_distance(ROBOT.forward(e.q), target, 1, 0.001)
        assert da <= de + 1e-12
        # the closest position is the stretched arm: 0.901 m from the shoulder towards the target (the flange height
        # at q = 0, 1.261 m, minus the shoulder height 0.1575 + 0.2025 = 0.36 m: the URDF's joint offsets)
        gap = np.linalg.norm(target[:3] - shoulder) - 0.901
        assert a.position_error < gap + 2e-3


def test_zero_weight_leaves_an_axis_free():
    rng = np.random.default_rng(2)
    for _ in range(10):
        q_goal = rng.uniform(0.6 * ROBOT.lower, 0.6 * ROBOT.upper)
        reach = ROBOT.forward(q_goal)
        # demand an extra 0.8 rad about the target's own z axis beyond joint 7's reach, plus full position
        Rg = np.empty((3, 3))
        matrix_from_quaternion(reach[3:], Rg)
        target = reach.copy()
        c, s = np.cos(0.8), np.sin(0.8)
        Rt = Rg @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        from approxik.rotations import quaternion_from_matrix

        quaternion_from_matrix(Rt, target[3:])
        free_z = ApproximateIK(ROBOT, dof_weights=[1, 1, 1, 1, 1, 0], restarts=5)
        res = free_z.solve(target, q_goal)  # q_goal already satisfies the five constrained axes
        assert res.success
        np.testing.assert_allclose(res.q, q_goal, atol=1e-6)  # nothing had to move
        assert abs(res.rotation_error - 0.8) < 1e-6
        # the tool z axis is matched even from another start
        res2 = free_z.solve(target, np.clip(q_goal + 0.3, ROBOT.lower, ROBOT.upper))
        R2 = ROBOT.forward_transform(res2.q)[:3, :3]
        np.testing.assert_allclose(R2[:, 2], Rt[:, 2], atol=1e-5)
        np.testing.assert_allclose(ROBOT.forward(res2.q)[:3], target[:3], atol=1e-5)
    # zero weight on the z position: a target far above is reached in x, y only
    target = ROBOT.forward(np.array([0.5, 0.8, 0.0, -1.0, 0.0, 0.6, 0.0]))
    target[2] += 5.0
    res = ApproximateIK(ROBOT, dof_weights=[1, 1, 0, 0, 0, 0]).solve(target, np.zeros(7))
    np.testing.assert_allclose(ROBOT.forward(res.q)[:2], target[:2], atol=1e-5)
    assert res.success


def test_weights_set_the_trade_off_for_unreachable_targets():
    # position unreachable: a heavier rotation weight gives a smaller rotation error and a larger position error
    target = np.array([0.0, 0.0, 1.5, 0.0, 1.0, 0.0, 0.0])  # straight up, but flange pointing down
    light = ApproximateIK(ROBOT, 1.0, 1e-4, restarts=5).solve(target, np.zeros(7))
    heavy = ApproximateIK(ROBOT, 1.0, 10.0, restarts=5).solve(target, np.zeros(7))
    assert heavy.rotation_error < light.rotation_error
    assert heavy.position_error > light.position_error


def test_local_variant_limits_each_call():
    # the reference's test_no_jump
    ik = ApproximateIK(ROBOT, 1.0, 1.0, max_step=0.1)
    target = ROBOT.forward(np.zeros(7))
    target[:3] += [0.1, 0.1, -0.1]
    q = np.zeros(7)
    errors = [np.linalg.norm(ROBOT.forward(q)[:3] - target[:3])]
    for _ in range(10):
        res = ik.solve(target, q)
        assert np.all(np.abs(res.q - q) <= 0.10001)
        q = res.q
        errors.append(res.position_error)
    assert np.all(np.diff(errors) <= 1e-12)  # every call gets closer
    assert errors[-1] < 0.05 * errors[0]


def test_reference_bound_violation_case():
    # seed joints and target of the reference's test/test_bound_violation.py (rock-learning/approxik)
    q = np.array([-0.383964, 1.13772, 0.639001, 0.632084, -0.836381, 2.07997, -3.02979])
    target = np.array([0.506597, -0.39263, 0.781173, 0.00687452, 0.868186, -0.463353, 0.177511])
    for method in ("lm", "lbfgsb", "scipy"):
        res = ApproximateIK(ROBOT, 1.0, 0.001, method=method).solve(target, q)
        assert ROBOT.within_limits(res.q)


def test_reachable_path_approximate_closer_in_joint_space():
    # the reference's test_reachable_path
    Q = np.linspace(-0.5, 0.5, 101)[:, None] * np.ones(7)
    P = ROBOT.forward_batch(Q)
    approx_ik = ApproximateIK(ROBOT, 1.0, 1.0)
    exact_ik = ExactIK(ROBOT, 1e-10, 1000)
    approx = [approx_ik.solve(P[t], Q[t - 1]) for t in range(1, 101)]  # warm start from the previous joints
    exact = [exact_ik.solve(P[t], Q[t - 1]) for t in range(1, 101)]
    assert all(r.success for r in exact)
    Qa = np.array([r.q for r in approx])
    Qe = np.array([r.q for r in exact])
    np.testing.assert_allclose(ROBOT.forward_batch(Qe)[:, :3], P[1:, :3], atol=1.5e-6)
    np.testing.assert_allclose(ROBOT.forward_batch(Qa)[:, :3], P[1:, :3], atol=1.5e-3)
    np.testing.assert_allclose(Qa, Q[1:], atol=0.015)
    # exact IK closer in Cartesian space, approximate IK closer in joint space
    assert np.abs(Qa - Q[1:]).max() < np.abs(Qe - Q[1:]).max() + 1e-12
    # solve_trajectory chains the warm starts itself
    chained = approx_ik.solve_trajectory(P[1:], Q[0])
    np.testing.assert_allclose(ROBOT.forward_batch(np.array([r.q for r in chained]))[:, :3], P[1:, :3], atol=1.5e-3)


def test_residual_jacobian_matches_finite_differences():
    rng = np.random.default_rng(3)
    sw = np.sqrt(np.array([1.0, 2.0, 0.5, 0.3, 1.0, 0.1]))
    n = 7
    bufs = lambda: (np.empty((3, 3)), np.empty(3), np.empty((6, n)), np.empty(3), np.empty(6), np.empty((6, n)))
    for _ in range(20):
        q = rng.uniform(ROBOT.lower, ROBOT.upper)
        target = ROBOT.forward(rng.uniform(ROBOT.lower, ROBOT.upper))
        Rd = np.empty((3, 3))
        matrix_from_quaternion(target[3:], Rd)
        pd = target[:3].copy()
        R, p, J, r, f, A = bufs()
        _ik_kernels.weighted_residual(q, ROBOT.chain, Rd, pd, sw, R, p, J, r, f, A)
        if np.linalg.norm(r) > 3.0:
            continue  # the log map is not smooth at pi
        h = 1e-7
        for i in range(n):
            dq = np.zeros(n)
            dq[i] = h
            R2, p2, J2, r2, f2, A2 = bufs()
            _ik_kernels.weighted_residual(q + dq, ROBOT.chain, Rd, pd, sw,
                                          R2, p2, J2, r2, f2, A2)
            np.testing.assert_allclose((f2 - f) / h, A[:, i], atol=2e-5)


def test_bad_inputs():
    ik = ApproximateIK(ROBOT)
    ex = ExactIK(ROBOT)
    for solver in (ik, ex):
        with pytest.raises(ValueError, match=r"shape \(7,\)"):
            solver.solve(np.zeros(6), np.zeros(7))
        with pytest.raises(ValueError, match="finite"):
            solver.solve([0, 0, np.nan, 1, 0, 0, 0], np.zeros(7))
        with pytest.raises(ValueError, match="non-zero quaternion"):
            solver.solve([0.3, 0, 0.5, 0, 0, 0, 0], np.zeros(7))
        with pytest.raises(ValueError, match="q_seed"):
            solver.solve(X0, np.zeros(8))
        with pytest.raises(ValueError, match="finite"):
            solver.solve(X0, [0, 0, 0, np.inf, 0, 0, 0])
    with pytest.raises(ValueError, match="dof_weights"):
        ApproximateIK(ROBOT, dof_weights=[1, 1, 1])
    with pytest.raises(ValueError, match="non-negative"):
        ApproximateIK(ROBOT, dof_weights=[1, 1, 1, -1, 0, 0])
    with pytest.raises(ValueError, match="at least one positive"):
        ApproximateIK(ROBOT, position_weight=0, rotation_weight=0)
    with pytest.raises(ValueError, match="method"):
        ApproximateIK(ROBOT, method="newton")
    with pytest.raises(ValueError, match="rotation_weight"):
        ApproximateIK(ROBOT, rotation_weight=np.nan)
    with pytest.raises(ValueError, match="eps"):
        ExactIK(ROBOT, eps=0)
    with pytest.raises(ValueError, match="max_iter"):
        LBFGSB(max_iter=0)
    with pytest.raises(ValueError, match="gradient"):
        LBFGSB(gradient="forward")
    with pytest.raises(ValueError, match="gradient_tolerance"):
        ScipyLBFGSB(gradient_tolerance=-1.0)
    with pytest.raises(ValueError, match="one rotation weight"):
        ApproximateIK(ROBOT, dof_weights=[1, 1, 1, 1, 1, 0], method=LBFGSB(gradient="central"))
    with pytest.raises(ValueError, match="method"):
        ApproximateIK(ROBOT, method=ExactIK(ROBOT))


def test_a_method_by_name_is_its_default_settings():
    for name, settings_type in approxik.ik.METHOD_SETTINGS.items():
        by_name, by_settings = ApproximateIK(ROBOT, method=name), ApproximateIK(ROBOT, method=settings_type())
        assert by_name.settings == by_settings.settings and by_name.method == name
        assert by_name.max_iter == settings_type().max_iter
    target = ROBOT.forward(np.array([0.3, 0.4, -0.2, -1.1, 0.2, 0.7, 0.1]))
    a = ApproximateIK(ROBOT, method="lbfgsb").solve(target, np.zeros(7))
    b = ApproximateIK(ROBOT, method=LBFGSB()).solve(target, np.zeros(7))
    np.testing.assert_array_equal(a.q, b.q)


def test_the_solvers_declare_their_acceptance_rule_once():
    # the Python rule (accepts) and the compiled episode's rule (episode_solver) come from accept_unreached
    unreached = approxik.ik.IKResult(np.zeros(7), False, 0.1, 0.1, 5, 0.02)
    for ik in (ApproximateIK(ROBOT, method="lm"), ApproximateIK(ROBOT, method="lbfgsb"), ExactIK(ROBOT)):
        assert ik.accepts(unreached) is ik.accept_unreached
        assert ik.episode_solver().accept_unreached is ik.accept_unreached
        assert ik.accepts(approxik.ik.IKResult(np.zeros(7), True, 0.0, 0.0, 1, 0.0))
    assert ApproximateIK(ROBOT).accept_unreached and not ExactIK(ROBOT).accept_unreached


def test_non_unit_quaternion_is_normalised():
    target = ROBOT.forward(np.array([0.2, 0.5, -0.3, -1.0, 0.4, 0.8, 0.1]))
    scaled = target.copy()
    scaled[3:] *= 3.7
    for solver in (ApproximateIK(ROBOT), ExactIK(ROBOT)):
        a = solver.solve(target, np.zeros(7))
        b = solver.solve(scaled, np.zeros(7))
        np.testing.assert_allclose(a.q, b.q, atol=1e-12)


def test_solves_are_deterministic():
    rng = np.random.default_rng(4)
    ik = ApproximateIK(ROBOT, restarts=5)
    for _ in range(5):
        target = ROBOT.forward(rng.uniform(ROBOT.lower, ROBOT.upper))
        target[:3] *= 1.4
        a = ik.solve(target, np.zeros(7))
        b = ik.solve(target, np.zeros(7))
        np.testing.assert_array_equal(a.q, b.q)


def test_truncated_pseudo_inverse_matches_numpy_svd():
    rng = np.random.default_rng(7)
    W, V, out = np.empty((7, 6)), np.empty((6, 6)), np.empty(7)
    cases = [ROBOT.jacobian(np.zeros(7)), ROBOT.jacobian(0.3 * np.ones(7))]
    cases += [ROBOT.jacobian(rng.uniform(ROBOT.lower, ROBOT.upper)) for _ in range(30)]
    for s_small in (3e-6, 2e-5, 5e-3, 0.5):  # singular values around and far from eps = 1e-5
        U, _, Vt = np.linalg.svd(rng.normal(size=(6, 7)))
        S = np.array([2.0, 1.0, 0.5, 0.1, 0.05, s_small])
        cases.append((U * S) @ Vt[:6])
    for J in cases:
        v = rng.normal(size=6)
        U, S, Vt = np.linalg.svd(J, full_matrices=False)
        expected = Vt.T @ (np.where(S < 1e-5, 0.0, 1.0 / np.where(S == 0, 1, S)) * (U.T @ v))
        _ik_kernels.truncated_pinv_solve(np.ascontiguousarray(J), v, 1e-5, W, V, out)
        np.testing.assert_allclose(out, expected, atol=1e-9 * max(1.0, np.abs(expected).max()))
