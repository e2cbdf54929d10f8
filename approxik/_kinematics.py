"""Compiled forward kinematics and geometric Jacobian of a serial revolute chain.

A chain of ``n`` revolute joints is described by a tuple ``chain = (fixed, axes, axis_kind)`` of plain arrays
(:attr:`approxik.robot.Robot.chain`):

* ``fixed`` : shape (n + 1, 4, 4). ``fixed[i]`` is the constant transform from the frame of joint ``i - 1`` (or the
  base frame for ``i = 0``) to the origin of joint ``i``; ``fixed[n]`` is the transform from the last joint frame to
  the tip frame.
* ``axes`` : shape (n, 3). Unit rotation axis of each joint in its own frame.
* ``axis_kind`` : shape (n,), int. 0, 1 or 2 when the axis is +x, +y or +z (an exact sin/cos matrix is used),
  -1 for a general axis (Rodrigues' formula).

The tip pose is ``fixed[0] @ Rot(axes[0], q[0]) @ fixed[1] @ ... @ Rot(axes[n-1], q[n-1]) @ fixed[n]``.
"""
import math

import numpy as np
from numba import njit

from .rotations import quaternion_from_matrix


@njit(cache=True)
def _chain_step(R, p, kind, axis, angle, F):
    """In place (R, p) <- (R, p) * Rot(axis, angle) * F, with ``F`` a fixed transform (4, 4)."""
    _chain_step_cs(R, p, kind, axis, math.cos(angle), math.sin(angle), F)


@njit(cache=True)
def _chain_step_cs(R, p, kind, axis, c, s, F):
    """:func:`_chain_step` with the cosine ``c`` and sine ``s`` of the joint angle given."""
    # M = R @ Rot(axis, angle), kept in scalars
    if kind == 2:
        m00, m01, m02 = R[0, 0] * c + R[0, 1] * s, R[0, 1] * c - R[0, 0] * s, R[0, 2]
        m10, m11, m12 = R[1, 0] * c + R[1, 1] * s, R[1, 1] * c - R[1, 0] * s, R[1, 2]
        m20, m21, m22 = R[2, 0] * c + R[2, 1] * s, R[2, 1] * c - R[2, 0] * s, R[2, 2]
    elif kind == 0:
        m00, m01, m02 = R[0, 0], R[0, 1] * c + R[0, 2] * s, R[0, 2] * c - R[0, 1] * s
        m10, m11, m12 = R[1, 0], R[1, 1] * c + R[1, 2] * s, R[1, 2] * c - R[1, 1] * s
        m20, m21, m22 = R[2, 0], R[2, 1] * c + R[2, 2] * s, R[2, 2] * c - R[2, 1] * s
    elif kind == 1:
        m00, m01, m02 = R[0, 0] * c - R[0, 2] * s, R[0, 1], R[0, 0] * s + R[0, 2] * c
        m10, m11, m12 = R[1, 0] * c - R[1, 2] * s, R[1, 1], R[1, 0] * s + R[1, 2] * c
        m20, m21, m22 = R[2, 0] * c - R[2, 2] * s, R[2, 1], R[2, 0] * s + R[2, 2] * c
    else:
        x, y, z = axis[0], axis[1], axis[2]
        t = 1.0 - c
        a00, a01, a02 = c + x * x * t, x * y * t - z * s, x * z * t + y * s
        a10, a11, a12 = y * x * t + z * s, c + y * y * t, y * z * t - x * s
        a20, a21, a22 = z * x * t - y * s, z * y * t + x * s, c + z * z * t
        m00 = R[0, 0] * a00 + R[0, 1] * a10 + R[0, 2] * a20
        m01 = R[0, 0] * a01 + R[0, 1] * a11 + R[0, 2] * a21
        m02 = R[0, 0] * a02 + R[0, 1] * a12 + R[0, 2] * a22
        m10 = R[1, 0] * a00 + R[1, 1] * a10 + R[1, 2] * a20
        m11 = R[1, 0] * a01 + R[1, 1] * a11 + R[1, 2] * a21
        m12 = R[1, 0] * a02 + R[1, 1] * a12 + R[1, 2] * a22
        m20 = R[2, 0] * a00 + R[2, 1] * a10 + R[2, 2] * a20
        m21 = R[2, 0] * a01 + R[2, 1] * a11 + R[2, 2] * a21
        m22 = R[2, 0] * a02 + R[2, 1] * a12 + R[2, 2] * a22
    p[0] += m00 * F[0, 3] + m01 * F[1, 3] + m02 * F[2, 3]
    p[1] += m10 * F[0, 3] + m11 * F[1, 3] + m12 * F[2, 3]
    p[2] += m20 * F[0, 3] + m21 * F[1, 3] + m22 * F[2, 3]
    for j in range(3):
        R[0, j] = m00 * F[0, j] + m01 * F[1, j] + m02 * F[2, j]
        R[1, j] = m10 * F[0, j] + m11 * F[1, j] + m12 * F[2, j]
        R[2, j] = m20 * F[0, j] + m21 * F[1, j] + m22 * F[2, j]


