"""The kinematic environment shared by viapoint, obstacle and pendulum: the robot executes every accepted command
exactly (no dynamics), the episode runs in the compiled kernels of :mod:`approxik.policies` (or in
:mod:`approxik.oracle` for ``approx_method="oracle"``), and the reward is a function of the executed joints and
their flange poses. Rewards follow the reference code, which produced the published curves, where it differs from
the paper's formulas (see each problem's module).

``qd_t = (Q_t - Q_{t-1}) / dt`` and ``qdd_t = (qd_t - qd_{t-1}) / dt`` are backward differences whose first rows
are zero. All rewards use the FK of the executed (clipped) joints.
"""
import numpy as np

from .. import oracle, policies
from ._schema import Start, pose

#: Flange pointing down: 180 degrees about x.
ANGLE_X_180 = [0.0, 1.0, 0.0, 0.0]

#: Shared by viapoint and obstacle: the same robot task (flange pointing down, 0.4 m to the right in 1 s).
REACHING_FIELDS = {
    "start": pose([-0.2, -0.5, 0.8] + ANGLE_X_180, "start pose of the DMP (x, y, z, qw, qx, qy, qz) [m]"),
    "goal": pose([0.2, -0.5, 0.8] + ANGLE_X_180, "goal pose of the DMP [m]"),
}
REACHING_SIGMA = {"joint": 200.0, "cartesian-approx": 100.0, "cartesian-exact": 100.0}


def check_reaching(spec):
    """Cross-field checks of a pose-to-pose problem: non-zero quaternions."""
    for key in ("start", "goal"):
        if np.linalg.norm(spec[key][3:]) < 1e-12:
            raise ValueError(f"Expected a non-zero quaternion in {key}[3:]")


def start_from_poses(problem):
    """Start and goal are poses; the robot starts at the exact IK solution of the start pose from the middle of
    its joint ranges (q = 0 for the iiwa, as in the reference; the approximate IK's own solution in
    ``cartesian-approx``). The joint space moves between the exact IK solutions of start and goal. Returns a
    :class:`approxik.problems.Start`.
    """
    spec, robot = problem.spec, problem.robot
    zero = 0.5 * (robot.lower + robot.upper)  # all zeros for symmetric limits
    x0 = np.asarray(spec["start"], dtype=np.float64)
    goal = np.asarray(spec["goal"], dtype=np.float64)
    x0[3:] /= np.linalg.norm(x0[3:])
    goal[3:] /= np.linalg.norm(goal[3:])
    start = solve_with_restarts(problem.exact_ik, x0, zero)
    joint_goal = solve_with_restarts(problem.exact_ik, goal, start.q).q
    if problem.policy_space.ik == "approximate":
        q_init = problem.approx_ik.solve(x0, zero).q
    else:
        q_init = start.q
    return Start(q_init=robot.clip(q_init) if spec["clip"] else q_init, x0=x0, goal=goal, joint_start=start.q,
                 joint_goal=joint_goal)


def solve_with_restarts(ik, pose, seed, n_restarts=20):
    """``ik.solve(pose, seed)``; when that fails, solves from up to ``n_restarts`` fixed pseudo-random seeds in the
    middle half of the joint ranges and returns the first success (else the closest result). Newton's method from
    one seed misses reachable poses of some arms (e.g. the xArm 6 from the middle of its ranges); the seeds are
    fixed, so a problem's start is the same in every process.
    """
    best = ik.solve(pose, seed)
    if best.success:
        return best
    robot = ik.robot
    mid, half = 0.5 * (robot.lower + robot.upper), 0.5 * (robot.upper - robot.lower)
    rng = np.random.RandomState(0)
    for _ in range(n_restarts):
        r = ik.solve(pose, rng.uniform(mid - 0.5 * half, mid + 0.5 * half))
        if r.success:
            return r
        if r.position_error + r.rotation_error < best.position_error + best.rotation_error:
            best = r
    return best


def start_from_joints(problem):
    """The robot starts at ``start_joints`` and the joint space moves to ``goal_joints``; the Cartesian DMP moves
    between their flange poses. Returns a :class:`approxik.problems.Start`.
    """
    spec, robot = problem.spec, problem.robot
    q0 = np.asarray(spec["start_joints"], dtype=np.float64)
    qg = np.asarray(spec["goal_joints"], dtype=np.float64)
    return Start(q_init=robot.clip(q0) if spec["clip"] else q0, x0=robot.forward(q0), goal=robot.forward(qg),
                 joint_start=q0, joint_goal=qg)


def execute(problem, weights):
    """One kinematic episode of ``problem`` with flat ``weights``: an :class:`approxik.policies.EpisodeTrace`."""
    nf = problem.constants.n_features
    clip = problem.spec["clip"]
    W = weights.reshape(-1, nf)
    start = problem.start
    if problem.policy_space.dmp == "joint":
        return policies.run_joint_episode(problem.robot, problem.constants, W, start.joint_start, start.joint_goal,
                                          clip)
    oracle_ik = problem.policy_space.ik == "approximate" and problem.spec["approx_method"] == "oracle"
    run = oracle.run_cartesian_episode if oracle_ik else policies.run_cartesian_episode
    return run(problem.robot, problem.constants, W, start.x0, start.goal, start.q_init, problem.ik, clip)


def kinematic_rollout(reward, info=None):
    """The ``rollout`` of a kinematic problem whose return is ``reward(spec, joints, poses)`` and whose extras are
    ``info(spec, poses)`` (a dict).
    """
    def rollout(problem, weights):
        trace = execute(problem, weights)
        extras = {} if info is None else info(problem.spec, trace.poses)
        return trace, reward(problem.spec, trace.joints, trace.poses), extras
    return rollout


def rescale_reaching(spec, move, scale):
    """The start and goal poses of a reaching task on another robot: positions moved, orientations kept."""
    return {key: move(np.asarray(spec[key][:3]))[0].tolist() + list(spec[key][3:]) for key in ("start", "goal")}


def scene_item(kind, name, **data):
    """One thing a recording draws, as plain data.

    ``kind`` is "points" (``positions`` (m, 3), ``radius``, ``color``, optional ``labels``), "spheres"
    (``centers``, ``radius``, ``color``), "boxes" (``centers``, ``half_sizes``, ``color``) or "cylinders"
    (``centers``, ``lengths``, ``radii``, optional ``quaternions`` (qw, qx, qy, qz), ``color``); lengths in
    metres, colours RGB(A) 0-255; in a final scene (:attr:`ProblemDefinition.final_scene`) a ``color`` of None is
    the recording's colour of the episode's policy space.
    """
    return {"kind": kind, "name": name, **data}


def joint_velocity_penalties(Q, dt):
    """Per-step Euclidean norms of the backward-difference joint velocities and accelerations.

    Returns
    -------
    vel, acc : array, shape (n_steps,)
        |qd_t| [rad/s] and |qdd_t| [rad/s^2], first rows zero.
    """
    qd = np.zeros_like(Q)
    qd[1:] = np.diff(Q, axis=0) / dt
    qdd = np.zeros_like(Q)
    qdd[1:] = np.diff(qd, axis=0) / dt
    return np.linalg.norm(qd, axis=1), np.linalg.norm(qdd, axis=1)
