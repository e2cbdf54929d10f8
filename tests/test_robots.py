"""Robots in problem specs: the shipped arms, a URDF carried as text, tools and limits, and the paper's tasks moved
to another arm's reach."""
import hashlib
import json

import numpy as np
import pinocchio as pin
import pytest

import approxik
from approxik.problems import check_problem, default_spec, for_robot, make_problem, problem_from_spec, spec_n_weights
from approxik.robot import ROBOTS, Robot, check_robot_section, robot_from_section, shipped_robot, urdf_section
from approxik.rotations import matrix_from_quaternion


def _pin_tip(robot, q):
    model, data, fb, ft = robot.pinocchio_model()
    full = np.zeros(model.nq)
    full[[model.joints[model.getJointId(n)].idx_q for n in robot.joint_names]] = q
    pin.framesForwardKinematics(model, data, full)
    return data.oMf[fb].inverse() * data.oMf[ft]


@pytest.mark.parametrize("name, n_joints", [("iiwa14", 7), ("panda", 7), ("xarm6", 6)])
def test_shipped_robots_match_pinocchio(name, n_joints):
    robot = shipped_robot(name)
    assert robot.n_joints == n_joints
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.uniform(robot.lower, robot.upper)
        M = _pin_tip(robot, q)
        T = robot.forward_transform(q)
        np.testing.assert_allclose(T[:3, :3], M.rotation, atol=1e-12)
        np.testing.assert_allclose(T[:3, 3], M.translation, atol=1e-12)


def test_the_default_robot_is_the_iiwa_and_the_same_object():
    assert default_spec("viapoint", "joint")["robot"] == "iiwa14"
    assert robot_from_section("iiwa14") is approxik.iiwa14()
    assert make_problem("viapoint", "joint").robot is approxik.iiwa14()
    assert check_robot_section({"name": "iiwa14"}) == "iiwa14"  # one normal form


def test_a_urdf_section_builds_the_same_chain_as_the_file():
    path, base, tip = ROBOTS["panda"]()
    section = urdf_section(path, base, tip)
    with open(path, encoding="utf-8") as f:
        assert section["sha256"] == hashlib.sha256(f.read().encode()).hexdigest()
    assert section["file"] == "panda.urdf"
    json.dumps(section)  # plain data
    a, b = robot_from_section(section), shipped_robot("panda")
    q = np.random.default_rng(1).uniform(a.lower, a.upper)
    np.testing.assert_array_equal(a.forward(q), b.forward(q))
    assert a.urdf_text is not None and a.urdf_path == "panda.urdf"


def test_tool_and_limits_of_a_section():
    q = np.linspace(-0.5, 0.5, 7)
    plain = shipped_robot("panda")
    tool = [0.0, 0.0, 0.105, np.cos(np.pi / 8), 0.0, 0.0, -np.sin(np.pi / 8)]  # the grasp point: 10.5 cm, -45 deg
    tooled = robot_from_section({"name": "panda", "tool": tool, "upper": (0.9 * plain.upper).tolist()})
    T0, T1 = plain.forward_transform(q), tooled.forward_transform(q)
    R = np.empty((3, 3))
    matrix_from_quaternion(np.array(tool[3:]), R)
    np.testing.assert_allclose(T1[:3, 3], T0[:3, 3] + T0[:3, :3] @ tool[:3], atol=1e-12)
    np.testing.assert_allclose(T1[:3, :3], T0[:3, :3] @ R, atol=1e-12)
    np.testing.assert_allclose(tooled.upper, 0.9 * plain.upper)
    # the same frame as the URDF's own grasp target (panda_link8 -> panda_hand -> panda_grasptarget)
    grasp = Robot.from_urdf(ROBOTS["panda"]()[0], "panda_link0", "panda_grasptarget")
    np.testing.assert_allclose(grasp.forward_transform(q), T1, atol=1e-12)


@pytest.mark.parametrize("section, match", [
    ("ur5", "Unknown robot 'ur5'; shipped robots are iiwa14, panda, xarm6"),
    (42, "Expected robot as the name of a shipped robot"),
    ({"name": "panda", "urdf": "<robot/>"}, "not both or neither"),
    ({"name": "panda", "colour": "red"}, r"Unknown robot key\(s\) \['colour'\]"),
    ({"urdf": "<robot name='x'/>", "sha256": "00", "base_link": "a", "tip_link": "b"}, "does not match the URDF"),
    ({"name": "panda", "tool": [0, 0, 0, 0, 0, 0, 0]}, "non-zero quaternion"),
    ({"name": "panda", "tool": [0, 0, 0]}, "robot.tool as 7 finite numbers"),
    ({"name": "panda", "lower": [float("nan")] * 7}, "robot.lower as 1 to 32 finite numbers"),
    ({"name": "panda", "sha256": "x"}, "only with a URDF text"),
])
def test_bad_sections_are_refused_by_name(section, match):
    with pytest.raises(ValueError, match=match):
        check_robot_section(section)