@njit(cache=True)
def _load_transform(F, R, p):
    """(R, p) <- the rotation and translation of the homogeneous transform ``F`` (4, 4)."""
    for i in range(3):
        for j in range(3):
            R[i, j] = F[i, j]
        p[i] = F[i, 3]


@njit(cache=True)
def clamp(q, lower, upper, out):
    """``out = min(max(q, lower), upper)`` element-wise (``out`` may be ``q``)."""
    for i in range(q.shape[0]):
        out[i] = min(max(q[i], lower[i]), upper[i])


@njit(cache=True)
def forward(q, chain, R, p):
    """Tip pose of the chain: write rotation into ``R`` (3, 3) and position [m] into ``p`` (3,)."""
    fixed, axes, axis_kind = chain
    n = q.shape[0]
    _load_transform(fixed[0], R, p)
    for i in range(n):
        _chain_step(R, p, axis_kind[i], axes[i], q[i], fixed[i + 1])


@njit(cache=True)
def forward_jacobian(q, chain, R, p, J):
    """Tip pose and the 6 x n geometric Jacobian.

    ``J[:3]`` maps joint velocities to the linear velocity of the tip point and ``J[3:]`` to the angular velocity,
    both in base coordinates (pinocchio's LOCAL_WORLD_ALIGNED, KDL's base-frame Jacobian at the tip).
    """
    fixed, axes, axis_kind = chain
    n = q.shape[0]
    _load_transform(fixed[0], R, p)
    for i in range(n):
        # joint i origin and world axis (the axis is invariant under the joint's own rotation)
        for k in range(3):
            J[3 + k, i] = R[k, 0] * axes[i, 0] + R[k, 1] * axes[i, 1] + R[k, 2] * axes[i, 2]
            J[k, i] = p[k]
        _chain_step(R, p, axis_kind[i], axes[i], q[i], fixed[i + 1])
    for i in range(n):
        dx = p[0] - J[0, i]
        dy = p[1] - J[1, i]
        dz = p[2] - J[2, i]
        wx, wy, wz = J[3, i], J[4, i], J[5, i]
        J[0, i] = wy * dz - wz * dy
        J[1, i] = wz * dx - wx * dz
        J[2, i] = wx * dy - wy * dx


@njit(cache=True)
def forward_pose(q, chain, pose):
    """Tip pose as (x, y, z, qw, qx, qy, qz) written into ``pose`` (7,)."""
    R = np.empty((3, 3))
    p = np.empty(3)
    forward(q, chain, R, p)
    pose[:3] = p
    quaternion_from_matrix(R, pose[3:])


@njit(cache=True)
def forward_poses(Q, chain, P):
    """Batched :func:`forward_pose`: ``Q`` (m, n) joint vectors -> ``P`` (m, 7) poses."""
    for t in range(Q.shape[0]):
        forward_pose(Q[t], chain, P[t])
