"""Dynamical movement primitives in the formulation of the reference experiments (bolero's C++ DMP before
October 2016), in joint space and in Cartesian space (3-D position DMP + quaternion DMP after Ude et al. 2014).

Notation: T is the execution time [s], dt the step [s], s the phase, y the position, z = T * yd the scaled
velocity, g the goal, y0 the start.

* Canonical system: n_phases = int(T / dt + 0.5) + 1 (101 for T = 1 s, dt = 0.01 s);
  alpha_cs = (1 - 0.01 ** (1 / (n_phases - 1))) * (n_phases - 1); b = 1 - alpha_cs * dt / T;
  s(t) = b ** (t / dt) = 0.01 ** (t / T), and t(s) = dt * ln(s) / ln(b).
* Forcing term: 50 normalised RBFs per dimension with centres c_i = s(i T / 49), widths
  h_i = -ln(0.8) / (c_{i+1} - c_i)^2 (h_49 = h_48), f(s) = s * sum_i w_i psi_i(s) / sum_i psi_i(s),
  psi_i(s) = exp(-h_i (s - c_i)^2).
* Moving goal: a fifth-order polynomial from (y0, 0, 0) at t = 0 to (g, 0, 0) at t = T, constant afterwards.
* Transformation system (alpha = 25, beta = 6.25):
  zd = [alpha (beta (g_t - y) + T gd_t - z) + T^2 gdd_t + f(s)] / T, integrated with explicit Euler in 4
  sub-steps of dt / 4 (z <- z + zd h, y <- y + z_old / T * h); the phase and the polynomial time of a sub-step
  are those at its start.
* Quaternion DMP (one Euler step of dt per step, eta the scaled angular velocity):
  etad = [alpha (beta * 2 log(q_g * conj(q)) - eta) + f_rot(s)] / T; q <- exp(dt / 2 * eta / T) * q;
  eta <- eta + etad * dt, with log(q) = acos(w) * v / |v| (so 2 log is the rotation vector).
* Step schedule: the first step after a reset returns its input unchanged; then n_phases - 1 = 100 real steps
  follow, so an episode has 101 outputs.
* Closed loop: the measured position (and orientation) replaces the DMP's y (and q) before every step; z and eta
  are internal.
* Weights are dimension-major: ``weights[d * 50 + i]`` is RBF i of dimension d. Cartesian: dimensions x, y, z,
  then the three rotation dimensions (150 position + 150 rotation weights).
"""
from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from ._dmp_kernels import ALPHA, BETA, SUB_STEPS, DMPTables, position_step, quaternion_step
from ._validation import check_pose, check_positive, check_vector, check_weights
from .rotations import quaternion_log, quaternion_multiply

__all__ = ["ALPHA", "BETA", "DMP", "N_FEATURES", "CartesianDMP", "DMPConstants", "WeightedPrimitive", "dmp_constants"]

#: RBFs per dimension of the reference experiments.
N_FEATURES = 50
#: Overlap of neighbouring RBFs (their widths follow from it).
OVERLAP = 0.8
#: Phase at t = T.
FINAL_PHASE = 0.01


