"""Compiled forward kinematics and geometric Jacobian of a serial revolute chain.

A chain of ``n`` revolute joints is described by plain arrays:

* ``fixed`` : shape (n + 1, 4, 4). ``fixed[i]`` is the constant transform from the frame of joint ``i - 1`` (or the
  base frame for ``i = 0``) to the origin of joint ``i``; ``fixed[n]`` is the transform from the last joint frame to
  the tip frame.
* ``axes`` : shape (n, 3). Unit rotation axis of each joint in its own frame.
* ``axis_kind`` : shape (n,), int. 0, 1 or 2 when the axis is +x, +y or +z (an exact sin/cos matrix is used),
  -1 for a general axis (Rodrigues' formula).

The tip pose is ``fixed[0] @ Rot(axes[0], q[0]) @ fixed[1] @ ... @ Rot(axes[n-1], q[n-1]) @ fixed[n]``.
"""
import math

from numba import njit

from .rotations import quaternion_from_matrix


@njit(cache=True)
def _joint_rotation(kind, axis, angle, out):
    c = math.cos(angle)
    s = math.sin(angle)
    if kind == 2:
        out[0, 0] = c
        out[0, 1] = -s
        out[0, 2] = 0.0
        out[1, 0] = s
        out[1, 1] = c
        out[1, 2] = 0.0
        out[2, 0] = 0.0
        out[2, 1] = 0.0
        out[2, 2] = 1.0
    elif kind == 0:
        out[0, 0] = 1.0
        out[0, 1] = 0.0
        out[0, 2] = 0.0
        out[1, 0] = 0.0
        out[1, 1] = c
        out[1, 2] = -s
        out[2, 0] = 0.0
        out[2, 1] = s
        out[2, 2] = c
    elif kind == 1:
        out[0, 0] = c
        out[0, 1] = 0.0
        out[0, 2] = s
        out[1, 0] = 0.0
        out[1, 1] = 1.0
        out[1, 2] = 0.0
        out[2, 0] = -s
        out[2, 1] = 0.0
        out[2, 2] = c
    else:
        x, y, z = axis[0], axis[1], axis[2]
        t = 1.0 - c
        out[0, 0] = c + x * x * t
        out[0, 1] = x * y * t - z * s
        out[0, 2] = x * z * t + y * s
        out[1, 0] = y * x * t + z * s
        out[1, 1] = c + y * y * t
        out[1, 2] = y * z * t - x * s
        out[2, 0] = z * x * t - y * s
        out[2, 1] = z * y * t + x * s
        out[2, 2] = c + z * z * t


@njit(cache=True)
def _compose(R, p, A, b, Rout, pout):
    """(Rout, pout) = (R, p) * (A, b); outputs may not alias inputs."""
    for i in range(3):
        for j in range(3):
            Rout[i, j] = R[i, 0] * A[0, j] + R[i, 1] * A[1, j] + R[i, 2] * A[2, j]
        pout[i] = R[i, 0] * b[0] + R[i, 1] * b[1] + R[i, 2] * b[2] + p[i]


@njit(cache=True)
def forward(q, fixed, axes, axis_kind, R, p):
    """Tip pose of the chain: write rotation into ``R`` (3, 3) and position [m] into ``p`` (3,)."""
    n = q.shape[0]
    Ra = fixed[0, :3, :3].copy()
    pa = fixed[0, :3, 3].copy()
    Rb = Ra.copy()
    pb = pa.copy()
    Rj = Ra.copy()
    zero = pa.copy()
    zero[:] = 0.0
    for i in range(n):
        _joint_rotation(axis_kind[i], axes[i], q[i], Rj)
        _compose(Ra, pa, Rj, zero, Rb, pb)
        _compose(Rb, pb, fixed[i + 1, :3, :3], fixed[i + 1, :3, 3], Ra, pa)
    R[:, :] = Ra
    p[:] = pa


@njit(cache=True)
def forward_jacobian(q, fixed, axes, axis_kind, R, p, J):
    """Tip pose and the 6 x n geometric Jacobian.

    ``J[:3]`` maps joint velocities to the linear velocity of the tip point and ``J[3:]`` to the angular velocity,
    both in base coordinates (pinocchio's LOCAL_WORLD_ALIGNED, KDL's base-frame Jacobian at the tip).
    """
    n = q.shape[0]
    Ra = fixed[0, :3, :3].copy()
    pa = fixed[0, :3, 3].copy()
    Rb = Ra.copy()
    pb = pa.copy()
    Rj = Ra.copy()
    zero = pa.copy()
    zero[:] = 0.0
    for i in range(n):
        # joint i frame origin and world axis (before its own rotation; the axis is invariant under it)
        for k in range(3):
            J[3 + k, i] = Ra[k, 0] * axes[i, 0] + Ra[k, 1] * axes[i, 1] + Ra[k, 2] * axes[i, 2]
            J[k, i] = pa[k]
        _joint_rotation(axis_kind[i], axes[i], q[i], Rj)
        _compose(Ra, pa, Rj, zero, Rb, pb)
        _compose(Rb, pb, fixed[i + 1, :3, :3], fixed[i + 1, :3, 3], Ra, pa)
    R[:, :] = Ra
    p[:] = pa
    for i in range(n):
        dx = pa[0] - J[0, i]
        dy = pa[1] - J[1, i]
        dz = pa[2] - J[2, i]
        wx, wy, wz = J[3, i], J[4, i], J[5, i]
        J[0, i] = wy * dz - wz * dy
        J[1, i] = wz * dx - wx * dz
        J[2, i] = wx * dy - wy * dx


@njit(cache=True)
def forward_pose(q, fixed, axes, axis_kind, pose):
    """Tip pose as (x, y, z, qw, qx, qy, qz) written into ``pose`` (7,)."""
    R = fixed[0, :3, :3].copy()
    p = fixed[0, :3, 3].copy()
    forward(q, fixed, axes, axis_kind, R, p)
    pose[:3] = p
    quaternion_from_matrix(R, pose[3:])


@njit(cache=True)
def forward_poses(Q, fixed, axes, axis_kind, P):
    """Batched :func:`forward_pose`: ``Q`` (m, n) joint vectors -> ``P`` (m, 7) poses."""
    for t in range(Q.shape[0]):
        forward_pose(Q[t], fixed, axes, axis_kind, P[t])
