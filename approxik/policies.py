"""The three policy spaces: a weight vector -> an executed joint trajectory, in the closed loop of the reference.

* ``joint``: a joint-space DMP (7 x 50 = 350 weights) commands joint angles directly.
* ``cartesian-approx``: a Cartesian DMP (6 x 50 = 300 weights) commands poses; the approximate IK
  (w_pos = 1.0, w_rot = 0.001 by default) turns each into joint angles, warm-started from the measured joints.
* ``cartesian-exact``: the same Cartesian DMP through the exact IK (eps 1e-5, 150 iterations).

Every step of an episode (101 for T = 1 s, dt = 0.01 s) is the same closed loop, here and in every environment
(the kinematic episodes below, the PyBullet episode of :mod:`approxik.problems.pouring`, the IK comparison of
:mod:`approxik.analysis`, the NumPy oracle of :mod:`approxik.oracle`):

1. the measured state is fed to the DMP (joint angles, or the flange pose FK(q));
2. the DMP steps (the first step returns its input unchanged);
3. Cartesian spaces: q_cmd = IK(desired pose, warm start = measured joints);
4. :func:`apply_command`: the command is accepted when the solver accepts its result (the solver declares its
   rule: the approximate IK always returns its closest pose, the exact IK only a reached target, see
   ``accepts`` of :class:`approxik.ik.ApproximateIK` and :class:`approxik.ik.ExactIK`) and every entry is
   finite; an accepted command is clipped to the joint limits when the problem clips (``spec["clip"]``);
   otherwise the previous command stands: the robot holds.

The kinematic environment executes a command exactly, so there the measured joints are the last accepted
command. Each kinematic episode runs in one compiled kernel.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from ._dmp_kernels import position_step, quaternion_step
from ._ik_kernels import IK_LBFGSB, IK_LM, lm_solve, nr_solve, pose_errors, pose_target
from ._kinematics import clamp, forward_pose
from ._lbfgsb import reference_ik, solver_workspace

if TYPE_CHECKING:  # annotations only: ik imports this module's neighbours
    from .dmp import DMPConstants
    from .ik import IKSolver
    from .robot import Robot

__all__ = [
    "SPACES",
    "EpisodeTrace",
    "PolicySpace",
    "apply_command",
    "kernels_compiled",
    "policy_space",
    "run_cartesian_episode",
    "run_joint_episode",
]


@dataclass(frozen=True)
class PolicySpace:
    """What a policy space is: which DMP produces the commands and which IK (if any) turns them into joints.

    Attributes
    ----------
    name : str
        As used in the CLI, files and recordings.
    dmp : {"joint", "cartesian"}
        A joint-space DMP (one dimension per joint) or a Cartesian DMP (3 position + 3 rotation dimensions).
    ik : {None, "approximate", "exact"}
        The IK between the Cartesian DMP and the robot.
    """

    name: str
    dmp: str
    ik: str | None

    def n_dims(self, n_joints):
        """Dimensions of the DMP (n_joints for the joint space, 6 for the Cartesian spaces)."""
        return n_joints if self.dmp == "joint" else 6

    def n_weights(self, n_joints, n_features):
        """Length of the weight vector: n_dims * n_features."""
        return self.n_dims(n_joints) * n_features


_SPACES = {s.name: s for s in (PolicySpace("joint", "joint", None),
                               PolicySpace("cartesian-approx", "cartesian", "approximate"),
                               PolicySpace("cartesian-exact", "cartesian", "exact"))}
#: Names of the policy spaces.
SPACES = tuple(_SPACES)


def policy_space(name: str) -> PolicySpace:
    """The :class:`PolicySpace` called ``name``; ValueError naming the known ones otherwise."""
    try:
        return _SPACES[name]
    except (KeyError, TypeError):
        raise ValueError(f"Unknown policy space {name!r}; expected one of {', '.join(SPACES)}") from None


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
        Steps whose command was dropped (:func:`apply_command` refused it; the robot held).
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

    def arrays(self) -> tuple:
        """The arrays as the tuple the compiled episodes fill: (joints, poses, desired, ik_position_error,
        ik_rotation_error, ik_failed).
        """
        return (self.joints, self.poses, self.desired, self.ik_position_error, self.ik_rotation_error,
                self.ik_failed)


@njit(cache=True)
def apply_command(candidate, accepted, lower, upper, clip, command):
    """The closed loop's command rule (step 4 of the module docstring); ``command`` is updated in place.

    Parameters
    ----------
    candidate : array, shape (n_joints,)
        The policy's joint command (joint space) or the IK's solution [rad].
    accepted : bool
        The solver's verdict on its result (always True for the joint space and the approximate IK).
    lower, upper : array, shape (n_joints,)
        Joint limits [rad].
    clip : bool
        Clip an accepted command into the limits.
    command : array, shape (n_joints,)
        The command in force; replaced by the candidate when it is taken.

    Returns
    -------
    taken : bool
        False when the candidate was refused (not accepted or not finite) and the previous command stands.
    """
    if not accepted:
        return False
    for k in range(candidate.shape[0]):
        if not np.isfinite(candidate[k]):
            return False
    if clip:
        clamp(candidate, lower, upper, command)
    else:
        command[:] = candidate
    return True


@njit(cache=True)
def joint_episode(W, q_start, goal, chain, lower, upper, clip, tables, trace):
    """Joint-space episode (weights ``W`` (n, n_features)); fills the ``trace`` arrays (joints, poses, commands)."""
    Q, P, D, _, _, failed = trace
    activations, goal_basis, T, dt, n_steps = tables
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
        failed[t] = not apply_command(y, True, lower, upper, clip, q)
        Q[t] = q
        forward_pose(q, chain, P[t])


@njit(cache=True)
def cartesian_episode(W, x0, goal, q_init, chain, lower, upper, clip, solver, tables, trace):
    """Cartesian episode (weights ``W`` (6, n_features)) through the IK described by ``solver`` (an
    :class:`approxik.ik.EpisodeSolver`: method, acceptance rule, settings); fills the ``trace`` arrays.
    """
    Q, P, D, err_p, err_r, failed = trace
    activations, goal_basis, T, dt, n_steps = tables
    kind, accept_unreached, lm, lb, nr = solver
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
    lw = solver_workspace(n)
    forward_pose(q, chain, pose)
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
        if kind == IK_LM:
            clamp(q, lower, upper, cmd)
            it, E, reached, err_p[t], err_r[t] = lm_solve(cmd, lower, upper, Rd, pd, chain, lm)
        elif kind == IK_LBFGSB:  # the reference's solver reports no "reached": it serves accept_unreached solvers
            reference_ik(q, lower, upper, Rd, pd, chain, lb, cmd, lw)
            err_p[t], err_r[t] = pose_errors(cmd, Rd, pd, chain)
            reached = True
        else:
            cmd[:] = q
            it, reached = nr_solve(cmd, lower, upper, Rd, pd, chain, nr)
            err_p[t], err_r[t] = pose_errors(cmd, Rd, pd, chain)
        # the solver's acceptance rule (IKSolver.accept_unreached): a refused command leaves the previous one
        if apply_command(cmd, reached or accept_unreached, lower, upper, clip, q):
            forward_pose(q, chain, pose)  # the measurement of the next step
        else:
            failed[t] = True
        Q[t] = q
        for k in range(7):
            P[t, k] = pose[k]


def kernels_compiled() -> bool:
    """Whether the episode kernels are in numba's on-disk cache (False before the first run: the first episodes
    then spend about a minute compiling).
    """
    for kernel in (joint_episode, cartesian_episode):
        try:
            if not os.path.exists(kernel._cache._cache_file._index_path):  # type: ignore[union-attr]
                return False
        except AttributeError:  # another numba version: assume nothing about its cache
            return True
    return True


def run_joint_episode(robot: Robot, constants: DMPConstants, weights: np.ndarray, q_start: np.ndarray,
                      goal: np.ndarray, clip: bool = True) -> EpisodeTrace:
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
    tr = EpisodeTrace.allocate(constants.n_phases, robot.n_joints, robot.n_joints)
    joint_episode(weights, q_start, goal, robot.chain, robot.lower, robot.upper, clip, constants.tables,
                  tr.arrays())
    return tr


def run_cartesian_episode(robot: Robot, constants: DMPConstants, weights: np.ndarray, x0: np.ndarray,
                          goal: np.ndarray, q_init: np.ndarray, ik: IKSolver,
                          clip: bool = True) -> EpisodeTrace:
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
    ik : approxik.ik.IKSolver (ApproximateIK or ExactIK)
        The solver; its :meth:`episode_solver` gives the compiled loop its method and settings (``restarts`` and
        ``max_step`` are not used along the trajectory).
    clip : bool, optional (default: True)

    Returns
    -------
    EpisodeTrace
    """
    tr = EpisodeTrace.allocate(constants.n_phases, robot.n_joints, 7)
    x0 = np.ascontiguousarray(x0, dtype=np.float64)
    goal = np.ascontiguousarray(goal, dtype=np.float64)
    cartesian_episode(weights, x0, goal, q_init, robot.chain, robot.lower, robot.upper, clip, ik.episode_solver(),
                      constants.tables, tr.arrays())
    return tr
