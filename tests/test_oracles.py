"""The public kinematics, rotation and DMP APIs against independent implementations.

Oracles: scipy's ``Rotation`` for the rotation functions, pinocchio for forward kinematics, Jacobians and a damped
least-squares IK written here, and a NumPy transcription (written here, from the equations in the docstring of
:mod:`approxik.dmp`) of the DMPs. Only public functions and classes of approxik are called, so these tests stay valid
whatever the compiled kernels behind them look like.
"""
import math

import numpy as np
import pinocchio as pin
import pytest
from scipy.spatial.transform import Rotation

import approxik
from approxik import ApproximateIK
from approxik import rotations as rot
from approxik.dmp import DMP, CartesianDMP, dmp_constants

# Also run with NUMBA_DISABLE_JIT=1 (make test-nojit): the kernels as plain Python.
pytestmark = pytest.mark.kernels

ROBOT = approxik.iiwa14()
RNG_SEED = 20161101  # any seed; fixed so that a failure can be replayed

# The start and goal of the reference viapoint problem (rock-learning/approxik, evaluation/viapoint_config.py: x0, g)
X0 = np.array([-0.2, -0.5, 0.8, 0.0, 1.0, 0.0, 0.0])
G = np.array([0.2, -0.5, 0.8, 0.0, 1.0, 0.0, 0.0])
# The joint-space start and goal of that problem (tests/test_ik.py: Q_START, Q_GOAL; its make_joint_dmp solves x0
# from q = 0 and then g from the start joints with KDL's Newton-Raphson, eps 1e-5), rounded to 6 decimals
Q_START = np.array([-2.508305, 0.597590, 1.281440, -0.836910, -0.641904, 2.020247, 1.544395])
Q_GOAL = np.array([-1.715370, 0.551481, 1.140466, -0.836904, -0.548733, 1.991237, 2.258185])


