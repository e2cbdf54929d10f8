"""Compiled bounded L-BFGS-B of the reference experiments' approximate IK.

The reference minimises the weighted pose distance with cppoptlib's ``LbfgsbSolver`` (CppNumericalSolvers, 2016,
``paper-experiments.md`` section 2.2). This module is an independent implementation of the same algorithm, so
that the IK leaves the same residual errors as the reference's (its stopping rules stop on the weighted objective,
several degrees of orientation error are left when ``rotation_weight`` is small):

1. the generalised Cauchy point along the projected steepest-descent path (Byrd, Lu, Nocedal and Zhu 1995,
   algorithm CP) with the compact L-BFGS matrix B = theta I - W M W^T, history m = 10;
2. the direct primal subspace minimisation over the variables free at the Cauchy point, truncated into the box;
3. a More-Thuente line search from step 1 along (subspace minimum - x): ftol 1e-4, gtol 1e-2, at most 20
   evaluations, steps in [1e-15, 1e15]. Like the reference's, it is not bounded by the box: an extrapolated step
   may leave it (the IK clips its result into the limits afterwards, as the reference does);
4. a correction pair (s, y) is kept when |s^T y| > 1e-7 |y|^2; theta = y^T y / y^T s;
5. stop when the projected gradient |clip(x - g, lo, hi) - x|_inf < 1e-4, when the objective decreased by less
   than 1e-8 in an iteration, or after ``max_iter`` iterations.

Floating-point semantics are IEEE's, as in the C++ reference (a division by zero gives inf or NaN instead of
raising): a solve that runs into NaN returns NaN joints, which the episode's environment ignores (the robot holds,
as the reference's environment does with non-finite commands); :meth:`approxik.ApproximateIK.solve` returns the
clipped seed instead. Where the reference's code has undefined or degenerate behaviour this module picks the benign
reading, which only
matters in cases that end the solve anyway: a rejected correction pair appends nothing (the reference may append
uninitialised columns), and a subspace direction component that is exactly zero does not limit the step (the
reference's ratio test divides by it). Gradient: analytic (``central=False``, default) or the reference's central
differences with h = 2.2204e-6 (``central=True``); see :class:`approxik.ApproximateIK`.
"""
import math
from typing import NamedTuple

import numpy as np
from numba import njit

from ._ik_kernels import weighted_residual_ws
from ._kinematics import _chain_step_cs, _load_transform, clamp, forward_jacobian
from .rotations import log_map

#: Stopping rule on the projected gradient (infinity norm).
PROJECTED_GRADIENT_TOLERANCE = 1e-4
#: Stopping rule on the decrease of the objective in one iteration.
DECREASE_TOLERANCE = 1e-8
#: L-BFGS history.
HISTORY = 10
#: Central-difference step of the reference's numerical gradient.
CENTRAL_STEP = 2.2204e-6
#: Shift of the target position [m] that gets the reference's solver out of a start where it does not move.
STUCK_SHIFT = (1e-3, -1e-3, 1e-3)


class LBFGSBSettings(NamedTuple):
    """Settings of :func:`minimize` and :func:`reference_ik`.

    Attributes
    ----------
    sw : array, shape (6,)
        Square roots of the per-axis weights (x, y, z position, then rotation) [1/m, 1/rad].
    max_iter : int
        Iteration cap (the reference: 100000).
    central : bool
        The reference's central-difference gradient instead of the analytic one.
    """

    sw: np.ndarray
    max_iter: int
    central: bool


# --- objective -------------------------------------------------------------------------------------------------------
@njit(cache=True, error_model="numpy")
def _distance_from(R, p, Rd, pd, sw):
    """D = w_pos |p - p_des|^2 + w_rot theta^2 with theta = acos((tr(R_des^T R) - 1) / 2), the reference's metric
    (the angle of its quaternion dot product, in [0, pi]).
    """
    tr = 0.0
    for i in range(3):
        for j in range(3):
            tr += Rd[i, j] * R[i, j]
    theta = math.acos(min(1.0, max(-1.0, 0.5 * (tr - 1.0))))
    d = 0.0
    for k in range(3):
        e = p[k] - pd[k]
        d += sw[k] * sw[k] * e * e
    return d + sw[3] * sw[3] * theta * theta


