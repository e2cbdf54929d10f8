"""Compiled steps of the DMPs of :mod:`approxik.dmp`: the forcing term, a position DMP step (4 Euler sub-steps) and a
quaternion DMP step. The episode kernels of :mod:`approxik.policies` call them from their closed loops; the classes
of :mod:`approxik.dmp` call them from Python.
"""
from typing import NamedTuple

import numpy as np
from numba import njit

from .rotations import quaternion_exp, quaternion_log, quaternion_multiply

#: Gains of the transformation system.
ALPHA = 25.0
BETA = 6.25
#: Explicit-Euler sub-steps per step of a position DMP.
SUB_STEPS = 4


class DMPTables(NamedTuple):
    """The pre-computed constants a compiled episode needs (see :class:`approxik.dmp.DMPConstants`).

    Attributes
    ----------
    activations : array, shape (n_phases - 1, 4, n_features)
    goal_basis : array, shape (n_phases - 1, 4, 3)
    execution_time, dt : float
        T and the step [s].
    n_phases : int
        Outputs of an episode.
    """

    activations: np.ndarray
    goal_basis: np.ndarray
    execution_time: float
    dt: float
    n_phases: int


@njit(cache=True)
def forcing_term(activation, weights, out):
    """``out[d] = sum_i w[d, i] * activation[i]`` with ``activation = s * psi(s) / sum psi(s)`` (n_features,)."""
    n_dims, n_features = weights.shape
    for d in range(n_dims):
        acc = 0.0
        for i in range(n_features):
            acc += weights[d, i] * activation[i]
        out[d] = acc


@njit(cache=True)
def position_step(y, z, k, y0, g, weights, activations, goal_basis, T, dt, f):
    """Real step ``k`` (1-based) of a position DMP: 4 explicit-Euler sub-steps in place on ``y`` and ``z``.

    Parameters
    ----------
    y, z : array, shape (n_dims,)
        Position (replaced by the measurement before the call) and scaled velocity T * yd.
    k : int
        Step index, 1 <= k < n_phases.
    y0, g : array, shape (n_dims,)
        Start and goal of the moving goal.
    weights : array, shape (n_dims, n_features)
    activations : array, shape (n_phases - 1, 4, n_features)
        Pre-computed ``s * psi(s) / sum psi(s)`` at the start of every sub-step
        (:attr:`DMPConstants.activations`).
    goal_basis : array, shape (n_phases - 1, 4, 3)
        Pre-computed moving-goal basis (position, velocity, acceleration factors of g - y0).
    f : array, shape (n_dims,)
        Scratch.
    """
    n_dims = y.shape[0]
    h = dt / SUB_STEPS
    for j in range(SUB_STEPS):
        forcing_term(activations[k - 1, j], weights, f)
        b0 = goal_basis[k - 1, j, 0]
        b1 = goal_basis[k - 1, j, 1]
        b2 = goal_basis[k - 1, j, 2]
        for d in range(n_dims):
            a = g[d] - y0[d]
            gt = y0[d] + a * b0
            zd = (ALPHA * (BETA * (gt - y[d]) + T * (a * b1) - z[d]) + T * T * (a * b2) + f[d]) / T
            z_old = z[d]
            z[d] = z_old + zd * h
            y[d] = y[d] + z_old / T * h


@njit(cache=True)
def quaternion_step(q, eta, activation, q_goal, weights, T, dt, out):
    """One quaternion-DMP Euler step from the (measured, unit) quaternion ``q``; ``eta`` updated in place.

    ``activation`` (n_features,) is that of the phase at the start of the step. ``q`` is first flipped into the
    goal's hemisphere (the log error is sign sensitive). The new orientation is written into ``out`` (4,).
    """
    sign = 1.0
    if q[0] * q_goal[0] + q[1] * q_goal[1] + q[2] * q_goal[2] + q[3] * q_goal[3] < 0.0:
        sign = -1.0
    qc = np.empty(4)
    conj = np.empty(4)
    for k in range(4):
        qc[k] = sign * q[k]
        conj[k] = -qc[k] if k > 0 else qc[k]
    err = np.empty(4)
    quaternion_multiply(q_goal, conj, err)
    log = np.empty(3)
    quaternion_log(err, log)
    f = np.empty(3)
    forcing_term(activation, weights, f)
    v = np.empty(3)
    for k in range(3):
        v[k] = dt / 2.0 * eta[k] / T
    rot = np.empty(4)
    quaternion_exp(v, rot)
    quaternion_multiply(rot, qc, out)
    for k in range(3):
        etad = (ALPHA * (BETA * 2.0 * log[k] - eta[k]) + f[k]) / T
        eta[k] += etad * dt