class DMPConstants:
    """Phase and RBF constants for one (execution_time, dt, n_features).

    Attributes
    ----------
    execution_time, dt : float
        T and the step [s].
    n_phases : int
        Number of outputs of an episode (first output = start).
    b : float
        Phase decay per step.
    centers, widths : array, shape (n_features,)
        RBF centres (in phase) and widths.
    substep_phases, substep_times : array, shape (n_phases - 1, 4)
        Phase and time at the start of each integration sub-step of each real step.
    activations : array, shape (n_phases - 1, 4, n_features)
        ``s * psi(s) / sum psi(s)`` at those phases.
    goal_basis : array, shape (n_phases - 1, 4, 3)
        Fifth-order moving-goal factors at those times: ``g_t = y0 + (g - y0) * B[..., 0]``,
        ``gd_t = (g - y0) * B[..., 1]``, ``gdd_t = (g - y0) * B[..., 2]``.
    tables : DMPTables
        The same as the one tuple the compiled episode kernels take.
    """

    def __init__(self, execution_time, dt, n_features=N_FEATURES):
        self.execution_time = check_positive(execution_time, "execution_time")
        self.dt = check_positive(dt, "dt")
        if self.dt > self.execution_time:
            raise ValueError(f"Expected dt <= execution_time, got dt={dt}, execution_time={execution_time}")
        n_features = int(n_features)
        if n_features < 2:
            raise ValueError(f"Expected n_features >= 2, got {n_features}")
        self.n_features = n_features
        self.n_phases = int(self.execution_time / self.dt + 0.5) + 1
        alpha_cs = (1.0 - FINAL_PHASE ** (1.0 / (self.n_phases - 1))) * (self.n_phases - 1)
        self.b = 1.0 - alpha_cs * self.dt / self.execution_time
        times = np.arange(n_features) * self.execution_time / (n_features - 1)
        self.centers = self.b ** (times / self.dt)
        widths = np.empty(n_features)
        widths[:-1] = -np.log(OVERLAP) / np.diff(self.centers) ** 2
        widths[-1] = widths[-2]
        self.widths = widths
        # The phase does not depend on the state, so every sub-step's phase, time, activations and moving-goal
        # basis are computed once. Sub-step j of step k starts at phase s; its time is t(s) and the next phase
        # is s(t + h), as in the reference integrator.
        h = self.dt / SUB_STEPS
        log_b = math.log(self.b)
        n = self.n_phases - 1
        self.substep_phases = np.empty((n, SUB_STEPS))
        self.substep_times = np.empty((n, SUB_STEPS))
        s = 1.0
        for k in range(n):
            for j in range(SUB_STEPS):
                t = self.dt * math.log(s) / log_b
                self.substep_phases[k, j] = s
                self.substep_times[k, j] = t
                s = self.b ** ((t + h) / self.dt)
        self.activations = self.activations_at(self.substep_phases.ravel()).reshape(n, SUB_STEPS, n_features)
        T = self.execution_time
        tau = self.substep_times / T
        basis = np.empty((n, SUB_STEPS, 3))
        basis[..., 0] = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
        basis[..., 1] = tau**2 * (30.0 - 60.0 * tau + 30.0 * tau**2) / T
        basis[..., 2] = tau * (60.0 - 180.0 * tau + 120.0 * tau**2) / (T * T)
        basis[self.substep_times >= T] = (1.0, 0.0, 0.0)  # the moving goal rests at g after T
        self.goal_basis = basis
        self.tables = DMPTables(self.activations, self.goal_basis, self.execution_time, self.dt, self.n_phases)

    def phase(self, t):
        """Phase s at time t [s]."""
        return self.b ** (np.asarray(t) / self.dt)

    def activations_at(self, s):
        """Normalised activations times phase, ``s * psi(s) / sum psi(s)``: shape (len(s), n_features)."""
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        psi = np.exp(-self.widths * (s[:, None] - self.centers) ** 2)
        return s[:, None] * psi / psi.sum(axis=1, keepdims=True)


_CONSTANTS: dict[tuple, DMPConstants] = {}


def dmp_constants(execution_time, dt, n_features=N_FEATURES):
    """Cached :class:`DMPConstants`."""
    key = (float(execution_time), float(dt), int(n_features))
    if key not in _CONSTANTS:
        _CONSTANTS[key] = DMPConstants(*key)
    return _CONSTANTS[key]


class WeightedPrimitive:
    """What every DMP of this module shares: the forcing-term weights and the step schedule.

    A subclass sets ``constants`` (:class:`DMPConstants`), ``weight_dims`` (the rows of the weight matrix) and
    ``weights`` (flat, row-major, ``weight_dims * n_features``) and defines ``reset`` and ``step``.
    """

    constants: DMPConstants
    weight_dims: int
    weights: np.ndarray
    _n_steps: int

    @property
    def n_weights(self) -> int:
        """Number of weights (weight_dims * n_features)."""
        return self.weights.size

    def set_weights(self, weights: ArrayLike) -> None:
        """Set the flat weight vector (row-major: ``weight_dims`` blocks of n_features RBF weights)."""
        self.weights = check_weights(weights, self.weight_dims, self.constants.n_features).ravel().copy()

    def can_step(self) -> bool:
        """True until the episode's n_phases outputs have been produced."""
        return self._n_steps < self.constants.n_phases