@njit(cache=True, error_model="numpy")
def _central_objective(x, Rd, pd, sw, chain, g, Ap, AR, B, R, p, cs):
    """d(x) and its central-difference gradient (step ``CENTRAL_STEP``), as the reference's solver computes it.

    The tip pose with joint i perturbed is A_i Rot(q_i +- h) B_i, with the chain's prefix A_i (before joint i)
    and suffix B_i (after it) computed once, so the 2 n perturbed poses cost 2 n joint steps instead of 2 n^2.
    """
    fixed, axes, kinds = chain
    n = x.shape[0]
    for i in range(n):
        cs[i, 0] = math.cos(x[i])
        cs[i, 1] = math.sin(x[i])
    _load_transform(fixed[0], R, p)
    for i in range(n):
        for a in range(3):
            for b in range(3):
                AR[i, a, b] = R[a, b]
            Ap[i, a] = p[a]
        _chain_step_cs(R, p, kinds[i], axes[i], cs[i, 0], cs[i, 1], fixed[i + 1])
    f = _distance_from(R, p, Rd, pd, sw)
    # B[i] = F_{i+1} Rot(q_{i+1}) ... F_n, built backwards; R, p are scratch from here on
    for a in range(4):
        for b in range(4):
            B[n - 1, a, b] = fixed[n, a, b]
    for i in range(n - 1, 0, -1):
        _load_transform(fixed[i], R, p)
        _chain_step_cs(R, p, kinds[i], axes[i], cs[i, 0], cs[i, 1], B[i])
        for a in range(3):
            for b in range(3):
                B[i - 1, a, b] = R[a, b]
            B[i - 1, a, 3] = p[a]
            B[i - 1, 3, a] = 0.0
        B[i - 1, 3, 3] = 1.0
    ch = math.cos(CENTRAL_STEP)
    sh = math.sin(CENTRAL_STEP)
    for i in range(n):
        fs = 0.0
        for sign in (1.0, -1.0):
            for a in range(3):
                for b in range(3):
                    R[a, b] = AR[i, a, b]
                p[a] = Ap[i, a]
            # cos and sin of q_i +- h by the addition theorems (rounding differences are ~1e-16)
            c = cs[i, 0] * ch - sign * cs[i, 1] * sh
            s = cs[i, 1] * ch + sign * cs[i, 0] * sh
            _chain_step_cs(R, p, kinds[i], axes[i], c, s, B[i])
            fs += sign * _distance_from(R, p, Rd, pd, sw)
        g[i] = fs / (2.0 * CENTRAL_STEP)
    return f


@njit(cache=True, error_model="numpy")
def objective(x, Rd, pd, sw, chain, central, g, ws):
    """d(x) and its gradient into ``g`` (analytic, or central differences when ``central``).

    ``ws`` is the scratch tuple of :func:`workspace`.
    """
    n = x.shape[0]
    R, p, J, r, f, A, S, Ap, AR, B, cs = ws
    if central:
        return _central_objective(x, Rd, pd, sw, chain, g, Ap, AR, B, R, p, cs)
    if sw[3] == sw[4] and sw[4] == sw[5]:
        # isotropic rotation weight: grad theta^2 = 2 J_w^T (R_des r), since r^T Jl^-1(r) = r^T
        forward_jacobian(x, chain, R, p, J)
        E3 = S[0]
        for i in range(3):
            for j in range(3):
                E3[i, j] = Rd[0, i] * R[0, j] + Rd[1, i] * R[1, j] + Rd[2, i] * R[2, j]
        log_map(E3, r)
        wr = sw[3] * sw[3]
        d = 0.0
        for k in range(3):
            wp = sw[k] * sw[k]
            f[k] = wp * (p[k] - pd[k])
            f[3 + k] = wr * (Rd[k, 0] * r[0] + Rd[k, 1] * r[1] + Rd[k, 2] * r[2])
            d += wp * (p[k] - pd[k]) ** 2 + wr * r[k] * r[k]
        for i in range(n):
            s = 0.0
            for k in range(6):
                s += J[k, i] * f[k]
            g[i] = 2.0 * s
        return d
    E = weighted_residual_ws(x, chain, Rd, pd, sw, R, p, J, r, f, A, S)
    for i in range(n):
        s = 0.0
        for k in range(6):
            s += A[k, i] * f[k]
        g[i] = 2.0 * s
    return 2.0 * E


