import numpy as np
import pytest

import approxik
from approxik import oracle
from approxik.dmp import DMP, CartesianDMP, dmp_constants
from approxik.policies import run_cartesian_episode, run_joint_episode
from approxik.rotations import quaternion_exp, quaternion_multiply

# Also run with NUMBA_DISABLE_JIT=1 (make test-nojit): the kernels as plain Python.
pytestmark = pytest.mark.kernels

T = np.linspace(0.0, 1.0, 101)
MIN_JERK = 10 * T**3 - 15 * T**4 + 6 * T**5


def _angle(Qa, Qb):
    return 2 * np.arccos(np.clip(np.abs(np.sum(Qa * Qb, axis=1)), 0, 1))


def _pose_demo():
    P = np.zeros((101, 7))
    P[:, 0] = 0.3 * np.sin(np.pi * T) ** 2
    P[:, 1] = 0.2 * MIN_JERK
    P[:, 2] = 0.5 + 0.1 * np.sin(np.pi * T) ** 2
    q0 = np.array([0.0, 1.0, 0.0, 0.0])
    for i in range(101):
        e, o = np.empty(4), np.empty(4)
        quaternion_exp(np.array([0.3 * np.sin(np.pi * T[i]) ** 2, 0.6 * MIN_JERK[i], -0.4 * MIN_JERK[i]]) / 2, e)
        quaternion_multiply(e, q0, o)
        P[i, 3:] = o
    return P


def test_constants_are_the_reference_ones():
    # Expected values evaluated from the reference canonical system (approxik.dmp's docstring; bolero's DMP): phase
    # s(t) = 0.01 ** (t / T), centres c_i = 0.01 ** (i / 49) (c_1 = 0.910298, c_48 = 0.0109854), widths
    # h_i = -ln(0.8) / (c_{i+1} - c_i) ** 2 (h_0 = 27.732, h_48 = h_49 = 229799.54). tests/test_oracles.py
    # compares all of them with these formulas.
    c = dmp_constants(1.0, 0.01)
    assert c.n_phases == 101
    np.testing.assert_allclose(c.centers[:3], [1.0, 0.91030, 0.82864], atol=1e-5)
    np.testing.assert_allclose(c.centers[-2:], [0.010985, 0.01], atol=1e-6)
    np.testing.assert_allclose(c.widths[:3], [27.73, 33.47, 40.39], atol=0.01)
    assert c.widths[-1] == c.widths[-2] and abs(c.widths[-1] - 229799.5) < 0.1
    np.testing.assert_allclose(c.phase([0.0, 0.5, 1.0]), [1.0, 0.1, 0.01], rtol=1e-12)
    assert dmp_constants(2.0, 0.01).n_phases == 201


def test_schedule_and_zero_weights_reach_the_goal():
    dmp = DMP(2)
    dmp.configure(goal=[1.0, -1.0])
    dmp.reset()
    first = dmp.step([0.0, 1.0])
    np.testing.assert_array_equal(first, [0.0, 1.0])  # the first step returns its input
    Y = [first]
    while dmp.can_step():
        Y.append(dmp.step(Y[-1]))
    Y = np.array(Y)
    assert Y.shape == (101, 2)
    assert np.abs(Y[-1] - [1.0, -1.0]).max() < 2e-3
    with pytest.raises(RuntimeError, match="reset"):
        dmp.step(Y[-1])
    # longer execution time: more steps, same goal
    slow = DMP(2, execution_time=2.0)
    slow.configure(start=[0.0, 1.0], goal=[1.0, -1.0])
    Y2 = slow.open_loop()
    assert Y2.shape == (201, 2) and np.abs(Y2[-1] - [1.0, -1.0]).max() < 2e-3
    # the start is where the movement begins, the goal where it ends
    moved = DMP(2)
    moved.configure(start=[0.5, 0.5], goal=[-1.0, 2.0])
    Y3 = moved.open_loop()
    np.testing.assert_array_equal(Y3[0], [0.5, 0.5])
    assert np.abs(Y3[-1] - [-1.0, 2.0]).max() < 3e-3
    # zero weights follow the moving goal closely: overshoot below 0.1 % of the amplitude (Euler integration)
    assert Y3[:, 1].max() - 2.0 < 1.5e-3 and Y3[:, 0].min() + 1.0 > -1.5e-3


def test_weights_shape_the_movement_and_are_dimension_major():
    dmp = DMP(2)
    dmp.configure(start=[0.0, 0.0], goal=[0.0, 0.0])
    w = np.zeros(100)
    w[50 + 10] = 500.0  # dimension 1, RBF 10
    dmp.set_weights(w)
    Y = dmp.open_loop()
    assert np.abs(Y[:, 0]).max() == 0.0
    assert Y[:, 1].max() > 1e-3
    with pytest.raises(ValueError, match="100 values"):
        dmp.set_weights(np.zeros(99))
    with pytest.raises(ValueError, match="finite"):
        dmp.set_weights(np.full(100, np.nan))