class DMP(WeightedPrimitive):
    """Position DMP for n_dims dimensions (joint space, or the translation of a Cartesian DMP).

    Parameters
    ----------
    n_dims : int
        Number of dimensions.
    execution_time : float, optional (default: 1.0)
        T [s].
    dt : float, optional (default: 0.01)
        Step [s].
    n_features : int, optional (default: 50)
        RBFs per dimension.

    Attributes
    ----------
    weights : array, shape (n_dims * n_features,)
        Dimension-major forcing-term weights.
    start, goal : array, shape (n_dims,)
        Start y0 of the moving goal and goal g. ``start`` may be None: then the first measured position is used.
    """

    def __init__(self, n_dims: int, execution_time: float = 1.0, dt: float = 0.01,
                 n_features: int = N_FEATURES) -> None:
        self.n_dims = self.weight_dims = int(n_dims)
        self.constants = dmp_constants(execution_time, dt, n_features)
        self.weights = np.zeros(self.n_dims * self.constants.n_features)
        self.start = None
        self.goal = np.zeros(self.n_dims)
        self.reset()

    def configure(self, start: ArrayLike | None = None, goal: ArrayLike | None = None) -> None:
        """Set the start (None: the first measured position) and the goal."""
        if start is not None:
            self.start = _check_state(start, self.n_dims, "start")
        if goal is not None:
            self.goal = _check_state(goal, self.n_dims, "goal")

    def reset(self) -> None:
        """Restart the schedule: the next :meth:`step` returns its input unchanged."""
        self._n_steps = 0
        self._z = np.zeros(self.n_dims)
        self._y0: np.ndarray | None = None

    def step(self, y: ArrayLike) -> np.ndarray:
        """Advance one step from the measured position ``y`` (n_dims,) and return the desired position."""
        return self._step(_check_state(y, self.n_dims, "y").copy())

    def _step(self, y: np.ndarray) -> np.ndarray:
        if not self.can_step():
            raise RuntimeError("The DMP episode is over; call reset() first")
        if self._n_steps == 0:
            self._y0 = y.copy() if self.start is None else self.start.copy()
        else:
            c = self.constants
            w = self.weights.reshape(self.n_dims, c.n_features)
            position_step(y, self._z, self._n_steps, self._y0, self.goal, w, c.activations, c.goal_basis,
                          c.execution_time, c.dt, np.empty(self.n_dims))
        self._n_steps += 1
        return y

    def open_loop(self, start: ArrayLike | None = None) -> np.ndarray:
        """Roll the DMP out on its own output: positions of shape (n_phases, n_dims)."""
        start = self.start if start is None else _check_state(start, self.n_dims, "start")
        if start is None:
            raise ValueError("Expected a start position (configure(start=...) or open_loop(start))")
        self.reset()
        Y = [self.step(start)]
        while self.can_step():
            Y.append(self.step(Y[-1]))
        self.reset()
        return np.array(Y)

    def imitate(self, Y: ArrayLike, regularization: float = 1e-8) -> None:
        """Learn weights, start and goal from a demonstration sampled every dt.

        The rollout of a position DMP on its own output is affine in the weights, ``Y(w) = Y(0) + M w`` per
        dimension, with the same (n_phases, n_features) matrix M for every dimension. The weights are the
        regularised least-squares fit of the demonstration through exactly this discrete integrator (not of
        forces estimated by finite differences), so the reproduction error is what 50 RBFs can express.

        Parameters
        ----------
        Y : array-like, shape (n_phases, n_dims)
            Demonstrated positions at t = 0, dt, ..., T.
        regularization : float, optional (default: 1e-8)
            Ridge coefficient, relative to the mean diagonal of M^T M.
        """
        c = self.constants
        Y = np.asarray(Y, dtype=np.float64)
        if Y.shape != (c.n_phases, self.n_dims) or not np.all(np.isfinite(Y)):
            raise ValueError(f"Expected a finite demonstration with shape ({c.n_phases}, {self.n_dims}), "
                             f"got shape {Y.shape}")
        regularization = check_positive(regularization, "regularization", allow_zero=True)
        M = _weight_response(c)
        base = _open_loop_kernel(Y[0], Y[-1], np.zeros((self.n_dims, c.n_features)), c)
        A = M.T @ M
        A += regularization * np.mean(np.diag(A)) * np.eye(c.n_features)
        self.weights = np.linalg.solve(A, M.T @ (Y - base)).T.ravel()
        self.start = Y[0].copy()
        self.goal = Y[-1].copy()