def test_a_urdf_that_lacks_the_link_names_file_and_link():
    path, base, _ = ROBOTS["panda"]()
    section = urdf_section(path, base, "panda_link8")
    section["tip_link"] = "panda_flange"
    with pytest.raises(ValueError, match=r"tip_link 'panda_flange' is not a link of panda.urdf"):
        problem_from_spec({**default_spec("viapoint", "joint"), "robot": section})
    text = "<robot name='x'><link name='a'>"
    bad = {"urdf": text, "sha256": hashlib.sha256(text.encode()).hexdigest(), "file": "mine.urdf",
           "base_link": "a", "tip_link": "a"}
    with pytest.raises(ValueError, match="Could not parse URDF mine.urdf"):
        robot_from_section(bad)


@pytest.mark.parametrize("robot", ["panda", "xarm6"])
@pytest.mark.parametrize("space", approxik.SPACES)
def test_kinematic_problems_run_on_other_arms(robot, space):
    n = shipped_robot(robot).n_joints
    for name in ("viapoint", "obstacle"):
        p = make_problem(name, space, **for_robot(name, robot))
        assert p.robot.n_joints == n
        assert p.n_weights == spec_n_weights(p.spec) == (n if space == "joint" else 6) * 50
        start = p.start
        # the moved task's start and goal are reachable: the exact IK solved both
        np.testing.assert_allclose(p.robot.forward(start.joint_start)[:3], start.x0[:3], atol=1e-4)
        np.testing.assert_allclose(p.robot.forward(start.joint_goal)[:3], start.goal[:3], atol=1e-4)
        r = p.rollout(p.initial_weights)
        assert r.joints.shape == (101, n) and np.isfinite(r.reward)
        assert problem_from_spec(json.dumps(p.spec)).evaluate(p.initial_weights) == r.reward


def test_for_robot_moves_positions_about_the_shoulder_by_the_reach_ratio():
    iiwa = for_robot("viapoint", "iiwa14")
    spec = default_spec("viapoint", "joint")
    np.testing.assert_allclose(iiwa["viapoints"], spec["viapoints"], atol=1e-15)  # scale 1 about its own shoulder
    panda = for_robot("obstacle", "panda")
    d = default_spec("obstacle", "joint")
    shoulder_iiwa, shoulder_panda = np.array([0, 0, 0.36]), np.array([0, 0, 0.333])
    s = panda["obstacle_dist"] / d["obstacle_dist"]
    assert 0.9 < s < 1.0  # the Panda reaches about 5 % less far than the iiwa from its shoulder
    np.testing.assert_allclose(panda["obstacles"], shoulder_panda + s * (np.array(d["obstacles"]) - shoulder_iiwa),
                               atol=1e-12)
    assert panda["goal"][3:] == d["goal"][3:] and panda["robot"] == "panda"
    with pytest.raises(ValueError, match="does not define how its task moves"):
        for_robot("pendulum", "panda")


def test_per_joint_settings_follow_the_robot():
    with pytest.raises(ValueError, match="Expected start_joints with 6 values"):
        check_problem("pendulum", "joint", robot="xarm6")
    spec = check_problem("pendulum", "joint", robot="xarm6", start_joints=[0.0] * 6,
                         goal_joints=[0.3, 0.5, -1.0, 0.0, 0.5, 0.0])
    assert spec_n_weights(spec) == 300
    with pytest.raises(ValueError, match="robot 'iiwa14' for pouring"):
        check_problem("pouring", "joint", robot="panda")


def test_a_spec_without_a_robot_is_the_iiwas():
    spec = default_spec("obstacle", "cartesian-exact")
    del spec["robot"]
    assert problem_from_spec(spec).robot is approxik.iiwa14()
    assert spec_n_weights(spec) == 300


