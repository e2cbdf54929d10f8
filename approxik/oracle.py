"""An independent implementation of the kinematic episodes in NumPy, pinocchio and scipy: the oracle of the compiled
kernels, and the ``approx_method="oracle"`` path of the kinematic problems.

Nothing here calls the compiled kernels of :mod:`approxik._kinematics`, :mod:`approxik._ik_kernels`,
:mod:`approxik._lbfgsb` or :mod:`approxik._dmp_kernels`:

* forward kinematics and the geometric Jacobian come from pinocchio;
* the DMPs step by the equations of :mod:`approxik.dmp` written in NumPy (they share only the pre-computed phase
  tables of :class:`approxik.dmp.DMPConstants`);
* the approximate IK minimises the weighted pose distance with scipy's L-BFGS-B, the exact IK is a
  Newton-Raphson iteration with NumPy's SVD.

The episodes follow the closed loop of :mod:`approxik.policies` and use its command rule
(:func:`approxik.policies.apply_command`) and the solvers' acceptance rules, which define a policy space. Slow
(tens of milliseconds per episode); meant for tests, baselines and the scipy IK.
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin

from .dmp import ALPHA, BETA
from .ik import IKResult, ScipyLBFGSB
from .policies import EpisodeTrace, apply_command

__all__ = [
    "PinocchioChain",
    "position_dmp_step",
    "quaternion_dmp_step",
    "run_cartesian_episode",
    "run_joint_episode",
    "solve_approximate",
    "solve_exact",
]

_SUB_STEPS = 4


class PinocchioChain:
    """Forward kinematics of a :class:`approxik.robot.Robot`'s chain by pinocchio.

    The URDF's model must have exactly the chain's joints (true for the shipped iiwa 14).
    """

    def __init__(self, robot):
        self.robot = robot
        self.model, self.data, self.base, self.tip = robot.pinocchio_model()
        if self.model.nq != robot.n_joints:
            raise ValueError(f"Expected a URDF whose model has the chain's {robot.n_joints} joints, got "
                             f"nq = {self.model.nq}")

    def frame(self, q):
        """Rotation (3, 3) and position (3,) [m] of the tip in the base frame."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=np.float64))
        rel = self.data.oMf[self.base].inverse() * self.data.oMf[self.tip]
        return rel.rotation.copy(), rel.translation.copy()

    def pose(self, q):
        """Tip pose (x, y, z, qw, qx, qy, qz) with the sign convention of
        :func:`approxik.rotations.quaternion_from_matrix`: w > 0 when the trace of R is positive, otherwise the
        component of the largest diagonal entry.
        """
        R, p = self.frame(q)
        x, y, z, w = pin.Quaternion(R).coeffs()
        quat = np.array([w, x, y, z])
        lead = 0 if np.trace(R) > 1e-12 else 1 + int(np.argmax(np.diag(R)))
        return np.r_[p, quat if quat[lead] >= 0 else -quat]

    def jacobian(self, q):
        """Geometric Jacobian (6, n) of the tip in base axes: linear velocity rows, then angular velocity."""
        q = np.asarray(q, dtype=np.float64)
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        J = pin.getFrameJacobian(self.model, self.data, self.tip, pin.LOCAL_WORLD_ALIGNED)
        Rb = self.data.oMf[self.base].rotation
        return np.vstack([Rb.T @ J[:3], Rb.T @ J[3:]])


def _qmul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _qlog(q):
    """Log of a unit quaternion: acos(w) * v / |v| (3,)."""
    v = q[1:]
    nv = np.linalg.norm(v)
    if nv < 1e-12:
        return np.zeros(3)
    return np.arccos(np.clip(q[0], -1.0, 1.0)) * v / nv


def _qexp(v):
    """Exp of a pure quaternion (0, v): (cos|v|, sin|v| v / |v|)."""
    nv = np.linalg.norm(v)
    if nv < 1e-12:
        return np.r_[1.0, v]
    return np.r_[np.cos(nv), np.sin(nv) * v / nv]