@njit(cache=True, error_model="numpy")
def workspace(n):
    """Scratch arrays of :func:`objective` for an n-joint chain."""
    return (np.empty((3, 3)), np.empty(3), np.empty((6, n)), np.empty(3), np.empty(6), np.empty((6, n)),
            np.empty((3, 3, 3)), np.empty((n, 3)), np.empty((n, 3, 3)), np.empty((n, 4, 4)), np.empty((n, 2)))


# --- small dense linear algebra ----------------------------------------------------------------------------------
@njit(cache=True, error_model="numpy")
def _lu_factor(LU, piv, k):
    """In place LU factorisation of LU[:k, :k] with partial pivoting: the unit lower factor's multipliers below the
    diagonal, the upper factor on and above it; ``piv[i]`` is the original row of row i.
    """
    for i in range(k):
        piv[i] = i
    for j in range(k):
        p = j
        big = abs(LU[j, j])
        for i in range(j + 1, k):
            if abs(LU[i, j]) > big:
                big = abs(LU[i, j])
                p = i
        if p != j:
            for c in range(k):
                LU[j, c], LU[p, c] = LU[p, c], LU[j, c]
            piv[j], piv[p] = piv[p], piv[j]
        d = LU[j, j]
        for i in range(j + 1, k):
            m = LU[i, j] / d
            LU[i, j] = m
            if m != 0.0:
                for c in range(j + 1, k):
                    LU[i, c] -= m * LU[j, c]


@njit(cache=True, error_model="numpy")
def _lu_solve(LU, piv, rhs, x, k):
    """x[:k] = A^-1 rhs[:k] for the factorisation of :func:`_lu_factor`."""
    for i in range(k):
        s = rhs[piv[i]]
        for c in range(i):
            if LU[i, c] != 0.0:
                s -= LU[i, c] * x[c]
        x[i] = s
    for i in range(k - 1, -1, -1):
        s = x[i]
        for c in range(i + 1, k):
            s -= LU[i, c] * x[c]
        x[i] = s / LU[i, i]


@njit(cache=True, error_model="numpy")
def _inverse(A, k, out, LU, piv, e, x):
    """out[:k, :k] = inverse of A[:k, :k]: one LU factorisation, k substitutions (``e``, ``x``: scratch (k,))."""
    for i in range(k):
        for c in range(k):
            LU[i, c] = A[i, c]
    _lu_factor(LU, piv, k)
    for col in range(k):
        for i in range(k):
            e[i] = 1.0 if i == col else 0.0
        _lu_solve(LU, piv, e, x, k)
        for i in range(k):
            out[i, col] = x[i]


