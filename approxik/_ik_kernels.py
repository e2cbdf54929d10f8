"""Compiled IK kernels: weighted Levenberg-Marquardt (approximate IK) and KDL-style Newton-Raphson (exact IK).

Both operate on the chain arrays of :mod:`approxik._kinematics` and are allocation-light so that they can run
inside the compiled episode loops of the policy spaces.
"""
import math
from typing import NamedTuple

import numpy as np
from numba import njit

from ._kinematics import clamp, forward_jacobian
from .rotations import (
    left_jacobian_inverse,
    log_map,
    matrix_from_quaternion,
    rotvec_from_matrix,
)

#: Damping floor w-bar of the LM damping lambda = mu * (E + w-bar).
DAMPING_FLOOR = 1e-6
#: Smallest damping multiplier mu (mu shrinks after successful steps, towards Gauss-Newton steps).
MU_MIN = 1e-3
#: Stall rule: stop when E fell by less than STALL_ABS + STALL_REL * E over the last STALL_WINDOW accepted steps.
STALL_WINDOW = 8
STALL_ABS = 1e-15
STALL_REL = 1e-9


#: IK methods of the compiled Cartesian episode (the first entry of its ``solver`` tuple).
IK_LM = 0  # approximate IK, Levenberg-Marquardt (approx_method="lm")
IK_EXACT = 1  # exact IK, KDL Newton-Raphson
IK_LBFGSB = 2  # approximate IK, the reference's L-BFGS-B (approx_method="lbfgsb")


class LMSettings(NamedTuple):
    """Settings of :func:`lm_solve` (the approximate IK's Levenberg-Marquardt).

    Attributes
    ----------
    sw : array, shape (6,)
        Square roots of the per-axis weights (x, y, z position, then rotation) [1/m, 1/rad].
    position_tolerance, rotation_tolerance : float
        Per-component tolerances [m], [rad] at which the target counts as reached.
    max_iter : int
        Iteration cap per start.
    """

    sw: np.ndarray
    position_tolerance: float
    rotation_tolerance: float
    max_iter: int


class NRSettings(NamedTuple):
    """Settings of :func:`nr_solve` (the exact IK): twist tolerance / singular-value threshold ``eps`` and the
    Newton iterations ``max_iter``.
    """

    eps: float
    max_iter: int


@njit(cache=True)
def weighted_residual(q, chain, Rd, pd, sw, R, p, J, r, f, A):
    """Weighted pose residual and its Jacobian at ``q`` (see :func:`weighted_residual_ws`)."""
    return weighted_residual_ws(q, chain, Rd, pd, sw, R, p, J, r, f, A, np.empty((3, 3, 3)))


@njit(cache=True)
def weighted_residual_ws(q, chain, Rd, pd, sw, R, p, J, r, f, A, S):
    """Weighted pose residual and its Jacobian at ``q``, with scratch ``S`` (3, 3, 3).

    ``f = sw * [p - p_des; log(R_des^T R)]`` (position in base axes, rotation vector in target axes) and
    ``A = d f / d q`` (6, n). Also leaves the tip pose in ``R``, ``p``, the geometric Jacobian in ``J`` and the
    unweighted rotation error vector in ``r``. Returns ``E = |f|^2 / 2``.
    """
    n = q.shape[0]
    forward_jacobian(q, chain, R, p, J)
    E3 = S[0]
    for i in range(3):
        for j in range(3):
            E3[i, j] = Rd[0, i] * R[0, j] + Rd[1, i] * R[1, j] + Rd[2, i] * R[2, j]
    log_map(E3, r)
    Jl = S[1]
    left_jacobian_inverse(r, Jl)
    # M = Jl @ Rd^T maps a base-frame angular velocity to the rate of the target-frame rotation vector
    M = S[2]
    for i in range(3):
        for j in range(3):
            M[i, j] = Jl[i, 0] * Rd[j, 0] + Jl[i, 1] * Rd[j, 1] + Jl[i, 2] * Rd[j, 2]
    E = 0.0
    for k in range(3):
        f[k] = sw[k] * (p[k] - pd[k])
        f[3 + k] = sw[3 + k] * r[k]
        E += f[k] * f[k] + f[3 + k] * f[3 + k]
    for i in range(n):
        for k in range(3):
            A[k, i] = sw[k] * J[k, i]
            A[3 + k, i] = sw[3 + k] * (M[k, 0] * J[3, i] + M[k, 1] * J[4, i] + M[k, 2] * J[5, i])
    return 0.5 * E