def position_dmp_step(y, z, k, y0, g, W, constants):
    """Step ``k`` (1-based) of a position DMP from the measured ``y``: returns the new (y, z).

    Four explicit-Euler sub-steps of dt / 4 of ``zd = [alpha (beta (g_t - y) + T gd_t - z) + T^2 gdd_t + f] / T``,
    ``y <- y + z_old / T * h`` (see :mod:`approxik.dmp`). ``W`` (n_dims, n_features).
    """
    c = constants
    T, h = c.execution_time, c.dt / _SUB_STEPS
    y, z = np.array(y, dtype=np.float64), np.array(z, dtype=np.float64)
    a = g - y0
    for j in range(_SUB_STEPS):
        b0, b1, b2 = c.goal_basis[k - 1, j]
        f = W @ c.activations[k - 1, j]
        zd = (ALPHA * (BETA * (y0 + a * b0 - y) + T * a * b1 - z) + T * T * a * b2 + f) / T
        y = y + z / T * h
        z = z + zd * h
    return y, z


def quaternion_dmp_step(q, eta, k, q_goal, W, constants):
    """Step ``k`` of a quaternion DMP from the measured unit quaternion ``q``: returns the new (q, eta).

    ``q`` is flipped into the goal's hemisphere; ``q <- exp(dt / 2 * eta / T) * q``,
    ``eta <- eta + dt * [alpha (beta * 2 log(q_g * conj(q)) - eta) + f] / T``. ``W`` (3, n_features).
    """
    c = constants
    T, dt = c.execution_time, c.dt
    q = np.asarray(q, dtype=np.float64)
    if q @ q_goal < 0.0:
        q = -q
    err = 2.0 * _qlog(_qmul(q_goal, q * np.array([1.0, -1.0, -1.0, -1.0])))
    f = W @ c.activations[k - 1, 0]
    q_new = _qmul(_qexp(dt / 2.0 * eta / T), q)
    return q_new, eta + dt * (ALPHA * (BETA * err - eta) + f) / T


def _rotation_error(Rd, R):
    """Rotation vector of Rd^T R (target axes) [rad]."""
    return pin.log3(Rd.T @ R)


def solve_approximate(chain, pose, q_seed, weights, max_iter=100, gradient_tolerance=1e-4,
                      function_tolerance=1e-8):
    """Minimise ``d(q) = sum_k weights[k] e_k^2`` (e: position error, rotation vector of R_des^T R) within the
    joint limits with scipy's L-BFGS-B from the clipped seed.

    Parameters
    ----------
    chain : PinocchioChain
    pose : array, shape (7,)
        Target (x, y, z, qw, qx, qy, qz).
    q_seed : array, shape (n_joints,)
    weights : array, shape (6,)
        Per-axis weights (position x, y, z; rotation about the target's x, y, z).

    Returns
    -------
    q : array, shape (n_joints,)
    """
    robot = chain.robot
    Rd = pin.Quaternion(pose[3], pose[4], pose[5], pose[6]).normalized().toRotationMatrix()
    pd = np.asarray(pose[:3], dtype=np.float64)

    def distance(q):
        R, p = chain.frame(q)
        r = _rotation_error(Rd, R)
        e = np.r_[p - pd, r]
        J = chain.jacobian(q)
        # d r / d q = Jlog3(Rd^T R) R^T J_w (a world angular velocity w turns Rd^T R by R^T w in its own axes)
        de = np.vstack([J[:3], pin.Jlog3(Rd.T @ R) @ R.T @ J[3:]])
        return float(weights @ e**2), 2.0 * de.T @ (weights * e)

    from scipy.optimize import minimize  # here, not at the top: it takes half a second to import

    res = minimize(distance, robot.clip(q_seed), jac=True, method="L-BFGS-B",
                   bounds=list(zip(robot.lower, robot.upper)),
                   options={"maxcor": 10, "maxiter": 10 * max_iter, "gtol": gradient_tolerance,
                            "ftol": function_tolerance})
    return robot.clip(res.x)