def test_imitation_reproduces_a_smooth_demonstration():
    demo = np.column_stack([np.cos(2.5 * np.pi * T), 0.5 + np.cos(1.5 * np.pi * T)])
    dmp = DMP(2)
    dmp.imitate(demo)
    Y = dmp.open_loop()
    assert np.abs(Y - demo).max() < 1e-3  # measured: 2.8e-4
    # new goal: the end moves there, the shape stays
    dmp.configure(goal=[0.2, 0.3])
    Y2 = dmp.open_loop()
    assert np.abs(Y2[-1] - [0.2, 0.3]).max() < 5e-3


def test_cartesian_dmp_zero_weights_and_imitation():
    start = np.array([-0.2, -0.5, 0.8, 0.0, 1.0, 0.0, 0.0])
    goal = np.array([0.2, -0.5, 0.8, np.cos(0.4), np.sin(0.4), 0.0, 0.0])
    dmp = CartesianDMP()
    dmp.configure(start=start, goal=goal)
    P = dmp.open_loop()
    assert P.shape == (101, 7)
    np.testing.assert_array_equal(P[0], start)
    assert np.abs(P[-1, :3] - goal[:3]).max() < 1e-3
    assert _angle(P[-1:, 3:], goal[None, 3:])[0] < 1e-3
    demo = _pose_demo()
    dmp.imitate(demo)
    P = dmp.open_loop()
    assert np.abs(P[:, :3] - demo[:, :3]).max() < 1e-4  # measured: 2.2e-5 m
    assert _angle(P[:, 3:], demo[:, 3:]).max() < 1e-3  # measured: 3.0e-4 rad (the first rotation step lags)


def test_quaternion_sign_of_the_input_does_not_matter():
    dmp = CartesianDMP()
    dmp.configure(start=[0, 0, 0.5, 0, 1, 0, 0], goal=[0.1, 0, 0.5, 0, np.cos(0.3), np.sin(0.3), 0])
    dmp.set_weights(np.random.default_rng(0).normal(0, 50, 300))
    pose = np.array([0.0, 0.0, 0.5, 0.0, 1.0, 0.0, 0.0])
    a = [dmp.step(pose) for _ in range(5)]
    dmp.reset()
    flipped = pose.copy()
    flipped[3:] *= -1
    b = [dmp.step(flipped) for _ in range(5)]
    for x, y in zip(a[1:], b[1:]):
        np.testing.assert_allclose(x[:3], y[:3], atol=1e-15)
        assert abs(abs(x[3:] @ y[3:]) - 1) < 1e-12


def test_compiled_episodes_match_the_python_classes():
    robot = approxik.iiwa14()
    c = dmp_constants(1.0, 0.01)
    rng = np.random.default_rng(1)
    # joint space: the kernel equals stepping the DMP class in the closed loop with clipping
    # the reference joint start and goal (tests/test_ik.py: Q_START, Q_GOAL) to two decimals
    q0 = np.array([-2.5, 0.6, 1.28, -0.84, -0.64, 2.02, 1.54])
    g = np.array([-1.7, 0.55, 1.14, -0.84, -0.55, 1.99, 2.26])
    w = rng.normal(0, 200, 350)
    trace = run_joint_episode(robot, c, w.reshape(7, 50), q0, g)
    dmp = DMP(7)
    dmp.set_weights(w)
    dmp.configure(goal=g)
    q = q0.copy()
    for t in range(101):
        q = robot.clip(dmp.step(q))
        np.testing.assert_allclose(trace.joints[t], q, atol=1e-12)
    # ... and the NumPy/pinocchio oracle
    b = oracle.run_joint_episode(robot, c, w.reshape(7, 50), q0, g)
    np.testing.assert_allclose(trace.joints, b.joints, atol=1e-12)
    np.testing.assert_allclose(trace.poses, b.poses, atol=1e-12)
    # Cartesian: the compiled loop against the oracle (pinocchio kinematics, NumPy DMP, NumPy/scipy solvers)
    x0 = np.array([-0.2, -0.5, 0.8, 0.0, 1.0, 0.0, 0.0])
    xg = np.array([0.2, -0.5, 0.8, 0.0, 1.0, 0.0, 0.0])
    w = rng.normal(0, 100, 300).reshape(6, 50)
    # the exact IK is one Newton iteration in both: the same joints, the same dropped commands
    ik = approxik.ExactIK(robot)
    a = run_cartesian_episode(robot, c, w, x0, xg, q0, ik)
    b = oracle.run_cartesian_episode(robot, c, w, x0, xg, q0, ik)
    np.testing.assert_allclose(a.joints, b.joints, atol=1e-9)
    np.testing.assert_array_equal(a.ik_failed, b.ik_failed)
    assert a.ik_failed.any() and not a.ik_failed.all()  # the hold rule was exercised
    # the approximate IKs are different optimisers (a 7-joint arm has a null space for each to drift in): the
    # flange follows the same path to the IK's accuracy, and no command is dropped
    for ik in (approxik.ApproximateIK(robot), approxik.ApproximateIK(robot, method="lbfgsb")):
        a = run_cartesian_episode(robot, c, w, x0, xg, q0, ik)
        b = oracle.run_cartesian_episode(robot, c, w, x0, xg, q0, ik)
        np.testing.assert_allclose(a.poses[:, :3], b.poses[:, :3], atol=5e-3)
        assert not a.ik_failed.any() and not b.ik_failed.any()