def _open_loop_kernel(y0, g, W, c):
    """Open-loop positions (n_phases, n_dims) of a position DMP with weights W (n_dims, n_features)."""
    n_dims = W.shape[0]
    y = np.array(y0, dtype=np.float64)
    z = np.zeros(n_dims)
    f = np.empty(n_dims)
    Y = np.empty((c.n_phases, n_dims))
    Y[0] = y
    y0 = np.asarray(y0, dtype=np.float64)
    g = np.asarray(g, dtype=np.float64)
    W = np.ascontiguousarray(W)
    for t in range(1, c.n_phases):
        position_step(y, z, t, y0, g, W, c.activations, c.goal_basis, c.execution_time, c.dt, f)
        Y[t] = y
    return Y


_RESPONSES: dict[tuple, np.ndarray] = {}


def _weight_response(c):
    """M (n_phases, n_features): the open-loop trajectory of a 1-D DMP (y0 = g = 0) per unit weight."""
    key = (c.execution_time, c.dt, c.n_features)
    if key not in _RESPONSES:
        # weights = identity: dimension j of this n_features-dimensional DMP responds to unit weight j alone
        zeros = np.zeros(c.n_features)
        _RESPONSES[key] = _open_loop_kernel(zeros, zeros, np.eye(c.n_features), c)
    return _RESPONSES[key]