# --- the three steps of an iteration -------------------------------------------------------------------------------
@njit(cache=True, error_model="numpy")
def _cauchy_point(x, g, lo, hi, theta, W, M, k2, xc, c, t, order, d, p, Mc, Mp, wb, Mwb):
    """Generalised Cauchy point ``xc`` and ``c = W^T (xc - x)`` (the first ``k2`` entries)."""
    n = x.shape[0]
    for j in range(n):
        d[j] = -g[j]
        if g[j] == 0.0:
            t[j] = np.finfo(np.float64).max
        elif g[j] < 0.0:
            t[j] = (x[j] - hi[j]) / g[j]
        else:
            t[j] = (x[j] - lo[j]) / g[j]
    for j in range(n):  # stable insertion sort of the breakpoints (n is the number of joints)
        order[j] = j
    for j in range(1, n):
        o = order[j]
        i = j - 1
        while i >= 0 and t[order[i]] > t[o]:
            order[i + 1] = order[i]
            i -= 1
        order[i + 1] = o
    for j in range(n):
        xc[j] = x[j]
    for a in range(k2):
        s = 0.0
        for j in range(n):
            s += W[j, a] * d[j]
        p[a] = s
        c[a] = 0.0
    fp = 0.0
    for j in range(n):
        fp -= d[j] * d[j]
    pMp = 0.0
    for a in range(k2):
        s = 0.0
        for b in range(k2):
            s += M[a, b] * p[b]
        pMp += p[a] * s
    fpp = -theta * fp - pMp
    dt_min = -fp / fpp
    t_old = 0.0
    i = 0
    for j in range(n):
        i = j
        if t[order[j]] > 0.0:
            break
    b = order[i]
    tb = t[b]
    dt = tb
    while dt_min >= dt and i < n:
        if d[b] > 0.0:
            xc[b] = hi[b]
        elif d[b] < 0.0:
            xc[b] = lo[b]
        zb = xc[b] - x[b]
        for a in range(k2):
            c[a] += dt * p[a]
        gb = g[b]
        for a in range(k2):
            wb[a] = W[b, a]
        for a in range(k2):
            s1 = 0.0
            s2 = 0.0
            s3 = 0.0
            for e in range(k2):
                s1 += M[a, e] * c[e]
                s2 += M[a, e] * p[e]
                s3 += M[a, e] * wb[e]
            Mc[a] = s1
            Mp[a] = s2
            Mwb[a] = s3
        wMc = 0.0
        wMp = 0.0
        wMw = 0.0
        for a in range(k2):
            wMc += wb[a] * Mc[a]
            wMp += wb[a] * Mp[a]
            wMw += wb[a] * Mwb[a]
        fp += dt * fpp + gb * gb + theta * gb * zb - gb * wMc
        fpp += -theta * gb * gb - 2.0 * gb * wMp - gb * gb * wMw
        for a in range(k2):
            p[a] += gb * wb[a]
        d[b] = 0.0
        dt_min = -fp / fpp
        t_old = tb
        i += 1
        if i < n:
            b = order[i]
            tb = t[b]
            dt = tb - t_old
    dt_min = max(dt_min, 0.0)
    t_old += dt_min
    for ii in range(i, n):
        j = order[ii]
        xc[j] = x[j] + t_old * d[j]
    for a in range(k2):
        c[a] += dt_min * p[a]


@njit(cache=True, error_model="numpy")
def _subspace_minimum(xc, x, c, g, lo, hi, theta, W, M, k2, out, free, rr, Mc, v, N, Nscratch, col, du, piv):
    """The subspace minimum over the variables that are free at the Cauchy point, truncated into the box."""
    n = x.shape[0]
    nf = 0
    for i in range(n):
        if xc[i] != hi[i] and xc[i] != lo[i]:
            free[nf] = i
            nf += 1
    for a in range(k2):
        s = 0.0
        for e in range(k2):
            s += M[a, e] * c[e]
        Mc[a] = s
    for i in range(n):
        s = 0.0
        for a in range(k2):
            s += W[i, a] * Mc[a]
        rr[i] = g[i] + theta * (xc[i] - x[i]) - s
    # v = M (W_Z^T r), with W_Z the rows of W of the free variables
    for a in range(k2):
        s = 0.0
        for j in range(nf):
            s += W[free[j], a] * rr[free[j]]
        col[a] = s
    for a in range(k2):
        s = 0.0
        for e in range(k2):
            s += M[a, e] * col[e]
        v[a] = s
    # N = I - M (W_Z^T W_Z) / theta
    for a in range(k2):
        for e in range(k2):
            s = 0.0
            for j in range(nf):
                s += W[free[j], a] * W[free[j], e]
            Nscratch[a, e] = s / theta
    for a in range(k2):
        for e in range(k2):
            s = 0.0
            for h in range(k2):
                s += M[a, h] * Nscratch[h, e]
            N[a, e] = (1.0 if a == e else 0.0) - s
    if k2 > 0:
        _lu_factor(N, piv, k2)
        _lu_solve(N, piv, v, col, k2)  # col is free again
        for a in range(k2):
            v[a] = col[a]
    alpha = 1.0
    for j in range(nf):
        i = free[j]
        s = 0.0
        for a in range(k2):
            s += W[i, a] * v[a]
        du[j] = -rr[i] / theta - s / (theta * theta)
        if du[j] > 0.0:
            alpha = min(alpha, (hi[i] - xc[i]) / du[j])
        elif du[j] < 0.0:
            alpha = min(alpha, (lo[i] - xc[i]) / du[j])
    for i in range(n):
        out[i] = xc[i]
    for j in range(nf):
        out[free[j]] += alpha * du[j]