def _unit_quaternions(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _scipy(q):
    """scipy's rotation of a scalar-first quaternion (scipy's own order is scalar-last)."""
    return Rotation.from_quat([q[1], q[2], q[3], q[0]])


# --- rotations against scipy -----------------------------------------------------------------------------------------
def test_matrix_and_quaternion_conversions_match_scipy():
    rng = np.random.default_rng(RNG_SEED)
    R, q = np.empty((3, 3)), np.empty(4)
    for qa in _unit_quaternions(rng, 500):
        rot.matrix_from_quaternion(qa, R)
        np.testing.assert_allclose(R, _scipy(qa).as_matrix(), atol=1e-14)
        rot.quaternion_from_matrix(_scipy(qa).as_matrix(), q)
        assert abs(abs(q @ qa) - 1.0) < 1e-13  # the same rotation, either sign
        np.testing.assert_allclose(_scipy(q).as_matrix(), _scipy(qa).as_matrix(), atol=1e-14)
    # near-half-turns take the other branches of the conversion
    for axis in np.eye(3):
        for angle in (math.pi, math.pi - 1e-9, math.pi - 0.1):
            Rs = Rotation.from_rotvec(angle * axis).as_matrix()
            rot.quaternion_from_matrix(Rs, q)
            np.testing.assert_allclose(_scipy(q).as_matrix(), Rs, atol=1e-13)


def test_quaternion_product_composes_rotations_like_scipy():
    rng = np.random.default_rng(RNG_SEED + 1)
    out, conj, ident = np.empty(4), np.empty(4), np.empty(4)
    for a, b in zip(_unit_quaternions(rng, 300), _unit_quaternions(rng, 300)):
        rot.quaternion_multiply(a, b, out)
        np.testing.assert_allclose(_scipy(out).as_matrix(), (_scipy(a) * _scipy(b)).as_matrix(), atol=1e-14)
        rot.quaternion_conjugate(a, conj)
        np.testing.assert_allclose(_scipy(conj).as_matrix(), _scipy(a).inv().as_matrix(), atol=1e-14)
        rot.quaternion_multiply(a, conj, ident)
        np.testing.assert_allclose(ident, [1.0, 0.0, 0.0, 0.0], atol=1e-15)


def test_rotation_vectors_and_angles_match_scipy():
    rng = np.random.default_rng(RNG_SEED + 2)
    v_kdl, v_log = np.empty(3), np.empty(3)
    qs = _unit_quaternions(rng, 400)
    for qa in qs:
        Rs = _scipy(qa)
        expected = Rs.as_rotvec()  # angle in [0, pi]
        rot.log_map(Rs.as_matrix(), v_log)
        rot.rotvec_from_matrix(Rs.as_matrix(), v_kdl)
        if np.linalg.norm(expected) < math.pi - 1e-6:  # at a half turn the sign of the axis is a convention
            np.testing.assert_allclose(v_log, expected, atol=1e-12)
            np.testing.assert_allclose(v_kdl, expected, atol=1e-9)
    # tiny angles: the log map keeps full relative precision
    for angle in (1e-7, 1e-10, 1e-14):
        axis = np.array([0.36, 0.48, 0.8])
        rot.log_map(Rotation.from_rotvec(angle * axis).as_matrix(), v_log)
        np.testing.assert_allclose(v_log, angle * axis, rtol=1e-6, atol=0)


def test_quaternion_exp_and_log_are_inverse_and_twice_the_log_is_the_rotation_vector():
    rng = np.random.default_rng(RNG_SEED + 3)
    log, back = np.empty(3), np.empty(4)
    for qa in _unit_quaternions(rng, 500):
        rot.quaternion_log(qa, log)
        rot.quaternion_exp(log, back)
        np.testing.assert_allclose(back, qa, atol=1e-12)  # exp(log q) = q for every unit q, both signs
        if qa[0] >= 0:  # the hemisphere of the rotation vector with angle in [0, pi]
            np.testing.assert_allclose(2.0 * log, _scipy(qa).as_rotvec(), atol=1e-12)
    for v in rng.uniform(-1.0, 1.0, size=(500, 3)):
        v *= rng.uniform(0.0, math.pi - 1e-3) / np.linalg.norm(v)  # |v| < pi: log(exp v) = v
        rot.quaternion_exp(v, back)
        assert abs(np.linalg.norm(back) - 1.0) < 1e-15
        rot.quaternion_log(back, log)
        np.testing.assert_allclose(log, v, atol=1e-9)
        np.testing.assert_allclose(_scipy(back).as_rotvec(), 2.0 * v if back[0] >= 0 else _scipy(back).as_rotvec(),
                                   atol=1e-12)
    rot.quaternion_exp(np.zeros(3), back)
    np.testing.assert_array_equal(back, [1.0, 0.0, 0.0, 0.0])


def test_left_jacobian_inverse_is_the_derivative_of_the_log_under_a_left_perturbation():
    rng = np.random.default_rng(RNG_SEED + 4)
    Jinv = np.empty((3, 3))
    h = 1e-6
    for r in rng.normal(size=(50, 3)):
        r *= rng.uniform(0.05, math.pi - 0.05) / np.linalg.norm(r)
        rot.left_jacobian_inverse(r, Jinv)
        R = Rotation.from_rotvec(r)
        numeric = np.empty((3, 3))
        for i, e in enumerate(np.eye(3)):  # d log(exp(dw) R) / d dw by central differences with scipy
            numeric[:, i] = ((Rotation.from_rotvec(h * e) * R).as_rotvec()
                             - (Rotation.from_rotvec(-h * e) * R).as_rotvec()) / (2 * h)
        np.testing.assert_allclose(Jinv, numeric, atol=1e-7)


# --- forward kinematics against pinocchio ----------------------------------------------------------------------------
def _pinocchio():
    model = pin.buildModelFromUrdf(ROBOT.urdf_path)
    base, tip = model.getFrameId(ROBOT.base_link), model.getFrameId(ROBOT.tip_link)
    index = [model.joints[model.getJointId(name)].idx_q for name in ROBOT.joint_names]
    return model, model.createData(), base, tip, index


PIN = _pinocchio()


def _pin_q(q):
    model, _, _, _, index = PIN
    full = pin.neutral(model)
    full[index] = q
    return full


def _pin_fk(q):
    """Tip placement in the base frame and the Jacobian (6, n) in base axes, both by pinocchio."""
    model, data, base, tip, index = PIN
    full = _pin_q(q)
    pin.framesForwardKinematics(model, data, full)
    M = data.oMf[base].actInv(data.oMf[tip])
    J = pin.computeFrameJacobian(model, data, full, tip, pin.LOCAL_WORLD_ALIGNED)[:, index]
    Rb = data.oMf[base].rotation.T
    return M, np.vstack([Rb @ J[:3], Rb @ J[3:]])


def test_forward_kinematics_and_jacobian_match_pinocchio():
    rng = np.random.default_rng(RNG_SEED + 5)
    R = np.empty((3, 3))
    for q in rng.uniform(ROBOT.lower, ROBOT.upper, size=(200, ROBOT.n_joints)):
        M, J = _pin_fk(q)
        pose = ROBOT.forward(q)
        np.testing.assert_allclose(pose[:3], M.translation, atol=1e-12)
        rot.matrix_from_quaternion(pose[3:], R)
        np.testing.assert_allclose(R, M.rotation, atol=1e-12)
        np.testing.assert_allclose(ROBOT.jacobian(q), J, atol=1e-12)


def test_reference_joints_reach_the_reference_poses():
    R = np.empty((3, 3))
    for q, pose in ((Q_START, X0), (Q_GOAL, G)):
        M, _ = _pin_fk(q)
        np.testing.assert_allclose(M.translation, pose[:3], atol=5e-6)  # the 6 printed decimals
        rot.matrix_from_quaternion(pose[3:], R)
        assert np.linalg.norm(pin.log3(R.T @ M.rotation)) < 1e-5


# --- the approximate IK against a damped least-squares IK on pinocchio -----------------------------------------------
def _weighted_distance(q, target, wp, wr):
    """wp |p - p_d|^2 + wr theta^2, evaluated with pinocchio."""
    M, _ = _pin_fk(q)
    Rd = _scipy(target[3:]).as_matrix()
    theta = np.linalg.norm(pin.log3(Rd.T @ M.rotation))
    return wp * float(np.sum((M.translation - target[:3]) ** 2)) + wr * theta**2


def _pinocchio_dls(target, q, wp, wr, iterations=300):
    """Levenberg-Marquardt on the weighted residual (sqrt(wp) (p - p_d), sqrt(wr) log(R_d^T R)) with the joint
    limits as a projection, everything from pinocchio."""
    Rd = _scipy(target[3:]).as_matrix()
    sw = np.sqrt([wp] * 3 + [wr] * 3)
    lo, hi = ROBOT.lower, ROBOT.upper
    q = np.clip(q, lo, hi)

    def residual(q):
        M, J = _pin_fk(q)
        E = Rd.T @ M.rotation
        e = pin.log3(E)
        # d log(Rd^T R) / dq: the right Jacobian of the log times the angular Jacobian in the tip frame
        Jr = pin.Jlog3(E) @ M.rotation.T @ J[3:]
        return sw * np.r_[M.translation - target[:3], e], sw[:, None] * np.vstack([J[:3], Jr])

    f, A = residual(q)
    lam = 1e-3
    for _ in range(iterations):
        step = np.linalg.solve(A.T @ A + lam * np.eye(len(q)), -A.T @ f)
        q_new = np.clip(q + step, lo, hi)
        f_new, A_new = residual(q_new)
        if f_new @ f_new < f @ f:
            q, f, A, lam = q_new, f_new, A_new, max(lam / 3, 1e-12)
        else:
            lam *= 4
        if f @ f < 1e-24 or lam > 1e8:
            break
    return q


@pytest.mark.parametrize("method", ["lm", "lbfgsb"])
def test_reachable_targets_are_reached_as_by_a_pinocchio_dls(method):
    rng = np.random.default_rng(RNG_SEED + 6)
    wp, wr = 1.0, 0.001  # the approximate IK's defaults (those of the reference experiments)
    ik = ApproximateIK(ROBOT, position_weight=wp, rotation_weight=wr, method=method)
    for _ in range(15):
        q_true = rng.uniform(0.8 * ROBOT.lower, 0.8 * ROBOT.upper)
        seed = np.clip(q_true + rng.normal(0.0, 0.3, ROBOT.n_joints), ROBOT.lower, ROBOT.upper)
        target = ROBOT.forward(q_true)
        res = ik.solve(target, seed)
        oracle = _pinocchio_dls(target, seed, wp, wr)
        d_oracle = _weighted_distance(oracle, target, wp, wr)
        d = _weighted_distance(res.q, target, wp, wr)
        assert d_oracle < 1e-16  # the oracle reaches the target
        assert res.distance == pytest.approx(d, rel=1e-6, abs=1e-15)  # the reported distance is pinocchio's
        if method == "lm":
            M, _ = _pin_fk(res.q)
            np.testing.assert_allclose(M.translation, target[:3], atol=1e-5)
            assert d < 1e-10
        else:  # stops on the objective's gradient (1e-4), leaving up to 0.1 rad where w_rot = 0.001
            M, _ = _pin_fk(res.q)
            assert d < 5e-5 and np.linalg.norm(M.translation - target[:3]) < 2e-3


def test_closest_pose_to_unreachable_targets_is_as_close_as_the_pinocchio_dls():
    rng = np.random.default_rng(RNG_SEED + 7)
    wp, wr = 1.0, 0.001
    ik = ApproximateIK(ROBOT, position_weight=wp, rotation_weight=wr, method="lm")
    for _ in range(10):
        q_true = rng.uniform(0.8 * ROBOT.lower, 0.8 * ROBOT.upper)
        target = ROBOT.forward(q_true)
        direction = target[:3] - np.array([0.0, 0.0, 0.36])  # away from the shoulder
        target[:3] += 0.5 * direction / np.linalg.norm(direction)  # beyond the 0.8 m reach
        res = ik.solve(target, q_true)
        oracle = _pinocchio_dls(target, q_true, wp, wr)
        d, d_oracle = _weighted_distance(res.q, target, wp, wr), _weighted_distance(oracle, target, wp, wr)
        assert d > 1e-3  # really out of reach
        # as close as the oracle to 0.1 mm of weighted distance (LM stops after 100 iterations; both may end
        # anywhere on the redundant arm's self-motion, so the joints themselves differ)
        assert math.sqrt(d) <= math.sqrt(d_oracle) + 1e-4, (d, d_oracle)
        assert ROBOT.within_limits(res.q)


# --- DMPs against a NumPy transcription of their equations -----------------------------------------------------------
ALPHA, BETA = 25.0, 6.25  # transformation system gains of the reference DMP (approxik.dmp's docstring)


def _phase_constants(T, dt, n_features):
    """b, centres and widths from the canonical system s(t) = 0.01 ** (t / T) of the reference DMP."""
    n_phases = int(T / dt + 0.5) + 1
    b = 0.01 ** (1.0 / (n_phases - 1))  # = 1 - alpha_cs dt / T with alpha_cs = (1 - 0.01 ** (1 / (N - 1))) (N - 1)
    centres = 0.01 ** (np.arange(n_features) / (n_features - 1))
    widths = -math.log(0.8) / np.diff(centres) ** 2
    return n_phases, b, centres, np.r_[widths, widths[-1]]


def _forcing(s, W, centres, widths):
    psi = np.exp(-widths * (s - centres) ** 2)
    return s * (W @ psi) / psi.sum()


def _minimum_jerk_goal(y0, g, t, T):
    """Fifth-order moving goal (position, velocity, acceleration) from (y0, 0, 0) to (g, 0, 0), resting after T."""
    if t >= T:
        return g, 0.0 * g, 0.0 * g
    u = t / T
    a = g - y0
    return (y0 + a * (10 * u**3 - 15 * u**4 + 6 * u**5), a * (30 * u**2 - 60 * u**3 + 30 * u**4) / T,
            a * (60 * u - 180 * u**2 + 120 * u**3) / T**2)


def _position_open_loop(y0, g, W, T=1.0, dt=0.01):
    """Positions (N, n) of a position DMP driven on its own output: 4 Euler sub-steps per step, phase and moving goal
    taken at each sub-step's start."""
    n_phases, b, centres, widths = _phase_constants(T, dt, W.shape[1])
    y, z = y0.astype(float).copy(), np.zeros_like(y0, dtype=float)
    out = [y.copy()]
    h = dt / 4
    for k in range(1, n_phases):
        for j in range(4):
            t = (k - 1) * dt + j * h
            s = b ** (t / dt)
            gt, gdt, gddt = _minimum_jerk_goal(y0, g, t, T)
            zd = (ALPHA * (BETA * (gt - y) + T * gdt - z) + T * T * gddt + _forcing(s, W, centres, widths)) / T
            y, z = y + z / T * h, z + zd * h
        out.append(y.copy())
    return np.array(out)


def _qmul(a, b):
    return np.array([a[0] * b[0] - a[1:] @ b[1:], *(a[0] * b[1:] + b[0] * a[1:] + np.cross(a[1:], b[1:]))])


def _qlog(q):
    nv = np.linalg.norm(q[1:])
    return np.zeros(3) if nv == 0 else math.acos(min(1.0, max(-1.0, q[0]))) * q[1:] / nv


def _qexp(v):
    n = np.linalg.norm(v)
    return np.r_[1.0, 0, 0, 0] if n == 0 else np.r_[math.cos(n), math.sin(n) * v / n]


def _cartesian_open_loop(start, goal, W, T=1.0, dt=0.01):
    """Poses (N, 7): the position DMP on x, y, z and the quaternion DMP (one Euler step per step, Ude et al.)."""
    n_phases, b, centres, widths = _phase_constants(T, dt, W.shape[1])
    P = np.empty((n_phases, 7))
    P[:, :3] = _position_open_loop(start[:3], goal[:3], W[:3], T, dt)
    q, eta, qg = start[3:].copy(), np.zeros(3), goal[3:]
    P[0, 3:] = q
    for k in range(1, n_phases):
        s = b ** (k - 1)  # the phase at the start of the step
        if q @ qg < 0:
            q = -q  # into the goal's hemisphere: the log error is sign sensitive
        err = 2.0 * _qlog(_qmul(qg, q * np.r_[1.0, -1, -1, -1]))
        etad = (ALPHA * (BETA * err - eta) + _forcing(s, W[3:], centres, widths)) / T
        q = _qmul(_qexp(dt / 2 * eta / T), q)
        eta = eta + etad * dt
        P[k, 3:] = q
    return P


def test_dmp_constants_follow_the_canonical_system():
    for T, dt, nf in ((1.0, 0.01, 50), (2.0, 0.01, 50), (1.0, 0.005, 20)):
        c = dmp_constants(T, dt, nf)
        n_phases, b, centres, widths = _phase_constants(T, dt, nf)
        assert c.n_phases == n_phases
        assert c.b == pytest.approx(b, rel=1e-14)
        np.testing.assert_allclose(c.centers, centres, rtol=1e-12)
        np.testing.assert_allclose(c.widths, widths, rtol=1e-9)  # differences of close centres lose digits
        np.testing.assert_allclose(c.phase([0.0, T / 2, T]), [1.0, 0.1, 0.01], rtol=1e-12)


def test_joint_dmp_matches_the_numpy_transcription():
    rng = np.random.default_rng(RNG_SEED + 8)
    for n_dims in (1, 7):
        dmp = DMP(n_dims, execution_time=1.0, dt=0.01)
        W = rng.normal(0.0, 200.0, (n_dims, 50))
        y0, g = rng.uniform(-1, 1, n_dims), rng.uniform(-1, 1, n_dims)
        dmp.set_weights(W.ravel())
        dmp.configure(start=y0, goal=g)
        np.testing.assert_allclose(dmp.open_loop(), _position_open_loop(y0, g, W), rtol=1e-10, atol=1e-12)


def test_joint_dmp_in_the_closed_loop_restarts_from_each_measurement():
    rng = np.random.default_rng(RNG_SEED + 9)
    W = rng.normal(0.0, 100.0, (2, 50))
    y0, g = np.array([0.0, 1.0]), np.array([1.0, -0.5])
    dmp = DMP(2)
    dmp.set_weights(W)
    dmp.configure(start=y0, goal=g)
    n_phases, b, centres, widths = _phase_constants(1.0, 0.01, 50)
    y, z, h = y0.copy(), np.zeros(2), 0.01 / 4
    np.testing.assert_array_equal(dmp.step(y0), y0)  # the first output is the input
    for k in range(1, n_phases):
        measured = y + rng.normal(0.0, 1e-3, 2)  # a plant that does not follow exactly
        y = measured.copy()
        for j in range(4):
            t = (k - 1) * 0.01 + j * h
            gt, gdt, gddt = _minimum_jerk_goal(y0, g, t, 1.0)
            zd = ALPHA * (BETA * (gt - y) + gdt - z) + gddt + _forcing(b ** (t / 0.01), W, centres, widths)
            y, z = y + z * h, z + zd * h
        np.testing.assert_allclose(dmp.step(measured), y, rtol=1e-10, atol=1e-12)
    assert not dmp.can_step()


def test_cartesian_dmp_matches_the_numpy_transcription():
    rng = np.random.default_rng(RNG_SEED + 10)
    for _ in range(3):
        W = rng.normal(0.0, 100.0, (6, 50))
        start = np.r_[rng.uniform(-0.5, 0.5, 3), _unit_quaternions(rng, 1)[0]]
        goal = np.r_[rng.uniform(-0.5, 0.5, 3), _unit_quaternions(rng, 1)[0]]
        dmp = CartesianDMP()
        dmp.set_weights(W.ravel())
        dmp.configure(start=start, goal=goal)
        P, expected = dmp.open_loop(), _cartesian_open_loop(start, goal, W)
        np.testing.assert_allclose(P[:, :3], expected[:, :3], rtol=1e-10, atol=1e-12)
        # the same orientations (the sign of a quaternion is not part of the comparison)
        np.testing.assert_allclose(np.abs(np.sum(P[:, 3:] * expected[:, 3:], axis=1)), 1.0, atol=1e-12)
    # zero weights: the orientation converges to the goal
    dmp = CartesianDMP()
    dmp.configure(start=X0, goal=np.r_[G[:3], 0.0, 0.0, 1.0, 0.0])
    P = dmp.open_loop()
    assert 2 * np.arccos(min(1.0, abs(P[-1, 3:] @ [0.0, 0.0, 1.0, 0.0]))) < 0.05  # angle to the goal [rad]