class CartesianDMP(WeightedPrimitive):
    """Cartesian DMP: a 3-D position DMP and a quaternion DMP sharing one phase.

    Poses are (x, y, z, qw, qx, qy, qz). The weight vector has 6 * n_features entries: x, y, z, then the three
    rotation dimensions, each block of n_features RBFs.
    """

    weight_dims = 6

    def __init__(self, execution_time: float = 1.0, dt: float = 0.01, n_features: int = N_FEATURES) -> None:
        self.constants = dmp_constants(execution_time, dt, n_features)
        self.weights = np.zeros(6 * self.constants.n_features)
        self.start = np.array([0, 0, 0, 1.0, 0, 0, 0])
        self.goal = np.array([0, 0, 0, 1.0, 0, 0, 0])
        self.reset()

    def configure(self, start: ArrayLike | None = None, goal: ArrayLike | None = None) -> None:
        """Set start and goal poses (x, y, z, qw, qx, qy, qz); quaternions are normalised."""
        if start is not None:
            self.start = check_pose(start, "start")
        if goal is not None:
            self.goal = check_pose(goal, "goal")

    def reset(self) -> None:
        """Restart the schedule: the next :meth:`step` returns its input unchanged."""
        self._n_steps = 0
        self._z = np.zeros(3)
        self._eta = np.zeros(3)

    def step(self, pose: ArrayLike) -> np.ndarray:
        """Advance one step from the measured pose (7,) and return the desired pose."""
        return self._step(check_pose(pose, "pose"))

    def _step(self, pose: np.ndarray) -> np.ndarray:
        if not self.can_step():
            raise RuntimeError("The DMP episode is over; call reset() first")
        out = pose.copy()
        if self._n_steps > 0:
            c = self.constants
            w = self.weights.reshape(6, c.n_features)
            y = pose[:3].copy()
            k = self._n_steps
            position_step(y, self._z, k, self.start[:3], self.goal[:3], w[:3], c.activations, c.goal_basis,
                          c.execution_time, c.dt, np.empty(3))
            out[:3] = y
            quaternion_step(pose[3:], self._eta, c.activations[k - 1, 0], self.goal[3:],
                            np.ascontiguousarray(w[3:]), c.execution_time, c.dt, out[3:])
        self._n_steps += 1
        return out

    def open_loop(self) -> np.ndarray:
        """Roll out on its own output from ``start``: poses of shape (n_phases, 7)."""
        self.reset()
        P = [self.step(self.start)]
        while self.can_step():
            P.append(self.step(P[-1]))
        self.reset()
        return np.array(P)

    def imitate(self, P: ArrayLike, regularization: float = 1e-8) -> None:
        """Learn weights, start and goal from a demonstrated pose trajectory sampled every dt.

        The position part is fitted as in :meth:`DMP.imitate`; the rotation part inverts the discrete quaternion
        step on the demonstration to get the forces, then fits them by regularised least squares.

        Parameters
        ----------
        P : array-like, shape (n_phases, 7)
            Demonstrated poses (x, y, z, qw, qx, qy, qz) at t = 0, dt, ..., T.
        regularization : float, optional (default: 1e-8)
            Ridge coefficient, relative to the mean diagonal of the normal equations.
        """
        c = self.constants
        P = np.asarray(P, dtype=np.float64)
        if P.shape != (c.n_phases, 7) or not np.all(np.isfinite(P)):
            raise ValueError(f"Expected a finite pose demonstration with shape ({c.n_phases}, 7), "
                             f"got shape {P.shape}")
        pos = DMP(3, c.execution_time, c.dt, c.n_features)
        pos.imitate(P[:, :3], regularization)
        Q = P[:, 3:] / np.linalg.norm(P[:, 3:], axis=1, keepdims=True)
        for i in range(1, len(Q)):  # make the demonstration sign-continuous
            if Q[i] @ Q[i - 1] < 0:
                Q[i] = -Q[i]
        g = Q[-1]
        T, dt, N = c.execution_time, c.dt, c.n_phases
        # Invert the discrete rotation step on the demonstration: step k (1..N-1) maps Q[k-1] to
        # exp(dt / 2 * eta_k / T) * Q[k-1] with eta_1 = 0, so eta_k = 2 T log(Q[k] conj(Q[k-1])) / dt for k >= 2;
        # the force of step k (phase s((k-1) dt)) makes eta_{k+1} follow, and the demonstration ends at rest.
        eta = np.zeros((N + 1, 3))
        for k in range(2, N):
            eta[k] = 2.0 * T * _qlog(_qmul(Q[k], _qconj(Q[k - 1]))) / dt
        F = np.empty((N - 1, 3))
        for k in range(1, N):
            err = 2.0 * _qlog(_qmul(g, _qconj(Q[k - 1])))
            F[k - 1] = T * (eta[k + 1] - eta[k]) / dt - ALPHA * (BETA * err - eta[k])
        X = c.activations[:, 0, :]  # phase at the start of each step
        A = X.T @ X
        A += regularization * np.mean(np.diag(A)) * np.eye(c.n_features)
        rot = np.linalg.solve(A, X.T @ F).T
        self.weights = np.concatenate([pos.weights, rot.ravel()])
        self.start = np.r_[P[0, :3], Q[0]]
        self.goal = np.r_[P[-1, :3], g]


def _qmul(a, b):
    out = np.empty(4)
    quaternion_multiply(np.ascontiguousarray(a), np.ascontiguousarray(b), out)
    return out


def _qconj(q):
    return np.array([q[0], -q[1], -q[2], -q[3]])


def _qlog(q):
    out = np.empty(3)
    quaternion_log(np.ascontiguousarray(q), out)
    return out


def _check_state(y, n, name):
    return check_vector(y, n, name)