@njit(cache=True, error_model="numpy")
def _cstep(stx, fx, dx, sty, fy, dy, stp, fp, dp, brackt, stpmin, stpmax):
    """One safeguarded step of the More-Thuente search (the interval update of MINPACK's ``mcstep``).

    Returns (stx, fx, dx, sty, fy, dy, stp, brackt, info); info 0 means the inputs were inconsistent.
    """
    if ((brackt and (stp <= min(stx, sty) or stp >= max(stx, sty))) or dx * (stp - stx) >= 0.0
            or stpmax < stpmin):
        return stx, fx, dx, sty, fy, dy, stp, brackt, 0
    sgnd = dp * (dx / abs(dx))
    bound = False
    if fp > fx:
        info = 1
        bound = True
        theta = 3.0 * (fx - fp) / (stp - stx) + dx + dp
        s = max(theta, max(dx, dp))
        gamma = s * math.sqrt((theta / s) ** 2 - (dx / s) * (dp / s))
        if stp < stx:
            gamma = -gamma
        pp = (gamma - dx) + theta
        q = ((gamma - dx) + gamma) + dp
        r = pp / q
        stpc = stx + r * (stp - stx)
        stpq = stx + ((dx / ((fx - fp) / (stp - stx) + dx)) / 2.0) * (stp - stx)
        if abs(stpc - stx) < abs(stpq - stx):
            stpf = stpc
        else:
            stpf = stpc + (stpq - stpc) / 2.0
        brackt = True
    elif sgnd < 0.0:
        info = 2
        theta = 3.0 * (fx - fp) / (stp - stx) + dx + dp
        s = max(theta, max(dx, dp))
        gamma = s * math.sqrt((theta / s) ** 2 - (dx / s) * (dp / s))
        if stp > stx:
            gamma = -gamma
        pp = (gamma - dp) + theta
        q = ((gamma - dp) + gamma) + dx
        r = pp / q
        stpc = stp + r * (stx - stp)
        stpq = stp + (dp / (dp - dx)) * (stx - stp)
        if abs(stpc - stp) > abs(stpq - stp):
            stpf = stpc
        else:
            stpf = stpq
        brackt = True
    elif abs(dp) < abs(dx):
        info = 3
        bound = True
        theta = 3.0 * (fx - fp) / (stp - stx) + dx + dp
        s = max(theta, max(dx, dp))
        gamma = s * math.sqrt(max(0.0, (theta / s) ** 2 - (dx / s) * (dp / s)))
        if stp > stx:
            gamma = -gamma
        pp = (gamma - dp) + theta
        q = (gamma + (dx - dp)) + gamma
        r = pp / q
        if r < 0.0 and gamma != 0.0:
            stpc = stp + r * (stx - stp)
        elif stp > stx:
            stpc = stpmax
        else:
            stpc = stpmin
        stpq = stp + (dp / (dp - dx)) * (stx - stp)
        if brackt:
            stpf = stpc if abs(stp - stpc) < abs(stp - stpq) else stpq
        else:
            stpf = stpc if abs(stp - stpc) > abs(stp - stpq) else stpq
    else:
        info = 4
        if brackt:
            theta = 3.0 * (fp - fy) / (sty - stp) + dy + dp
            s = max(theta, max(dy, dp))
            gamma = s * math.sqrt((theta / s) ** 2 - (dy / s) * (dp / s))
            if stp > sty:
                gamma = -gamma
            pp = (gamma - dp) + theta
            q = ((gamma - dp) + gamma) + dy
            r = pp / q
            stpc = stp + r * (sty - stp)
            stpf = stpc
        elif stp > stx:
            stpf = stpmax
        else:
            stpf = stpmin
    if fp > fx:
        sty, fy, dy = stp, fp, dp
    else:
        if sgnd < 0.0:
            sty, fy, dy = stx, fx, dx
        stx, fx, dx = stp, fp, dp
    stpf = min(stpmax, stpf)
    stpf = max(stpmin, stpf)
    stp = stpf
    if brackt and bound:
        if sty > stx:
            stp = min(stx + 0.66 * (sty - stx), stp)
        else:
            stp = max(stx + 0.66 * (sty - stx), stp)
    return stx, fx, dx, sty, fy, dy, stp, brackt, info


