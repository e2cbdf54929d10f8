import numpy as np
import pinocchio as pin
import pytest

import approxik
from approxik.robot import Robot
from approxik.rotations import (
    log_map,
    matrix_from_quaternion,
    quaternion_from_matrix,
    rotvec_from_matrix,
)

# Also run with NUMBA_DISABLE_JIT=1 (make test-nojit): the kernels as plain Python.
pytestmark = pytest.mark.kernels


def _pin_relative(robot, q_full_of_chain, model, data, fb, ft):
    pin.framesForwardKinematics(model, data, q_full_of_chain)
    return data.oMf[fb].inverse() * data.oMf[ft]


def test_iiwa14_matches_pinocchio_fk_and_jacobian():
    robot = approxik.iiwa14()
    model, data, fb, ft = robot.pinocchio_model()
    rng = np.random.default_rng(0)
    for _ in range(300):
        q = rng.uniform(robot.lower, robot.upper)
        M = _pin_relative(robot, q, model, data, fb, ft)
        T = robot.forward_transform(q)
        np.testing.assert_allclose(T[:3, :3], M.rotation, atol=1e-12)
        np.testing.assert_allclose(T[:3, 3], M.translation, atol=1e-12)
        pose = robot.forward(q)
        R = np.empty((3, 3))
        matrix_from_quaternion(pose[3:], R)
        np.testing.assert_allclose(R, M.rotation, atol=1e-12)
        J = pin.computeFrameJacobian(model, data, q, ft, pin.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(robot.jacobian(q), J, atol=1e-12)


def test_iiwa14_facts():
    robot = approxik.iiwa14()
    assert robot.n_joints == 7
    # the reference experiments' limits (rock-learning/approxik, evaluation/viapoint_config.py: qhi)
    np.testing.assert_allclose(robot.upper, [2.94, 2.08, 2.94, 2.08, 2.94, 2.08, 3.03])
    np.testing.assert_allclose(robot.lower, -robot.upper)
    # stretched upright: the URDF's joint offsets 0.1575 + 0.2025 + 0.2045 + 0.2155 + 0.1845 + 0.2155 + 0.081 m
    np.testing.assert_allclose(robot.forward(np.zeros(7)), [0, 0, 1.261, 1, 0, 0, 0], atol=1e-11)
    # batch equals single
    Q = np.random.default_rng(1).uniform(robot.lower, robot.upper, (20, 7))
    np.testing.assert_array_equal(robot.forward_batch(Q), np.array([robot.forward(q) for q in Q]))


def test_jacobian_matches_finite_differences():
    robot = approxik.iiwa14()
    rng = np.random.default_rng(2)
    h = 1e-7
    for _ in range(20):
        q = rng.uniform(robot.lower, robot.upper)
        J = robot.jacobian(q)
        T0 = robot.forward_transform(q)
        for i in range(7):
            dq = np.zeros(7)
            dq[i] = h
            T1 = robot.forward_transform(q + dq)
            np.testing.assert_allclose((T1[:3, 3] - T0[:3, 3]) / h, J[:3, i], atol=1e-5)
            w = np.empty(3)
            log_map(T1[:3, :3] @ T0[:3, :3].T, w)
            np.testing.assert_allclose(w / h, J[3:, i], atol=1e-5)


_GENERAL_URDF = """<?xml version="1.0"?>
<robot name="toy">
  <link name="base"/>
  <link name="a"/>
  <link name="b"/>
  <link name="c"/>
  <link name="tool"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="a"/>
    <origin xyz="0 0 0.3" rpy="0.1 0.2 0.3"/><axis xyz="1 0 0"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="a"/><child link="b"/>
    <origin xyz="0.2 0 0.1" rpy="0 0.5 0"/><axis xyz="0 1 1"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="fixed_mid" type="fixed"><parent link="b"/><child link="c"/><origin xyz="0 0.1 0" rpy="0.3 0 0"/></joint>
  <joint name="j3" type="revolute"><parent link="c"/><child link="tool"/>
    <origin xyz="0 0 0.25" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
</robot>
"""


def test_general_axes_and_fixed_joints_match_pinocchio(tmp_path):
    path = tmp_path / "toy.urdf"
    path.write_text(_GENERAL_URDF)
    robot = Robot.from_urdf(path, "base", "tool")
    assert robot.n_joints == 3 and robot.joint_names == ("j1", "j2", "j3")
    model, data, fb, ft = robot.pinocchio_model()
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = rng.uniform(robot.lower, robot.upper)
        M = _pin_relative(robot, q, model, data, fb, ft)
        T = robot.forward_transform(q)
        np.testing.assert_allclose(T[:3, :3], M.rotation, atol=1e-12)
        np.testing.assert_allclose(T[:3, 3], M.translation, atol=1e-12)
        pin.computeJointJacobians(model, data, q)
        J = pin.getFrameJacobian(model, data, ft, pin.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(robot.jacobian(q), J, atol=1e-12)


def test_sub_chain_is_relative_to_its_base():
    full = approxik.iiwa14()
    sub = Robot.from_urdf(approxik.IIWA14_URDF, "link_2", "link_5")
    assert sub.joint_names == ("joint_3", "joint_4", "joint_5")
    model, data, fb, ft = sub.pinocchio_model()
    rng = np.random.default_rng(4)
    for _ in range(20):
        q = rng.uniform(full.lower, full.upper)
        M = _pin_relative(full, q, model, data, fb, ft)
        np.testing.assert_allclose(sub.forward_transform(q[2:5])[:3, 3], M.translation, atol=1e-12)


def test_bad_urdf_inputs(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        Robot.from_urdf(tmp_path / "missing.urdf", "link_0", "link_7")
    with pytest.raises(ValueError, match="not a link"):
        Robot.from_urdf(approxik.IIWA14_URDF, "link_0", "flange")
    with pytest.raises(ValueError, match="No kinematic chain"):
        Robot.from_urdf(approxik.IIWA14_URDF, "link_7", "link_0")
    prismatic = _GENERAL_URDF.replace('name="j3" type="revolute"', 'name="j3" type="prismatic"')
    path = tmp_path / "prismatic.urdf"
    path.write_text(prismatic)
    with pytest.raises(ValueError, match="only revolute"):
        Robot.from_urdf(path, "base", "tool")
    broken = tmp_path / "broken.urdf"
    broken.write_text("<robot name='x'><link name='a'>")
    with pytest.raises(ValueError, match="Could not parse"):
        Robot.from_urdf(broken, "a", "a")


def test_bad_joint_vectors():
    robot = approxik.iiwa14()
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        robot.forward(np.zeros(6))
    with pytest.raises(ValueError, match="finite"):
        robot.forward([0, 0, np.nan, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="finite"):
        robot.jacobian([0, 0, np.inf, 0, 0, 0, 0])
    with pytest.raises(ValueError, match=r"\(m, 7\)"):
        robot.forward_batch(np.zeros((3, 6)))


def test_quaternion_convention_is_kdls():
    rng = np.random.default_rng(5)
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = np.empty((3, 3))
        matrix_from_quaternion(q, R)
        out = np.empty(4)
        quaternion_from_matrix(R, out)
        assert abs(abs(out @ q) - 1) < 1e-12  # same rotation
        if np.trace(R) > 1e-12:
            assert out[0] > 0
        else:
            assert out[1 + np.argmax(np.diag(R))] > 0
    # near the reference goal orientation (0, 1, 0, 0) the x component stays positive
    robot = approxik.iiwa14()
    # the reference joint start (tests/test_ik.py: Q_START)
    q_start = np.array([-2.508305, 0.597590, 1.281440, -0.836910, -0.641904, 2.020247, 1.544395])
    assert robot.forward(q_start)[4] > 0.99


def test_rotvec_half_turn_rule():
    out = np.empty(3)
    rotvec_from_matrix(np.diag([1.0, -1.0, -1.0]), out)
    np.testing.assert_allclose(out, [np.pi, 0, 0])
    rotvec_from_matrix(np.diag([-1.0, -1.0, 1.0]), out)
    np.testing.assert_allclose(out, [0, 0, np.pi])
    rotvec_from_matrix(np.eye(3), out)
    np.testing.assert_array_equal(out, 0)
    # the precise log map agrees with KDL's away from the thresholds and keeps tiny angles
    rng = np.random.default_rng(6)
    a, b = np.empty(3), np.empty(3)
    for _ in range(100):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = np.empty((3, 3))
        matrix_from_quaternion(q, R)
        rotvec_from_matrix(R, a)
        log_map(R, b)
        np.testing.assert_allclose(a, b, atol=1e-9)
    R = np.empty((3, 3))
    matrix_from_quaternion(np.array([np.cos(5e-8), np.sin(5e-8), 0, 0]), R)
    log_map(R, b)
    np.testing.assert_allclose(b, [1e-7, 0, 0], rtol=1e-6)