@pytest.mark.parametrize("as_text", [False, True])
def test_an_experiment_on_another_arm_records_that_arm(tmp_path, as_text):
    from rerun.chunk import RrdReader

    from coordinator.experiment import ExperimentConfig
    from coordinator.service import Coordinator

    robot = urdf_section(*ROBOTS["xarm6"]()) if as_text else "xarm6"
    cfg = ExperimentConfig(problem="obstacle", spaces=["joint", "cartesian-exact"], runs=1, episodes=8, popsize=4,
                           overrides=for_robot("obstacle", robot))
    out = tmp_path / "out"
    coord = Coordinator(cfg, str(out), progress=False, record=True)
    coord.finish(coord.run_in_process())
    assert {p.robot.n_joints for p in coord.experiment.problems.values()} == {6}
    entities = {ch.entity_path for ch in RrdReader(str(out / "recording.rrd")).stream().collect().stream()}
    # the xArm's own links (not the iiwa's) are drawn, and moved along the best episodes
    assert any(e.startswith("/robot-joint/") and "link6" in e for e in entities), sorted(entities)[:20]
    assert not any("lbr_iiwa" in e for e in entities)
    assert "/robot-cartesian-exact/joint_transforms" in entities

    from approxik.analysis import _differences, load, report_table

    summary, cols = load(str(out))
    assert report_table(summary, cols).startswith("**obstacle on xarm6")
    shown = _differences([summary["options"], dict(summary["options"], overrides={})])
    assert len(shown[0]) < 400 and ("sha256" in shown[0]) == as_text  # a URDF by its file and digest, not its text


def test_a_urdf_spec_travels_in_a_lease():
    import protocol

    section = urdf_section(*ROBOTS["xarm6"]())
    spec = check_problem("viapoint", "cartesian-exact", **for_robot("viapoint", section))
    tasks = [protocol.Task("e", "cartesian-exact", 0, 0, i, 0, spec, "k", np.zeros(300)) for i in range(3)]
    lease = protocol.decode(protocol.encode(protocol.Lease(1, 30.0, tasks, protocol.new_token())))
    assert [t.spec for t in lease.tasks] == [spec] * 3  # the URDF text once in the lease, bit for bit
    assert problem_from_spec(lease.tasks[0].spec).robot.n_joints == 6
    # a spec whose text does not match its digest is refused before anything runs
    forged = dict(spec, robot=dict(section, urdf=section["urdf"].replace("link6", "link7")))
    _, bad = protocol.decode_lease_tolerant(protocol.encode(protocol.Lease(
        1, 30.0, [protocol.Task("e", "cartesian-exact", 0, 0, 0, 0, forged, "k", np.zeros(300))],
        protocol.new_token())))
    assert "robot.sha256 does not match the URDF text" in str(bad[0]) and not bad[0].unsupported


_FOUR_JOINTS = """<robot name="planar"><link name="base"/><link name="l1"/><link name="l2"/><link name="l3"/>
  <link name="tip"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0 0 0.3"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="j3" type="revolute"><parent link="l2"/><child link="l3"/><origin xyz="0 0 0.45"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="j4" type="revolute"><parent link="l3"/><child link="tip"/><origin xyz="0 0 0.45"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint></robot>"""


def _four_joint_episode(space, method, **overrides):
    """An episode of the viapoint problem on the 4-joint arm: (problem, rollout)."""
    section = {"urdf": _FOUR_JOINTS, "sha256": hashlib.sha256(_FOUR_JOINTS.encode()).hexdigest(),
               "file": "planar.urdf", "base_link": "base", "tip_link": "tip"}
    p = make_problem("viapoint", space, approx_method=method, **for_robot("viapoint", section), **overrides)
    assert p.robot.n_joints == 4 and p.n_weights == (200 if space == "joint" else 300)
    r = p.rollout(p.initial_weights + np.linspace(-50, 50, p.n_weights))
    assert np.all(np.isfinite(r.joints)) and np.isfinite(r.reward)
    return p, r


@pytest.mark.kernels  # also without the JIT (make test-nojit), where an index past an array's end raises
@pytest.mark.parametrize("space, method", [("joint", "lbfgsb"), ("cartesian-approx", "lbfgsb"),
                                           ("cartesian-approx", "lm"), ("cartesian-exact", "lbfgsb")])
def test_an_arm_with_fewer_joints_than_pose_dimensions_runs_every_kernel(space, method):
    # 4 joints cannot follow a 6-D pose: the exact IK's pseudo-inverse takes the SVD (J J^T is singular), the
    # approximate IK returns the closest pose; one episode per compiled path (21 steps instead of 101: the same
    # code, a fifth of the time as plain Python)
    _, r = _four_joint_episode(space, method, dt=0.05)
    assert r.joints.shape == (21, 4)


def test_the_ik_method_of_an_arm_with_fewer_joints_changes_only_cartesian_approx():
    rewards = {}
    for method in ("lbfgsb", "lm", "oracle"):
        for space in approxik.SPACES:
            _, r = _four_joint_episode(space, method)
            assert r.joints.shape == (101, 4)
            rewards[method, space] = r.reward
    # the IK method changes nothing outside cartesian-approx, and there only a little
    for space in ("joint", "cartesian-exact"):
        assert rewards["lbfgsb", space] == rewards["lm", space] == rewards["oracle", space]
    assert rewards["lm", "cartesian-approx"] == pytest.approx(rewards["oracle", "cartesian-approx"], rel=0.05)