@njit(cache=True, error_model="numpy")
def _line_search(x, f0, g0, s, Rd, pd, sw, chain, central, xt, gt, ws):
    """More-Thuente search along ``s`` from ``x`` (not bounded by the box), first step 1.

    Returns (step, evaluated, f): when ``evaluated``, ``xt`` holds x + step s, ``gt`` its gradient and ``f`` its
    value; without a descent direction the step is 1 and nothing is evaluated.
    """
    n = x.shape[0]
    xtol, ftol, gtol = 1e-15, 1e-4, 1e-2
    stpmin, stpmax, xtrapf, maxfev = 1e-15, 1e15, 4.0, 20
    stp = 1.0
    dginit = 0.0
    for i in range(n):
        dginit += g0[i] * s[i]
    if dginit >= 0.0:
        return stp, False, f0
    brackt = False
    stage1 = True
    infoc = 1
    nfev = 0
    finit = f0
    dgtest = ftol * dginit
    width = stpmax - stpmin
    width1 = 2.0 * width
    stx, fx, dgx = 0.0, finit, dginit
    sty, fy, dgy = 0.0, finit, dginit
    f = f0
    while True:
        if brackt:
            stmin, stmax = min(stx, sty), max(stx, sty)
        else:
            stmin, stmax = stx, stp + xtrapf * (stp - stx)
        stp = min(max(stp, stpmin), stpmax)
        if ((brackt and (stp <= stmin or stp >= stmax)) or nfev >= maxfev - 1 or infoc == 0
                or (brackt and stmax - stmin <= xtol * stmax)):
            stp = stx
        for i in range(n):
            xt[i] = x[i] + stp * s[i]
        f = objective(xt, Rd, pd, sw, chain, central, gt, ws)
        nfev += 1
        dg = 0.0
        for i in range(n):
            dg += gt[i] * s[i]
        ftest1 = finit + stp * dgtest
        info = 0
        if (brackt and (stp <= stmin or stp >= stmax)) or infoc == 0:
            info = 6
        if stp == stpmax and f <= ftest1 and dg <= dgtest:
            info = 5
        if stp == stpmin and (f > ftest1 or dg >= dgtest):
            info = 4
        if nfev >= maxfev:
            info = 3
        if brackt and stmax - stmin <= xtol * stmax:
            info = 2
        if f <= ftest1 and abs(dg) <= gtol * (-dginit):
            info = 1
        if info != 0:
            return stp, True, f
        if stage1 and f <= ftest1 and dg >= min(ftol, gtol) * dginit:
            stage1 = False
        if stage1 and f <= fx and f > ftest1:
            fm = f - stp * dgtest
            fxm = fx - stx * dgtest
            fym = fy - sty * dgtest
            dgm = dg - dgtest
            dgxm = dgx - dgtest
            dgym = dgy - dgtest
            stx, fxm, dgxm, sty, fym, dgym, stp, brackt, infoc = _cstep(stx, fxm, dgxm, sty, fym, dgym, stp, fm,
                                                                        dgm, brackt, stmin, stmax)
            fx = fxm + stx * dgtest
            fy = fym + sty * dgtest
            dgx = dgxm + dgtest
            dgy = dgym + dgtest
        else:
            stx, fx, dgx, sty, fy, dgy, stp, brackt, infoc = _cstep(stx, fx, dgx, sty, fy, dgy, stp, f, dg,
                                                                    brackt, stmin, stmax)
        if brackt:
            if abs(sty - stx) >= 0.66 * width1:
                stp = stx + 0.5 * (sty - stx)
            width1 = width
            width = abs(sty - stx)


