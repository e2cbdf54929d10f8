"""Rotation conventions and conversions used throughout approxik.

Conventions
-----------
* Quaternions are scalar-first, ``(w, x, y, z)``; poses are ``(x, y, z, qw, qx, qy, qz)``.
* Rotation matrices map frame coordinates to base coordinates (columns are the frame axes).
* :func:`quaternion_from_matrix` follows the KDL (v1.3.1 and later) ``GetQuaternion`` convention, the one the
  reference experiments were run with: ``w > 0`` when the trace is positive, otherwise the largest of
  ``x, y, z`` is positive. Near the orientation ``(0, 1, 0, 0)`` this keeps ``x > 0``.
* :func:`rotvec_from_matrix` returns the rotation vector (axis times angle, angle in [0, pi]) with KDL's rule at
  exactly 180 degrees (positive z component, then the signs of the off-diagonal terms), which decides where a
  Newton iteration started at a 180-degree error goes.

All functions are compiled with numba and can be called from Python or from other kernels.
"""
import math

from numba import njit

__all__ = [
    "left_jacobian_inverse",
    "log_map",
    "matrix_from_quaternion",
    "quaternion_conjugate",
    "quaternion_exp",
    "quaternion_from_matrix",
    "quaternion_log",
    "quaternion_multiply",
    "rotvec_from_matrix",
]

#: Angle tolerance of KDL's ``GetRot`` (``KDL::epsilon``).
KDL_EPSILON = 1e-6


@njit(cache=True)
def matrix_from_quaternion(q, R):
    """Write the rotation matrix of a unit quaternion into ``R``.

    Parameters
    ----------
    q : array, shape (4,)
        Quaternion (w, x, y, z); it must already be normalised.
    R : array, shape (3, 3)
        Output rotation matrix.
    """
    w, x, y, z = q[0], q[1], q[2], q[3]
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    R[0, 0] = w2 + x2 - y2 - z2
    R[0, 1] = 2 * x * y - 2 * w * z
    R[0, 2] = 2 * x * z + 2 * w * y
    R[1, 0] = 2 * x * y + 2 * w * z
    R[1, 1] = w2 - x2 + y2 - z2
    R[1, 2] = 2 * y * z - 2 * w * x
    R[2, 0] = 2 * x * z - 2 * w * y
    R[2, 1] = 2 * y * z + 2 * w * x
    R[2, 2] = w2 - x2 - y2 + z2


@njit(cache=True)
def _shepperd(R):
    """Quaternion (w, x, y, z) of a rotation matrix by Shepperd's method: the branch of the largest of trace and
    diagonal keeps the square root away from zero. Returns the four components (sign as the branch gives it).
    """
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    if trace > 1e-12:
        s = 0.5 / math.sqrt(trace + 1.0)
        return 0.25 / s, (R[2, 1] - R[1, 2]) * s, (R[0, 2] - R[2, 0]) * s, (R[1, 0] - R[0, 1]) * s
    if R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        return (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    if R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        return (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
    return (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s


@njit(cache=True)
def quaternion_from_matrix(R, q):
    """Write the quaternion (w, x, y, z) of rotation matrix ``R`` into ``q`` (KDL sign convention).

    Parameters
    ----------
    R : array, shape (3, 3)
        Rotation matrix.
    q : array, shape (4,)
        Output quaternion (w, x, y, z).
    """
    q[0], q[1], q[2], q[3] = _shepperd(R)


@njit(cache=True)
def rotvec_from_matrix(R, out):
    """Write the rotation vector (axis * angle, angle in [0, pi]) of ``R`` into ``out``.

    At exactly 180 degrees the axis is ambiguous; KDL's rule is used: non-negative z component, x and y signs
    taken from the off-diagonal entries. For a 180-degree turn about x this gives ``(+pi, 0, 0)``.

    Parameters
    ----------
    R : array, shape (3, 3)
        Rotation matrix.
    out : array, shape (3,)
        Output rotation vector [rad].
    """
    ca = (R[0, 0] + R[1, 1] + R[2, 2] - 1.0) / 2.0
    t = KDL_EPSILON * KDL_EPSILON / 2.0
    if ca > 1.0 - t:
        out[0] = 0.0
        out[1] = 0.0
        out[2] = 0.0
        return
    if ca < -1.0 + t:
        x = math.sqrt(max(0.0, (R[0, 0] + 1.0) / 2.0))
        y = math.sqrt(max(0.0, (R[1, 1] + 1.0) / 2.0))
        z = math.sqrt(max(0.0, (R[2, 2] + 1.0) / 2.0))
        if R[0, 2] < 0:
            x = -x
        if R[2, 1] < 0:
            y = -y
        if x * y * R[0, 1] < 0:
            x = -x
        out[0] = math.pi * x
        out[1] = math.pi * y
        out[2] = math.pi * z
        return
    ax = R[2, 1] - R[1, 2]
    ay = R[0, 2] - R[2, 0]
    az = R[1, 0] - R[0, 1]
    mod = math.sqrt(ax * ax + ay * ay + az * az)
    angle = math.atan2(mod / 2.0, ca)
    out[0] = ax / mod * angle
    out[1] = ay / mod * angle
    out[2] = az / mod * angle


@njit(cache=True)
def log_map(R, out):
    """Write the rotation vector of ``R`` into ``out``, accurate for every angle in [0, pi].

    Unlike :func:`rotvec_from_matrix` (KDL's, which returns 0 below 1e-6 rad) this goes through the quaternion
    and keeps full precision for tiny angles, as a least-squares residual needs.
    """
    w, x, y, z = _shepperd(R)
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    nv = math.sqrt(x * x + y * y + z * z)
    if nv < 1e-300:
        out[0] = 0.0
        out[1] = 0.0
        out[2] = 0.0
        return
    k = 2.0 * math.atan2(nv, w) / nv
    out[0] = x * k
    out[1] = y * k
    out[2] = z * k


@njit(cache=True)
def quaternion_multiply(a, b, out):
    """Hamilton product ``out = a * b`` of quaternions (w, x, y, z); ``out`` may not alias ``a`` or ``b``."""
    out[0] = a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3]
    out[1] = a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2]
    out[2] = a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1]
    out[3] = a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0]


