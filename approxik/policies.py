"""The three policy spaces: a weight vector -> an executed joint trajectory, in the closed loop of the reference.

* ``joint``: a joint-space DMP (7 x 50 = 350 weights) commands joint angles directly.
* ``cartesian-approx``: a Cartesian DMP (6 x 50 = 300 weights) commands poses; the approximate IK
  (w_pos = 1.0, w_rot = 0.001 by default) turns each into joint angles, warm-started from the measured joints.
* ``cartesian-exact``: the same Cartesian DMP through the exact IK (eps 1e-5, 150 iterations); when the exact IK
  fails the command is dropped and the robot holds its previous joints.

Every step of an episode (101 for T = 1 s, dt = 0.01 s):

1. the measured state is fed to the DMP (joint angles, or the flange pose FK(q));
2. the DMP steps (the first step returns its input unchanged);
3. Cartesian spaces: q_cmd = IK(desired pose, warm start = measured joints);
4. the environment takes a finite command, clipped to the joint limits when the problem clips, and records q.

The whole episode runs in one compiled kernel.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from ._ik_kernels import _errors_of, lm_solve, nr_solve, pose_target
from ._kinematics import forward_jacobian, forward_pose
from ._lbfgsb import reference_ik, solver_workspace
from .dmp import position_step, quaternion_step

__all__ = ["SPACES", "EpisodeTrace", "run_joint_episode", "run_cartesian_episode", "run_cartesian_episode_python",
           "kernels_compiled"]

#: Names of the policy spaces, as used in the CLI, files and recordings.
SPACES = ("joint", "cartesian-approx", "cartesian-exact")

#: IK kinds of the compiled Cartesian episode.
IK_APPROX = 0  # approximate IK, Levenberg-Marquardt (approx_method="lm")
IK_EXACT = 1  # exact IK, KDL Newton-Raphson
IK_LBFGSB = 2  # approximate IK, the reference's L-BFGS-B (approx_method="lbfgsb")


@dataclass
class EpisodeTrace:
    """What one episode executed.

    Attributes
    ----------
    joints : array, shape (n_steps, n_joints)
        Executed (measured) joint angles [rad].
    poses : array, shape (n_steps, 7)
        Flange poses FK(joints) (x, y, z, qw, qx, qy, qz).
    desired : array, shape (n_steps, 7) or (n_steps, n_joints)
        The policy's commands before the IK: poses (Cartesian spaces) or joint angles (joint space).
    ik_position_error, ik_rotation_error : array, shape (n_steps,)
        Distance [m] / angle [rad] between the desired pose and the IK solution's pose (zeros for ``joint``).
    ik_failed : array of bool, shape (n_steps,)
        Steps whose command was dropped (exact IK failed; the robot held its joints).
    """

    joints: np.ndarray
    poses: np.ndarray
    desired: np.ndarray
    ik_position_error: np.ndarray
    ik_rotation_error: np.ndarray
    ik_failed: np.ndarray

    @classmethod
    def allocate(cls, n_steps, n_joints, desired_dim):
        """A trace of uninitialised arrays (IK errors zero, no failures) for an episode to fill in."""
        return cls(np.empty((n_steps, n_joints)), np.empty((n_steps, 7)), np.empty((n_steps, desired_dim)),
                   np.zeros(n_steps), np.zeros(n_steps), np.zeros(n_steps, dtype=bool))


@njit(cache=True)
def _env_apply(q, cmd, lower, upper, clip):
    for k in range(q.shape[0]):
        if not np.isfinite(cmd[k]):
            return  # the environment ignores non-finite commands
    for k in range(q.shape[0]):
        v = cmd[k]
        if clip:
            v = min(max(v, lower[k]), upper[k])
        q[k] = v


@njit(cache=True)
def joint_episode(W, q_start, goal, lower, upper, clip, activations, goal_basis, T, dt, n_steps,
                  fixed, axes, kinds, Q, P, D):
    """Joint-space episode; fills Q (n_steps, n) joints, P (n_steps, 7) poses, D (n_steps, n) commands."""
    n = q_start.shape[0]
    q = q_start.copy()
    y0 = q_start.copy()
    z = np.zeros(n)
    y = np.empty(n)
    f = np.empty(n)
    for t in range(n_steps):
        for k in range(n):
            y[k] = q[k]
        if t > 0:
            position_step(y, z, t, y0, goal, W, activations, goal_basis, T, dt, f)
        D[t] = y
        _env_apply(q, y, lower, upper, clip)
        Q[t] = q
        forward_pose(q, fixed, axes, kinds, P[t])


@njit(cache=True)
def cartesian_episode(W, x0, goal, q_init, lower, upper, clip, ik_kind, sw, tol_p, tol_r, max_iter, central, eps,
                      nr_max_iter, activations, goal_basis, T, dt, n_steps, fixed, axes, kinds,
                      Q, P, D, err_p, err_r, failed):
    """Cartesian episode through the approximate IK (``ik_kind`` IK_APPROX: LM, IK_LBFGSB: the reference's
    L-BFGS-B) or the exact IK (IK_EXACT); fills the output arrays."""
    n = q_init.shape[0]
    q = q_init.copy()
    z = np.zeros(3)
    eta = np.zeros(3)
    y = np.empty(3)
    f = np.empty(3)
    pose = np.empty(7)
    Wp = W[:3].copy()
    Wr = W[3:].copy()
    Rd = np.empty((3, 3))
    pd = np.empty(3)
    cmd = np.empty(n)
    R = np.empty((3, 3))
    p = np.empty(3)
    J = np.empty((6, n))
    lw = solver_workspace(n)
    forward_pose(q, fixed, axes, kinds, pose)
    for t in range(n_steps):
        des = D[t]
        for k in range(7):
            des[k] = pose[k]
        if t > 0:
            for k in range(3):
                y[k] = pose[k]
            position_step(y, z, t, x0[:3], goal[:3], Wp, activations, goal_basis, T, dt, f)
            quaternion_step(pose[3:], eta, activations[t - 1, 0], goal[3:], Wr, T, dt, des[3:])
            for k in range(3):
                des[k] = y[k]
        pose_target(des, Rd, pd)
        ok = True
        if ik_kind == IK_APPROX:
            for k in range(n):
                cmd[k] = min(max(q[k], lower[k]), upper[k])
            it, E, reached, err_p[t], err_r[t] = lm_solve(cmd, lower, upper, Rd, pd, sw, fixed, axes, kinds,
                                                          tol_p, tol_r, max_iter)
        elif ik_kind == IK_LBFGSB:
            reference_ik(q, lower, upper, Rd, pd, sw, fixed, axes, kinds, max_iter, central, cmd, lw)
            forward_jacobian(cmd, fixed, axes, kinds, R, p, J)
            err_p[t], err_r[t] = _errors_of(R, p, Rd, pd)
        else:
            for k in range(n):
                cmd[k] = q[k]
            it, ok = nr_solve(cmd, lower, upper, Rd, pd, fixed, axes, kinds, eps, nr_max_iter)
            forward_jacobian(cmd, fixed, axes, kinds, R, p, J)
            err_p[t], err_r[t] = _errors_of(R, p, Rd, pd)
        failed[t] = not ok
        if ok:
            _env_apply(q, cmd, lower, upper, clip)
            forward_pose(q, fixed, axes, kinds, pose)  # the measurement of the next step
        Q[t] = q
        for k in range(7):
            P[t, k] = pose[k]


def kernels_compiled():
    """Whether the episode kernels are in numba's on-disk cache (False before the first run: the first episodes
    then spend about a minute compiling)."""
    import os

    for kernel in (joint_episode, cartesian_episode):
        try:
            if not os.path.exists(kernel._cache._cache_file._index_path):
                return False
        except AttributeError:  # another numba version: assume nothing about its cache
            return True
    return True


def run_joint_episode(robot, constants, weights, q_start, goal, clip=True):
    """Execute a joint-space DMP episode.

    Parameters
    ----------
    robot : Robot
    constants : DMPConstants
    weights : array, shape (n_joints, n_features)
    q_start, goal : array, shape (n_joints,)
        Start (the robot's joints at reset) and goal joint angles [rad].
    clip : bool, optional (default: True)
        Clip commands to the joint limits.

    Returns
    -------
    EpisodeTrace
    """
    c = constants
    tr = EpisodeTrace.allocate(c.n_phases, robot.n_joints, robot.n_joints)
    joint_episode(weights, q_start, goal, robot.lower, robot.upper, clip, c.activations, c.goal_basis,
                  c.execution_time, c.dt, c.n_phases, robot._fixed, robot._axes, robot._axis_kind, tr.joints,
                  tr.poses, tr.desired)
    return tr


def run_cartesian_episode(robot, constants, weights, x0, goal, q_init, ik, clip=True):
    """Execute a Cartesian DMP episode through an IK.

    Parameters
    ----------
    robot : Robot
    constants : DMPConstants
    weights : array, shape (6, n_features)
    x0, goal : array, shape (7,)
        Start and goal poses of the DMP.
    q_init : array, shape (n_joints,)
        The robot's joints at reset [rad].
    ik : ApproximateIK or ExactIK
        The solver and its settings (``restarts`` and ``max_step`` are not used along the trajectory).
    clip : bool, optional (default: True)

    Returns
    -------
    EpisodeTrace
    """
    from .ik import ApproximateIK

    c = constants
    tr = EpisodeTrace.allocate(c.n_phases, robot.n_joints, 7)
    central = False
    if isinstance(ik, ApproximateIK):
        if ik.method == "scipy":
            raise ValueError("The compiled episode has no scipy IK; use run_cartesian_episode_python")
        kind = IK_APPROX if ik.method == "lm" else IK_LBFGSB
        sw, tol_p, tol_r, max_iter, eps, nr_iter = (ik._sw, ik.position_tolerance, ik.rotation_tolerance,
                                                    ik.max_iter, 1e-5, 1)
        central = ik.gradient == "central"
    else:
        kind, sw, tol_p, tol_r, max_iter, eps, nr_iter = IK_EXACT, np.ones(6), 1e-5, 1e-5, 1, ik.eps, ik.max_iter
    x0 = np.ascontiguousarray(x0, dtype=np.float64)
    goal = np.ascontiguousarray(goal, dtype=np.float64)
    cartesian_episode(weights, x0, goal, q_init, robot.lower, robot.upper, clip, kind, sw, tol_p, tol_r, max_iter,
                      central, eps, nr_iter, c.activations, c.goal_basis, c.execution_time, c.dt, c.n_phases, robot._fixed,
                      robot._axes, robot._axis_kind, tr.joints, tr.poses, tr.desired, tr.ik_position_error,
                      tr.ik_rotation_error, tr.ik_failed)
    return tr


def run_cartesian_episode_python(robot, constants, weights, x0, goal, q_init, ik, clip=True):
    """The same episode as :func:`run_cartesian_episode`, stepped from Python with :class:`CartesianDMP` and the
    solver's own ``solve`` (any method, e.g. ``"lbfgsb"``). Slow; the reference path for tests and baselines."""
    from .dmp import CartesianDMP

    c = constants
    dmp = CartesianDMP(c.execution_time, c.dt, c.n_features)
    dmp.set_weights(weights)
    dmp.configure(start=x0, goal=goal)
    tr = EpisodeTrace.allocate(c.n_phases, robot.n_joints, 7)
    q = np.array(q_init, dtype=np.float64)
    for t in range(c.n_phases):
        tr.desired[t] = dmp.step(robot.forward(q))
        res = ik.solve(tr.desired[t], q)
        tr.ik_position_error[t], tr.ik_rotation_error[t] = res.position_error, res.rotation_error
        if res.success or not hasattr(ik, "eps"):  # the approximate IK never fails
            q = np.clip(res.q, robot.lower, robot.upper) if clip else res.q
        else:
            tr.ik_failed[t] = True
        tr.joints[t] = q
        tr.poses[t] = robot.forward(q)
    return tr