@njit(cache=True)
def _cholesky_solve(H, g, out):
    """Solve H out = g for a symmetric positive definite H (overwrites H with its factor)."""
    n = g.shape[0]
    for j in range(n):
        s = H[j, j]
        for k in range(j):
            s -= H[j, k] * H[j, k]
        if s <= 0.0:
            return False
        d = math.sqrt(s)
        H[j, j] = d
        for i in range(j + 1, n):
            s = H[i, j]
            for k in range(j):
                s -= H[i, k] * H[j, k]
            H[i, j] = s / d
    _cholesky_substitute(H, g, out)
    return True


@njit(cache=True)
def _cholesky_substitute(L, b, out):
    """Solve (L L^T) out = b given the lower-triangular factor L (only its lower triangle is read)."""
    n = b.shape[0]
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * out[k]
        out[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = out[i]
        for k in range(i + 1, n):
            s -= L[k, i] * out[k]
        out[i] = s / L[i, i]


@njit(cache=True)
def _reached(f, sw, tol_p, tol_r):
    for k in range(3):
        if sw[k] > 0.0 and abs(f[k]) >= tol_p * sw[k]:
            return False
        if sw[3 + k] > 0.0 and abs(f[3 + k]) >= tol_r * sw[3 + k]:
            return False
    return True


@njit(cache=True)
def lm_solve(q, lo, hi, Rd, pd, chain, lm):
    """Weighted damped least squares with joint limits kept active-set style; ``q`` is updated in place.

    Minimises ``E(q) = |f(q)|^2 / 2`` (see :func:`weighted_residual`, ``lm`` an :class:`LMSettings`) over the box
    ``lo <= q <= hi``. The start
    must lie inside the box. Each iteration solves ``(A^T A + lambda I) dq = -A^T f`` with
    ``lambda = mu (E + w)``, freezes joints sitting at a bound whose step points outward and solves again, then
    clamps the step into the box, so every iterate is feasible. A step that does not decrease E is rejected and
    ``mu`` grows. Stops when the target is reached within ``tol_p`` [m] / ``tol_r`` [rad] per component, when E
    stalls, when no step decreases E any more, or after ``max_iter`` iterations.

    Returns
    -------
    (iterations, E, reached, position_error, rotation_error) : (int, float, bool, float, float)
        The errors are the unweighted distances [m] and angle [rad] at the returned ``q``.
    """
    sw, tol_p, tol_r, max_iter = lm
    n = q.shape[0]
    # few allocations (they dominate the cost of short warm-started solves); the rest are views
    mats = np.empty((5, 3, 3))
    R, R2, S = mats[0], mats[1], mats[2:]
    vecs = np.empty((6, 6))
    p, p2, r, r2, f, f2 = vecs[0, :3], vecs[1, :3], vecs[2, :3], vecs[3, :3], vecs[4], vecs[5]
    jacs = np.empty((4, 6, n))
    J, J2, A, A2 = jacs[0], jacs[1], jacs[2], jacs[3]
    H = np.empty((n, n))
    nvec = np.empty((3, n))
    g, dq, qn = nvec[0], nvec[1], nvec[2]
    free = np.empty(n, dtype=np.bool_)
    hist = np.empty(STALL_WINDOW)

    E = weighted_residual_ws(q, chain, Rd, pd, sw, R, p, J, r, f, A, S)
    mu = 1.0
    n_acc = 0
    it = 0
    reached = _reached(f, sw, tol_p, tol_r)
    while not reached and it < max_iter:
        it += 1
        lam = mu * (E + DAMPING_FLOOR)
        for i in range(n):
            free[i] = True
        for _ in range(n + 1):
            for i in range(n):
                gi = 0.0
                for k in range(6):
                    gi += A[k, i] * f[k]
                g[i] = -gi if free[i] else 0.0
                for j in range(n):
                    if free[i] and free[j]:
                        h = 0.0
                        for k in range(6):
                            h += A[k, i] * A[k, j]
                        H[i, j] = h
                    else:
                        H[i, j] = 0.0
                H[i, i] += lam if free[i] else 1.0
            _cholesky_solve(H, g, dq)
            changed = False
            for i in range(n):
                if free[i] and ((q[i] <= lo[i] and dq[i] < 0.0) or (q[i] >= hi[i] and dq[i] > 0.0)):
                    free[i] = False
                    changed = True
            if not changed:
                break
        for i in range(n):
            qn[i] = q[i] + dq[i]
        clamp(qn, lo, hi, qn)
        step = 0.0
        for i in range(n):
            step = max(step, abs(qn[i] - q[i]))
        if step < 1e-15:
            break  # stationary within the box
        En = weighted_residual_ws(qn, chain, Rd, pd, sw, R2, p2, J2, r2, f2, A2, S)
        if En < E:
            q[:] = qn
            E = En
            f[:] = f2
            A[:, :] = A2
            R[:, :] = R2
            p[:] = p2
            mu = max(MU_MIN, 0.3 * mu)
            reached = _reached(f, sw, tol_p, tol_r)
            # ring buffer: before the write, the slot holds E of STALL_WINDOW accepted steps ago
            slot = n_acc % STALL_WINDOW
            stalled = n_acc >= STALL_WINDOW and hist[slot] - E < STALL_ABS + STALL_REL * E
            hist[slot] = E
            n_acc += 1
            if stalled and not reached:
                break
        else:
            mu *= 4.0
            if mu > 1e12:
                break
    dp, dr = _errors_of(R, p, Rd, pd)
    return it, E, reached, dp, dr


@njit(cache=True)
def _errors_of(R, p, Rd, pd):
    dp = math.sqrt((p[0] - pd[0]) ** 2 + (p[1] - pd[1]) ** 2 + (p[2] - pd[2]) ** 2)
    tr = 0.0
    for i in range(3):
        for k in range(3):
            tr += Rd[k, i] * R[k, i]
    return dp, math.acos(min(1.0, max(-1.0, (tr - 1.0) / 2.0)))


@njit(cache=True)
def lm_solve_restarts(q, lo, hi, Rd, pd, chain, lm, seeds):
    """:func:`lm_solve` from ``q``; if the target is not reached, again from each row of ``seeds`` (clipped into
    the box) until it is. ``q`` receives the best solution (smallest E).

    Returns (total iterations, E, reached, position_error, rotation_error).
    """
    it, E, reached, dp, dr = lm_solve(q, lo, hi, Rd, pd, chain, lm)
    total = it
    trial = np.empty_like(q)
    for s in range(seeds.shape[0]):
        if reached:
            break
        clamp(seeds[s], lo, hi, trial)
        it2, E2, reached2, dp2, dr2 = lm_solve(trial, lo, hi, Rd, pd, chain, lm)
        total += it2
        if reached2 or E2 < E:
            q[:] = trial
            E, reached, dp, dr = E2, reached2, dp2, dr2
    return total, E, reached, dp, dr


@njit(cache=True)
def weighted_distance(q, Rd, pd, sw, chain):
    """Weighted squared pose distance ``d = |f|^2`` and its gradient ``2 A^T f`` at ``q`` (for L-BFGS-B)."""
    n = q.shape[0]
    R = np.empty((3, 3))
    p = np.empty(3)
    J = np.empty((6, n))
    r = np.empty(3)
    f = np.empty(6)
    A = np.empty((6, n))
    E = weighted_residual(q, chain, Rd, pd, sw, R, p, J, r, f, A)
    grad = np.empty(n)
    for i in range(n):
        s = 0.0
        for k in range(6):
            s += A[k, i] * f[k]
        grad[i] = 2.0 * s
    return 2.0 * E, grad


@njit(cache=True)
def kdl_twist(R, p, Rd, pd, tw):
    """KDL ``diff(F, F_des)``: linear part ``p_des - p``, angular part ``R rotvec(R^T R_des)`` (base axes)."""
    E3 = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            E3[i, j] = R[0, i] * Rd[0, j] + R[1, i] * Rd[1, j] + R[2, i] * Rd[2, j]
    w = np.empty(3)
    rotvec_from_matrix(E3, w)
    for k in range(3):
        tw[k] = pd[k] - p[k]
        tw[3 + k] = R[k, 0] * w[0] + R[k, 1] * w[1] + R[k, 2] * w[2]


@njit(cache=True)
def _jacobi_pinv_solve(J, v, eps, W, V, out):
    """``out = J^+ v`` by a one-sided (Hestenes) Jacobi SVD of ``J^T``.

    Plane rotations V (m x m) orthogonalise the m columns of W = J^T V (n x m); then sigma_j = |W_j|, the left
    singular vectors of J are the columns of V and J^+ v = sum over sigma_j >= eps of W_j (V_j . v) / sigma_j^2.
    Singular values come out to high relative accuracy.
    """
    m, n = J.shape
    for i in range(n):
        for j in range(m):
            W[i, j] = J[j, i]
    for i in range(m):
        for j in range(m):
            V[i, j] = 1.0 if i == j else 0.0
    fro2 = 0.0
    for i in range(n):
        for j in range(m):
            fro2 += W[i, j] * W[i, j]
    tiny = 1e-30 * fro2  # columns below 1e-15 of |J|_F are numerically zero
    for _ in range(60):
        rotated = False
        for i in range(m - 1):
            for j in range(i + 1, m):
                a = 0.0
                b = 0.0
                c = 0.0
                for k in range(n):
                    a += W[k, i] * W[k, i]
                    b += W[k, j] * W[k, j]
                    c += W[k, i] * W[k, j]
                if a <= tiny or b <= tiny or abs(c) <= 1e-14 * math.sqrt(a * b):
                    continue
                rotated = True
                zeta = (b - a) / (2.0 * c)
                t = (1.0 if zeta >= 0.0 else -1.0) / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
                cs = 1.0 / math.sqrt(1.0 + t * t)
                sn = cs * t
                for k in range(n):
                    wi = W[k, i]
                    wj = W[k, j]
                    W[k, i] = cs * wi - sn * wj
                    W[k, j] = sn * wi + cs * wj
                for k in range(m):
                    vi = V[k, i]
                    vj = V[k, j]
                    V[k, i] = cs * vi - sn * vj
                    V[k, j] = sn * vi + cs * vj
        if not rotated:
            break
    for i in range(n):
        out[i] = 0.0
    for j in range(m):
        s2 = 0.0
        for k in range(n):
            s2 += W[k, j] * W[k, j]
        if math.sqrt(s2) < eps:
            continue
        uv = 0.0
        for k in range(m):
            uv += V[k, j] * v[k]
        coef = uv / s2
        for i in range(n):
            out[i] += coef * W[i, j]


#: The Cholesky path of :func:`truncated_pinv_solve` is taken when sigma_min(J) is provably above this.
CHOLESKY_SIGMA_MIN = 1e-2


@njit(cache=True)
def truncated_pinv_solve(J, v, eps, W, V, out):
    """``out = J^+ v`` with the singular values of J (m x n) below ``eps`` treated as zero.

    When J is well conditioned the answer is the minimum-norm solution ``J^T (J J^T)^{-1} v``, computed with a
    Cholesky factor L of J J^T. ``1 / |L^{-1}|_F^2`` is a lower bound of lambda_min(J J^T); when it proves
    sigma_min(J) >= CHOLESKY_SIGMA_MIN (>= eps) no singular value is truncated and this path is exact up to
    rounding of a matrix with condition number below 4e4. Otherwise (near singularities) a one-sided Jacobi SVD
    is used, and always when m > n (fewer joints than rows). ``W`` (n, m) and ``V`` (m, m) are scratch.
    """
    m, n = J.shape
    if m > n:  # fewer joints than twist components: J J^T is singular, only the SVD gives J^+
        _jacobi_pinv_solve(J, v, eps, W, V, out)
        return
    L = V  # reuse the m x m scratch for the factor
    ok = True
    for i in range(m):
        for j in range(i + 1):
            s = 0.0
            for k in range(n):
                s += J[i, k] * J[j, k]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if s <= 0.0:
                    ok = False
                    break
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
        if not ok:
            break
    if ok and eps <= CHOLESKY_SIGMA_MIN:
        # |L^{-1}|_F^2 by forward substitution on the identity (L^{-1} kept in W[:m, :m])
        inv_fro2 = 0.0
        for c in range(m):
            for i in range(m):
                if i < c:
                    W[i, c] = 0.0
                    continue
                s = 1.0 if i == c else 0.0
                for k in range(c, i):
                    s -= L[i, k] * W[k, c]
                W[i, c] = s / L[i, i]
                inv_fro2 += W[i, c] * W[i, c]
        if inv_fro2 * CHOLESKY_SIGMA_MIN * CHOLESKY_SIGMA_MIN < 1.0:
            # y = (L L^T)^{-1} v, then out = J^T y
            y = np.empty(m)
            _cholesky_substitute(L, v, y)
            for i in range(n):
                s = 0.0
                for k in range(m):
                    s += J[k, i] * y[k]
                out[i] = s
            return
    _jacobi_pinv_solve(J, v, eps, W, V, out)


@njit(cache=True)
def nr_solve(q, lo, hi, Rd, pd, chain, nr):
    """KDL ``ChainIkSolverPos_NR_JL`` with the ``ChainIkSolverVel_pinv`` velocity solver; ``q`` updated in place.

    Newton-Raphson on the 6-D twist error: full step ``dq = J^+ twist`` with a truncated-SVD pseudo-inverse
    (singular values below ``eps`` dropped), then each joint clamped to [lo, hi]. Success when every twist
    component is below ``eps`` in magnitude. On failure ``q`` holds the last iterate.

    Returns
    -------
    (iterations, success) : (int, bool)
        ``iterations`` is the number of Newton steps taken.
    """
    eps, max_iter = nr
    n = q.shape[0]
    R = np.empty((3, 3))
    p = np.empty(3)
    J = np.empty((6, n))
    tw = np.empty(6)
    W = np.empty((n, 6))
    V = np.empty((6, 6))
    dq = np.empty(n)
    for it in range(max_iter):
        forward_jacobian(q, chain, R, p, J)
        kdl_twist(R, p, Rd, pd, tw)
        done = True
        for k in range(6):
            if not (tw[k] + eps > 0.0 and eps > tw[k]):
                done = False
                break
        if done:
            return it, True
        truncated_pinv_solve(J, tw, eps, W, V, dq)
        for i in range(n):
            q[i] += dq[i]
        clamp(q, lo, hi, q)
    return max_iter, False


@njit(cache=True)
def inputs_ok(pose, q):
    """True when pose and joints are finite and the quaternion is not (numerically) zero."""
    for k in range(7):
        if not math.isfinite(pose[k]):
            return False
    for k in range(q.shape[0]):
        if not math.isfinite(q[k]):
            return False
    return pose[3] ** 2 + pose[4] ** 2 + pose[5] ** 2 + pose[6] ** 2 >= 1e-24


@njit(cache=True)
def pose_target(pose, Rd, pd):
    """Split a pose (x, y, z, qw, qx, qy, qz) into ``Rd`` (3, 3) and ``pd`` (3,), normalising the quaternion."""
    qn = np.empty(4)
    s = math.sqrt(pose[3] ** 2 + pose[4] ** 2 + pose[5] ** 2 + pose[6] ** 2)
    for k in range(4):
        qn[k] = pose[3 + k] / s
    matrix_from_quaternion(qn, Rd)
    for k in range(3):
        pd[k] = pose[k]


@njit(cache=True)
def pose_errors(q, Rd, pd, chain):
    """Position error [m] and rotation angle error [rad] of the tip at ``q`` w.r.t. (Rd, pd)."""
    n = q.shape[0]
    R = np.empty((3, 3))
    p = np.empty(3)
    J = np.empty((6, n))
    forward_jacobian(q, chain, R, p, J)
    return _errors_of(R, p, Rd, pd)


@njit(cache=True)
def approximate_ik(pose, q_seed, lower, upper, max_step, chain, lm, seeds):
    """One approximate-IK call: clip the seed, build the search box (limits, optionally +-max_step around the
    seed; ``max_step <= 0`` means no step limit), solve with restarts, measure the errors.

    Returns (ok, q, iterations, E, reached, position_error, rotation_error); ``ok`` is False (and nothing is
    solved) when the inputs are not finite or the quaternion is zero.
    """
    n = q_seed.shape[0]
    if not inputs_ok(pose, q_seed):
        return False, q_seed.copy(), 0, 0.0, False, 0.0, 0.0
    Rd = np.empty((3, 3))
    pd = np.empty(3)
    pose_target(pose, Rd, pd)
    q = np.empty(n)
    lo = np.empty(n)
    hi = np.empty(n)
    clamp(q_seed, lower, upper, q)
    for i in range(n):
        lo[i] = lower[i]
        hi[i] = upper[i]
        if max_step > 0.0:
            lo[i] = max(lo[i], q[i] - max_step)
            hi[i] = min(hi[i], q[i] + max_step)
    it, E, reached, dp, dr = lm_solve_restarts(q, lo, hi, Rd, pd, chain, lm, seeds)
    return True, q, it, E, reached, dp, dr


@njit(cache=True)
def exact_ik(pose, q_seed, lower, upper, chain, nr):
    """One exact-IK call from ``q_seed`` (not clipped).

    Returns (ok, q, iterations, success, position_error, rotation_error); ``ok`` as in :func:`approximate_ik`.
    """
    if not inputs_ok(pose, q_seed):
        return False, q_seed.copy(), 0, False, 0.0, 0.0
    Rd = np.empty((3, 3))
    pd = np.empty(3)
    pose_target(pose, Rd, pd)
    q = q_seed.copy()
    it, ok = nr_solve(q, lower, upper, Rd, pd, chain, nr)
    dp, dr = pose_errors(q, Rd, pd, chain)
    return True, q, it, ok, dp, dr