def solve_exact(chain, pose, q_seed, eps=1e-5, max_iter=150):
    """Newton-Raphson on KDL's twist error (p_des - p, R log(R^T R_des)) with a truncated-SVD pseudo-inverse
    (singular values below ``eps`` dropped) and the joints clamped after every step.

    Returns
    -------
    (q, success) : (array, bool)
        Success when every twist component is below ``eps``.
    """
    robot = chain.robot
    Rd = pin.Quaternion(pose[3], pose[4], pose[5], pose[6]).normalized().toRotationMatrix()
    pd = np.asarray(pose[:3], dtype=np.float64)
    q = np.array(q_seed, dtype=np.float64)
    for _ in range(max_iter):
        R, p = chain.frame(q)
        twist = np.r_[pd - p, R @ pin.log3(R.T @ Rd)]
        if np.all(np.abs(twist) < eps):
            return q, True
        U, s, Vt = np.linalg.svd(chain.jacobian(q), full_matrices=False)
        keep = s >= eps
        q = robot.clip(q + Vt[keep].T @ ((U[:, keep].T @ twist) / s[keep]))
    return q, False


def run_joint_episode(robot, constants, weights, q_start, goal, clip=True):
    """The joint-space episode of :func:`approxik.policies.run_joint_episode`, in NumPy and pinocchio."""
    chain = PinocchioChain(robot)
    c = constants
    W = np.asarray(weights, dtype=np.float64).reshape(robot.n_joints, c.n_features)
    tr = EpisodeTrace.allocate(c.n_phases, robot.n_joints, robot.n_joints)
    q = np.array(q_start, dtype=np.float64)
    z = np.zeros(robot.n_joints)
    for t in range(c.n_phases):
        y = q.copy()
        if t > 0:
            y, z = position_dmp_step(q, z, t, q_start, goal, W, c)
        tr.desired[t] = y
        tr.ik_failed[t] = not apply_command(y, True, robot.lower, robot.upper, clip, q)
        tr.joints[t] = q
        tr.poses[t] = chain.pose(q)
    return tr


def run_cartesian_episode(robot, constants, weights, x0, goal, q_init, ik, clip=True):
    """The Cartesian episode of :func:`approxik.policies.run_cartesian_episode`, in NumPy, pinocchio and scipy.

    ``ik`` (an :class:`approxik.ik.ApproximateIK` or :class:`approxik.ik.ExactIK`) gives the settings (weights
    and ``max_iter`` of the approximate IK; ``eps`` and ``max_iter`` of the exact IK) and the acceptance rule; the
    solves are :func:`solve_approximate` and :func:`solve_exact`.
    """
    chain = PinocchioChain(robot)
    c = constants
    W = np.asarray(weights, dtype=np.float64).reshape(6, c.n_features)
    exact = ik.kind == "exact"
    if not exact:  # scipy's stopping rules: the solver's own, else the reference's
        rules = ik.settings if isinstance(ik.settings, ScipyLBFGSB) else ScipyLBFGSB(ik.max_iter)
    tr = EpisodeTrace.allocate(c.n_phases, robot.n_joints, 7)
    q = np.array(q_init, dtype=np.float64)
    x0, goal = np.asarray(x0, dtype=np.float64), np.asarray(goal, dtype=np.float64)
    z, eta = np.zeros(3), np.zeros(3)
    pose = chain.pose(q)
    for t in range(c.n_phases):
        desired = pose.copy()
        if t > 0:
            desired[:3], z = position_dmp_step(pose[:3], z, t, x0[:3], goal[:3], W[:3], c)
            desired[3:], eta = quaternion_dmp_step(pose[3:], eta, t, goal[3:], W[3:], c)
        tr.desired[t] = desired
        if exact:
            q_cmd, success = solve_exact(chain, desired, q, ik.eps, ik.max_iter)
        else:
            q_cmd = solve_approximate(chain, desired, q, ik.weights, ik.max_iter, rules.gradient_tolerance,
                                      rules.function_tolerance)
            success = True
        achieved = chain.pose(q_cmd)
        dp = np.linalg.norm(achieved[:3] - desired[:3])
        dr = 2.0 * np.arccos(min(1.0, abs(achieved[3:] @ desired[3:]) / np.linalg.norm(desired[3:])))
        tr.ik_position_error[t], tr.ik_rotation_error[t] = dp, dr
        result = IKResult(q_cmd, success, float(dp), float(dr), 0, np.nan)
        if apply_command(q_cmd, ik.accepts(result), robot.lower, robot.upper, clip, q):
            pose = chain.pose(q)
        else:
            tr.ik_failed[t] = True
        tr.joints[t] = q
        tr.poses[t] = pose
    return tr