@njit(cache=True)
def quaternion_conjugate(q, out):
    """Conjugate ``out = (w, -x, -y, -z)`` of quaternion ``q``."""
    out[0] = q[0]
    out[1] = -q[1]
    out[2] = -q[2]
    out[3] = -q[3]


@njit(cache=True)
def quaternion_log(q, out):
    """Logarithm of a unit quaternion as in Ude et al. (2014): ``acos(w) * v / |v|``, or 0 when ``v = 0``.

    This is half the rotation vector and it is sign sensitive: ``q`` and ``-q`` give errors of ``theta/2``
    and ``pi - theta/2``. ``w`` is clipped to [-1, 1] against rounding.
    """
    nv = math.sqrt(q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if nv == 0.0:
        out[0] = 0.0
        out[1] = 0.0
        out[2] = 0.0
        return
    w = min(1.0, max(-1.0, q[0]))
    s = math.acos(w) / nv
    out[0] = q[1] * s
    out[1] = q[2] * s
    out[2] = q[3] * s


@njit(cache=True)
def quaternion_exp(v, out):
    """Exponential ``(cos |v|, sin |v| * v / |v|)`` of a 3-vector, the inverse of :func:`quaternion_log`."""
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if n == 0.0:
        out[0] = 1.0
        out[1] = 0.0
        out[2] = 0.0
        out[3] = 0.0
        return
    s = math.sin(n) / n
    out[0] = math.cos(n)
    out[1] = v[0] * s
    out[2] = v[1] * s
    out[3] = v[2] * s


@njit(cache=True)
def left_jacobian_inverse(r, out):
    r"""Inverse left Jacobian of SO(3) at rotation vector ``r``: ``d log(exp(dw) R) / d dw`` at ``dw = 0``.

    .. math:: J_l^{-1}(r) = I - [r]_\times / 2 + c(\theta) [r]_\times^2,\quad
              c(\theta) = 1/\theta^2 - \cot(\theta/2) / (2\theta)

    ``c`` stays finite at ``theta = pi`` (``1/pi^2``) and is expanded in series near 0.

    Parameters
    ----------
    r : array, shape (3,)
        Rotation vector [rad].
    out : array, shape (3, 3)
        Output matrix.
    """
    th2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
    if th2 < 1e-8:
        c = 1.0 / 12.0 + th2 / 720.0
    else:
        th = math.sqrt(th2)
        half = 0.5 * th
        c = 1.0 / th2 - math.cos(half) / (2.0 * th * math.sin(half))
    x, y, z = r[0], r[1], r[2]
    # [r]^2 = r r^T - |r|^2 I
    out[0, 0] = 1.0 + c * (x * x - th2)
    out[0, 1] = 0.5 * z + c * x * y
    out[0, 2] = -0.5 * y + c * x * z
    out[1, 0] = -0.5 * z + c * x * y
    out[1, 1] = 1.0 + c * (y * y - th2)
    out[1, 2] = 0.5 * x + c * y * z
    out[2, 0] = 0.5 * y + c * x * z
    out[2, 1] = -0.5 * x + c * y * z
    out[2, 2] = 1.0 + c * (z * z - th2)