# --- the solver ----------------------------------------------------------------------------------------------------
@njit(cache=True, error_model="numpy")
def _projected_gradient_norm(x, g, lo, hi):
    worst = 0.0
    for i in range(x.shape[0]):
        v = min(max(x[i] - g[i], lo[i]), hi[i]) - x[i]
        worst = max(worst, abs(v))
    return worst


class SolverWorkspace(NamedTuple):
    """The scratch arrays of :func:`minimize` for an n-joint chain with a history of m = :data:`HISTORY` pairs
    (allocated once by :func:`solver_workspace`, reused for every solve).

    Attributes
    ----------
    objective : tuple
        The scratch arrays of :func:`objective` (:func:`workspace`).
    S, Y : array, shape (n, m)
        The correction pairs: steps and gradient changes.
    W : array, shape (n, 2 m)
        [Y, theta S], the limited-memory matrix's columns.
    M, MM, scratch, N : array, shape (2 m, 2 m)
        The middle matrix, its factorisation and the Cauchy point's and subspace minimisation's scratch.
    vecs : array, shape (7, 2 m)
        Vectors of length 2 m: c, p, M c, M p, W^T b, M W^T b, v.
    nvec : array, shape (12, n)
        Vectors of length n, in this order: x_old, g_old, xc (the Cauchy point), t, d, rr, du, sm, g (the
        gradient), step, xt and gt (the line search's trial point and its gradient).
    order, free : int array, shape (n,)
        Breakpoint order and free variables.
    pivots : int array, shape (2 m,)
        LU pivots.
    column : array, shape (2 m,)
        One column of the middle matrix.
    """

    objective: tuple
    S: np.ndarray
    Y: np.ndarray
    W: np.ndarray
    M: np.ndarray
    MM: np.ndarray
    scratch: np.ndarray
    N: np.ndarray
    vecs: np.ndarray
    nvec: np.ndarray
    order: np.ndarray
    free: np.ndarray
    pivots: np.ndarray
    column: np.ndarray


@njit(cache=True, error_model="numpy")
def solver_workspace(n):
    """A :class:`SolverWorkspace` for an n-joint chain (allocate once, reuse for every solve)."""
    m = HISTORY
    return SolverWorkspace(workspace(n), np.zeros((n, m)), np.zeros((n, m)), np.zeros((n, 2 * m)),
                           np.zeros((2 * m, 2 * m)), np.zeros((2 * m, 2 * m)), np.zeros((2 * m, 2 * m)),
                           np.zeros((2 * m, 2 * m)), np.zeros((7, 2 * m)), np.zeros((12, n)),
                           np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64), np.zeros(2 * m, dtype=np.int64),
                           np.zeros(2 * m))


@njit(cache=True, error_model="numpy")
def minimize(x, lo, hi, Rd, pd, chain, lb, lw):
    """Minimise the weighted pose distance from ``x`` (overwritten with the result) within [lo, hi].

    ``lb`` is an :class:`LBFGSBSettings`, ``lw`` a :func:`solver_workspace`. Returns (iterations, d(x)).
    """
    sw, max_iter, central = lb
    n = x.shape[0]
    m = HISTORY
    ws, S, Y, W, M, MM, scratch, N, vecs, nvec, order, free, piv, col = lw  # a SolverWorkspace
    g = nvec[8]
    f = objective(x, Rd, pd, sw, chain, central, g, ws)
    x_old, g_old, xc, t, d, rr, du, sm = nvec[0], nvec[1], nvec[2], nvec[3], nvec[4], nvec[5], nvec[6], nvec[7]
    c, p, Mc, Mp, wb, Mwb, v = vecs[0], vecs[1], vecs[2], vecs[3], vecs[4], vecs[5], vecs[6]
    step, xt, gt = nvec[9], nvec[10], nvec[11]
    theta = 1.0
    k = 0  # correction pairs in the history
    it = 0
    while _projected_gradient_norm(x, g, lo, hi) >= PROJECTED_GRADIENT_TOLERANCE and it < max_iter:
        f_old = f
        for i in range(n):
            x_old[i] = x[i]
            g_old[i] = g[i]
        k2 = 2 * k
        _cauchy_point(x, g, lo, hi, theta, W, M, k2, xc, c, t, order, d, p, Mc, Mp, wb, Mwb)
        _subspace_minimum(xc, x, c, g, lo, hi, theta, W, M, k2, sm, free, rr, Mc, v, N, scratch, col, du, piv)
        for i in range(n):
            step[i] = sm[i] - x[i]
        rate, evaluated, f_new = _line_search(x, f, g, step, Rd, pd, sw, chain, central, xt, gt, ws)
        if evaluated:  # xt = x + rate (sm - x), the point the search evaluated last
            f = f_new
            for i in range(n):
                x[i] = xt[i]
                g[i] = gt[i]
        else:
            for i in range(n):
                x[i] = x[i] - rate * (x[i] - sm[i])
            f = objective(x, Rd, pd, sw, chain, central, g, ws)
        sy = 0.0
        yy = 0.0
        for i in range(n):
            yi = g[i] - g_old[i]
            si = x[i] - x_old[i]
            sy += si * yi
            yy += yi * yi
        if abs(sy) > 1e-7 * yy:
            if k < m:
                k += 1
            else:  # drop the oldest pair
                for j in range(m - 1):
                    for i in range(n):
                        S[i, j] = S[i, j + 1]
                        Y[i, j] = Y[i, j + 1]
            for i in range(n):
                Y[i, k - 1] = g[i] - g_old[i]
                S[i, k - 1] = x[i] - x_old[i]
            theta = yy / sy
            for i in range(n):
                for j in range(k):
                    W[i, j] = Y[i, j]
                    W[i, k + j] = theta * S[i, j]
            # M = [[-D, L^T], [L, theta S^T S]]^-1 with A = S^T Y, L its strictly lower part, D its diagonal
            for a in range(k):
                for b in range(k):
                    sty_ab = 0.0
                    sts_ab = 0.0
                    for i in range(n):
                        sty_ab += S[i, a] * Y[i, b]
                        sts_ab += S[i, a] * S[i, b]
                    MM[a, b] = -sty_ab if a == b else 0.0
                    MM[k + a, b] = sty_ab if a > b else 0.0  # L
                    MM[b, k + a] = sty_ab if a > b else 0.0  # L^T
                    MM[k + a, k + b] = theta * sts_ab
            _inverse(MM, 2 * k, M, scratch, piv, Mc, col)
        if abs(f_old - f) < DECREASE_TOLERANCE:
            break
        it += 1
    return it, f


@njit(cache=True, error_model="numpy")
def reference_ik(q_seed, lo, hi, Rd, pd, chain, lb, q, lw):
    """The reference's approximate-IK call: clip the seed into [lo, hi], minimise, apply the "stuck" workaround,
    clip the result. Writes the solution into ``q`` (``lb``: an :class:`LBFGSBSettings`, ``lw``: a
    :func:`solver_workspace`); returns the iterations
    summed over the solver runs.

    The workaround: when the solution equals the (unclipped) seed exactly, the target position is shifted by
    ``STUCK_SHIFT``, the solver runs again, and then once more from there on the original target.
    """
    n = q_seed.shape[0]
    clamp(q_seed, lo, hi, q)
    it, f = minimize(q, lo, hi, Rd, pd, chain, lb, lw)
    stuck = True
    for i in range(n):
        if q[i] != q_seed[i]:
            stuck = False
            break
    if stuck:
        shifted = np.empty(3)
        for k in range(3):
            shifted[k] = pd[k] + STUCK_SHIFT[k]
        it2, f = minimize(q, lo, hi, Rd, shifted, chain, lb, lw)
        it3, f = minimize(q, lo, hi, Rd, pd, chain, lb, lw)
        it += it2 + it3
    clamp(q, lo, hi, q)
    return it
