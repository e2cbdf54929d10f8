r"""Inverse kinematics: the approximate (weighted, closest-pose) IK and the exact (pseudo-inverse) baseline.

:class:`ApproximateIK` minimises the weighted pose distance of the paper,

.. math:: d(q) = w_{pos} \lVert p(q) - p_{des} \rVert^2 + w_{rot} \, \theta(q)^2,

where :math:`\theta \in [0, \pi]` is the angle between the achieved and the desired orientation
(:math:`\min(\theta', 2\pi - \theta')` with :math:`\theta' = 2 \arccos \langle q_{cur}, q_{des} \rangle`),
subject to the joint limits. It never fails: for an unreachable target it returns the closest reachable pose in
this metric. :class:`ExactIK` is the "exact" IK of the reference experiments (KDL's Newton-Raphson with a
truncated-SVD pseudo-inverse and joint clamping); it reports failure and leaves the decision to the caller.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, NamedTuple, Protocol

import numpy as np
from numpy.typing import ArrayLike

from . import _ik_kernels, _lbfgsb
from ._ik_kernels import IK_EXACT, IK_LBFGSB, IK_LM, LMSettings, NRSettings
from ._lbfgsb import LBFGSBSettings
from ._validation import check_pose, check_positive, check_vector
from .robot import Robot
from .rotations import matrix_from_quaternion

__all__ = ["LBFGSB", "LM", "METHODS", "ApproximateIK", "EpisodeSolver", "ExactIK", "IKResult", "IKSolver",
           "ScipyLBFGSB"]

#: Iteration cap of the reference's approximate IK (``maxiter`` of its L-BFGS-B).
REFERENCE_MAX_ITER = 100000


def _check_max_iter(max_iter):
    if isinstance(max_iter, bool) or int(max_iter) != max_iter or max_iter < 1:
        raise ValueError(f"Expected max_iter as an integer >= 1, got {max_iter!r}")
    return int(max_iter)


@dataclass(frozen=True)
class LM:
    """The approximate IK's damped least squares / Levenberg-Marquardt (compiled), with an active set for the
    joint limits: the precise closest pose, to the solver's ``position_tolerance`` / ``rotation_tolerance``.

    Attributes
    ----------
    max_iter : int (default: 100)
        Iterations per start.
    """

    max_iter: int = 100
    name: ClassVar[str] = "lm"

    def __post_init__(self):
        object.__setattr__(self, "max_iter", _check_max_iter(self.max_iter))


@dataclass(frozen=True)
class LBFGSB:
    """The reference experiments' optimiser (cppoptlib's bounded L-BFGS-B, compiled, see
    :mod:`approxik._lbfgsb`): stops on the weighted objective (projected gradient < 1e-4, decrease < 1e-8), so with
    a small ``rotation_weight`` it leaves some orientation error and moves the joints less; the seed and the result
    are clipped into the limits and a start where it does not move is retried with the target shifted by 1 mm, as
    in the reference. The IK of the ``cartesian-approx`` policy space.

    Attributes
    ----------
    max_iter : int (default: the reference's 100000)
        Iteration cap per start (its stopping rules end a solve after tens).
    gradient : {"analytic", "central"} (default: "analytic")
        Gradient of d(q): analytic (one FK + Jacobian per evaluation) or the reference's central differences
        (h = 2.2204e-6, 2 n FK per evaluation; isotropic rotation weights only). Both give the same solutions to
        about 1e-9 rad; analytic is 2-4 times faster.
    """

    max_iter: int = REFERENCE_MAX_ITER
    gradient: str = "analytic"
    name: ClassVar[str] = "lbfgsb"

    def __post_init__(self):
        object.__setattr__(self, "max_iter", _check_max_iter(self.max_iter))
        if self.gradient not in ("analytic", "central"):
            raise ValueError(f"Expected gradient 'analytic' or 'central', got {self.gradient!r}")


@dataclass(frozen=True)
class ScipyLBFGSB:
    """scipy's L-BFGS-B on d(q) with the analytic gradient: another implementation of the reference's method (on
    this package's compiled kinematics), the oracle of the tests. Not available inside the compiled episodes.

    Attributes
    ----------
    max_iter : int (default: 100)
        Iteration cap per start (times 10: scipy counts iterations differently).
    gradient_tolerance, function_tolerance : float (default: 1e-4, 1e-8)
        scipy's ``gtol`` and ``ftol``: the reference's two stopping rules.
    """

    max_iter: int = 100
    gradient_tolerance: float = 1e-4
    function_tolerance: float = 1e-8
    name: ClassVar[str] = "scipy"

    def __post_init__(self):
        object.__setattr__(self, "max_iter", _check_max_iter(self.max_iter))
        object.__setattr__(self, "gradient_tolerance", check_positive(self.gradient_tolerance,
                                                                      "gradient_tolerance"))
        object.__setattr__(self, "function_tolerance", check_positive(self.function_tolerance,
                                                                      "function_tolerance"))


#: The approximate IK's methods by name, each with its default settings.
METHOD_SETTINGS = {cls.name: cls for cls in (LM, LBFGSB, ScipyLBFGSB)}
#: Names of the approximate IK's methods.
METHODS = tuple(METHOD_SETTINGS)


class EpisodeSolver(NamedTuple):
    """An IK as the compiled Cartesian episode takes it: the method (``IK_LM``, ``IK_LBFGSB`` or ``IK_EXACT``),
    whether a command that does not reach its target is still executed (the solver's acceptance rule), and the
    settings of each method (placeholders of the same types for the methods it does not use).
    """

    method: int
    accept_unreached: bool
    lm: LMSettings
    lb: LBFGSBSettings
    nr: NRSettings


class IKSolver(Protocol):
    """What the policies need of an IK: :class:`ApproximateIK` and :class:`ExactIK` are the two of this package.

    Attributes
    ----------
    robot : approxik.robot.Robot
    kind : {"approximate", "exact"}
        The IK of a policy space it serves (:attr:`approxik.policies.PolicySpace.ik`).
    accept_unreached : bool
        The closed loop's acceptance rule: whether a result that does not reach its target is executed (the
        approximate IK: yes, it is the closest reachable pose; the exact IK: no, the previous command holds).
    """

    kind: ClassVar[str]
    accept_unreached: ClassVar[bool]

    @property
    def robot(self) -> Robot:
        """The kinematic chain."""

    def solve(self, pose: ArrayLike, q_seed: ArrayLike) -> IKResult:
        """Joint angles for ``pose`` (7,) from ``q_seed`` (n_joints,)."""

    def accepts(self, result: IKResult) -> bool:
        """Whether the closed loop executes ``result`` (``accept_unreached`` or a reached target)."""

    def episode_solver(self) -> EpisodeSolver:
        """The solver with its acceptance rule as the compiled Cartesian episode takes it."""
# placeholders of the compiled episode's solver tuple for the methods a solver does not use (same types)
_UNUSED_LM = LMSettings(np.ones(6), 1e-5, 1e-5, 1)
_UNUSED_LB = LBFGSBSettings(np.ones(6), 1, False)
_UNUSED_NR = NRSettings(1e-5, 1)


@dataclass(slots=True)
class IKResult:
    """Outcome of one IK solve.

    Attributes
    ----------
    q : array, shape (n_joints,)
        Joint angles [rad], always within the joint limits.
    success : bool
        The target was reached within the solver's tolerance. The approximate IK returns its closest pose
        either way; the exact IK returns its last Newton iterate on failure.
    position_error : float
        Distance between achieved and desired position [m].
    rotation_error : float
        Angle between achieved and desired orientation [rad], in [0, pi].
    iterations : int
        Iterations spent (summed over restarts).
    distance : float
        Weighted pose distance d (the approximate IK's objective; w_pos = w_rot = 1 for the exact IK).
    """

    q: np.ndarray
    success: bool
    position_error: float
    rotation_error: float
    iterations: int
    distance: float


def _target(pose):
    pose = check_pose(pose)
    Rd = np.empty((3, 3))
    matrix_from_quaternion(pose[3:], Rd)
    return Rd, np.ascontiguousarray(pose[:3])


def _as_inputs(pose, q, n):
    """Cheap shape/type check on the common path; values are checked in the kernel (see ``_raise_bad``)."""
    if not (type(pose) is np.ndarray and pose.dtype == np.float64 and pose.shape == (7,)
            and pose.flags.c_contiguous):
        pose = check_pose(pose)
    if not (type(q) is np.ndarray and q.dtype == np.float64 and q.shape == (n,) and q.flags.c_contiguous):
        q = check_vector(q, n, "q_seed")
    return pose, q


def _raise_bad(pose, q, n):
    """Raise the ValueError describing why the kernel refused ``pose`` or ``q``."""
    check_pose(pose)
    check_vector(q, n, "q_seed")
    raise AssertionError("inputs were refused but pass the checks")  # pragma: no cover


class ApproximateIK:
    """Approximate IK: minimise the weighted pose distance within the joint limits.

    Parameters
    ----------
    robot : Robot
        The kinematic chain.
    position_weight : float, optional (default: 1.0)
        w_pos [1/m^2].
    rotation_weight : float, optional (default: 0.001)
        w_rot [1/rad^2]. With the defaults (those of the reference experiments) 1 rad^2 of squared rotation error
        costs as much as (0.0316 m)^2 of position error.
    dof_weights : array-like, shape (6,), optional
        Per-axis weights replacing ``position_weight`` and ``rotation_weight``: x, y, z position error in base
        axes and the rotation error about the x, y, z axes of the *target* frame. A zero weight leaves that axis
        free (for example rotation about the tool axis of a symmetric tool).
    method : {"lm", "lbfgsb", "scipy"} or LM, LBFGSB, ScipyLBFGSB, optional (default: "lm")
        The optimiser, by name (with its default settings) or as its settings: :class:`LM` (precise),
        :class:`LBFGSB` (the reference's, the IK of ``cartesian-approx``) or :class:`ScipyLBFGSB` (an oracle).
    position_tolerance : float, optional (default: 1e-5)
        Per-component position tolerance [m] at which a target counts as reached (LM stops there).
    rotation_tolerance : float, optional (default: 1e-5)
        Per-component rotation-vector tolerance [rad].
    max_step : float, optional
        Largest change of any joint in one call [rad] (the reference's "local" variant). The search box is the
        joint limits intersected with ``q_seed +- max_step``.
    restarts : int, optional (default: 0)
        Extra starts tried when the target is not reached from ``q_seed``: the middle of the joint range, then
        uniform random configurations drawn once from ``seed``. Keep 0 along trajectories (a restart mid-path
        makes the arm jump); use a few for cold starts.
    seed : int, optional (default: 0)
        Seed of the restart configurations. The solver stays deterministic: the same call gives the same result.
    """

    #: The IK of a policy space it serves (:attr:`approxik.policies.PolicySpace.ik`).
    kind: ClassVar[str] = "approximate"
    #: Every result is executed: it is the closest reachable pose.
    accept_unreached: ClassVar[bool] = True

    def __init__(
        self,
        robot: Robot,
        position_weight: float = 1.0,
        rotation_weight: float = 0.001,
        dof_weights: ArrayLike | None = None,
        method: str | LM | LBFGSB | ScipyLBFGSB = "lm",
        position_tolerance: float = 1e-5,
        rotation_tolerance: float = 1e-5,
        max_step: float | None = None,
        restarts: int = 0,
        seed: int = 0,
    ) -> None:
        self.robot = robot
        if dof_weights is None:
            wp = check_positive(position_weight, "position_weight", allow_zero=True)
            wr = check_positive(rotation_weight, "rotation_weight", allow_zero=True)
            weights = np.array([wp, wp, wp, wr, wr, wr])
        else:
            weights = check_vector(dof_weights, 6, "dof_weights")
            if np.any(weights < 0):
                raise ValueError(f"Expected non-negative dof_weights, got {weights}")
        if not np.any(weights > 0):
            raise ValueError("Expected at least one positive weight; all position and rotation weights are zero")
        if isinstance(method, str):
            if method not in METHOD_SETTINGS:
                raise ValueError(f"Expected method in {METHODS}, got {method!r}")
            method = METHOD_SETTINGS[method]()
        elif not isinstance(method, tuple(METHOD_SETTINGS.values())):
            raise ValueError(f"Expected method as one of {METHODS} or LM, LBFGSB, ScipyLBFGSB settings, got "
                             f"{method!r}")
        central = isinstance(method, LBFGSB) and method.gradient == "central"
        if central and not (weights[3] == weights[4] == weights[5]):
            raise ValueError("gradient='central' needs one rotation weight for all axes (the reference's metric)")
        #: The method's settings (:class:`LM`, :class:`LBFGSB` or :class:`ScipyLBFGSB`).
        self.settings = method
        self.weights = weights
        self.position_weight = float(weights[0]) if dof_weights is None else None
        self.rotation_weight = float(weights[3]) if dof_weights is None else None
        self._sw = np.sqrt(weights)
        self.method = method.name
        self.max_iter = method.max_iter
        self.position_tolerance = check_positive(position_tolerance, "position_tolerance")
        self.rotation_tolerance = check_positive(rotation_tolerance, "rotation_tolerance")
        self.max_step = None if max_step is None else check_positive(max_step, "max_step")
        self._max_step = -1.0 if self.max_step is None else self.max_step
        if int(restarts) < 0:
            raise ValueError(f"Expected restarts >= 0, got {restarts!r}")
        self.restarts = int(restarts)
        rng = np.random.default_rng(seed)
        seeds = [0.5 * (robot.lower + robot.upper)]
        seeds += list(rng.uniform(robot.lower, robot.upper, size=(max(self.restarts - 1, 0), robot.n_joints)))
        self._seeds = np.ascontiguousarray(np.array(seeds)[: self.restarts].reshape(self.restarts, robot.n_joints))
        self._lm = LMSettings(self._sw, self.position_tolerance, self.rotation_tolerance, self.max_iter)
        self._lb = LBFGSBSettings(self._sw, self.max_iter, central)

    def accepts(self, result: IKResult) -> bool:
        """The closed loop's acceptance rule of this solver (see :attr:`IKSolver.accept_unreached`)."""
        return self.accept_unreached or bool(result.success)

    def episode_solver(self) -> EpisodeSolver:
        """The solver as the compiled Cartesian episode takes it (see :class:`EpisodeSolver`)."""
        if self.method == "scipy":
            raise ValueError("The compiled episode has no scipy IK; use approxik.oracle.run_cartesian_episode")
        return EpisodeSolver(IK_LM if self.method == "lm" else IK_LBFGSB, self.accept_unreached, self._lm,
                             self._lb, _UNUSED_NR)

    def _box(self, q):
        lo, hi = self.robot.lower, self.robot.upper
        if self.max_step is not None:
            lo = np.maximum(lo, q - self.max_step)
            hi = np.minimum(hi, q + self.max_step)
        return np.ascontiguousarray(lo), np.ascontiguousarray(hi)

    def solve(self, pose: ArrayLike, q_seed: ArrayLike) -> IKResult:
        """Joint angles whose tip pose is closest to ``pose`` in the weighted metric.

        Parameters
        ----------
        pose : array-like, shape (7,)
            Target (x, y, z, qw, qx, qy, qz) [m]; the quaternion is normalised.
        q_seed : array-like, shape (n_joints,)
            Warm start [rad]; clipped into the joint limits first.

        Returns
        -------
        IKResult
        """
        r = self.robot
        pose, q_seed = _as_inputs(pose, q_seed, r.n_joints)
        if self.method == "lm":
            ok, q, it, E, reached, dp, dr = _ik_kernels.approximate_ik(pose, q_seed, r.lower, r.upper, self._max_step,
                                                                       r.chain, self._lm, self._seeds)
            if not ok:
                _raise_bad(pose, q_seed, r.n_joints)
            return IKResult(q, reached, dp, dr, it, 2.0 * E)
        pose = check_pose(pose)
        q_seed = check_vector(q_seed, r.n_joints, "q_seed")
        Rd, pd = _target(pose)
        lo, hi = self._box(r.clip(q_seed))
        if self.method == "lbfgsb":
            q, it, d, reached = self._solve_compiled(q_seed, lo, hi, Rd, pd)
        else:
            q, it, d, reached = self._solve_scipy(r.clip(q_seed), lo, hi, Rd, pd)
        dp, dr = _ik_kernels.pose_errors(q, Rd, pd, r.chain)
        return IKResult(q, bool(reached), dp, dr, int(it), float(d))

    def _solve_compiled(self, q_seed, lo, hi, Rd, pd):
        r = self.robot
        best = None
        total = 0
        lw = _lbfgsb.solver_workspace(r.n_joints)
        for start in [q_seed] + list(self._seeds):
            q = np.empty(r.n_joints)
            total += _lbfgsb.reference_ik(start, lo, hi, Rd, pd, r.chain, self._lb, q, lw)
            if not np.all(np.isfinite(q)):  # the solver ran into NaN (a degenerate start): keep the start
                q = np.clip(start, lo, hi)
            d, _ = _ik_kernels.weighted_distance(q, Rd, pd, self._sw, r.chain)
            reached = self._reached(q, Rd, pd)
            if best is None or reached or d < best[2]:
                best = (q, total, float(d), reached)
            if reached:
                break
        assert best is not None  # at least the seed was tried
        return best[0], total, best[2], best[3]

    def _reached(self, q, Rd, pd):
        r = self.robot
        n = r.n_joints
        R, p, J, rv, f, A = np.empty((3, 3)), np.empty(3), np.empty((6, n)), np.empty(3), np.empty(6), np.empty((6, n))
        _ik_kernels.weighted_residual(q, r.chain, Rd, pd, self._sw, R, p, J, rv, f, A)
        return bool(_ik_kernels._reached(f, self._sw, self.position_tolerance, self.rotation_tolerance))

    def _solve_scipy(self, q0, lo, hi, Rd, pd):
        from scipy.optimize import minimize  # here, not at the top: it takes half a second to import

        r = self.robot
        args = (Rd, pd, self._sw, r.chain)
        starts = [q0] + [np.clip(s, lo, hi) for s in self._seeds]
        best = None
        total = 0
        rules = self.settings
        assert isinstance(rules, ScipyLBFGSB)  # only the scipy method comes here
        for start in starts:
            res = minimize(
                lambda x: _ik_kernels.weighted_distance(np.ascontiguousarray(x), *args),
                start, jac=True, method="L-BFGS-B", bounds=list(zip(lo, hi)),
                options={"maxcor": 10, "maxiter": self.max_iter * 10, "gtol": rules.gradient_tolerance,
                         "ftol": rules.function_tolerance},
            )
            total += int(res.nit)
            q = np.clip(res.x, lo, hi)  # L-BFGS-B iterates are feasible; this only removes rounding dust
            reached = self._reached(q, Rd, pd)
            if best is None or reached or res.fun < best[2]:
                best = (q, total, float(res.fun), reached)
            if reached:
                break
        assert best is not None  # at least the seed was tried
        return best[0], total, best[2], best[3]

    def solve_trajectory(self, poses: ArrayLike, q_seed: ArrayLike) -> list[IKResult]:
        """Solve along a path, each waypoint warm-started from the previous solution.

        Parameters
        ----------
        poses : array-like, shape (n_steps, 7)
            Target poses.
        q_seed : array-like, shape (n_joints,)
            Start for the first waypoint [rad].

        Returns
        -------
        list of IKResult, one per waypoint
        """
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 2 or poses.shape[1] != 7:
            raise ValueError(f"Expected poses with shape (n_steps, 7), got shape {poses.shape}")
        results = []
        q = q_seed
        for pose in poses:
            res = self.solve(pose, q)
            results.append(res)
            q = res.q
        return results


class ExactIK:
    """The "exact" IK of the reference experiments (KDL ``ChainIkSolverPos_NR_JL`` + ``ChainIkSolverVel_pinv``).

    Newton-Raphson on the 6-D twist error with a truncated-SVD pseudo-inverse (singular values below ``eps``
    are dropped), a full step, and each joint clamped to its limits after every step. Success when all six
    twist components (m, rad) are below ``eps``. At exactly 180 degrees of rotation error the rotation axis
    follows KDL's rule (+x for a half turn about x).

    Parameters
    ----------
    robot : Robot
        The kinematic chain.
    eps : float, optional (default: 1e-5)
        Twist tolerance and singular-value threshold.
    max_iter : int, optional (default: 150)
        Newton iterations.
    """

    #: The IK of a policy space it serves (:attr:`approxik.policies.PolicySpace.ik`).
    kind: ClassVar[str] = "exact"
    #: Only a reached target is executed; otherwise the previous command holds.
    accept_unreached: ClassVar[bool] = False

    def __init__(self, robot: Robot, eps: float = 1e-5, max_iter: int = 150) -> None:
        self.robot = robot
        self.eps = check_positive(eps, "eps")
        self.max_iter = int(max_iter)
        if self.max_iter < 1:
            raise ValueError(f"Expected max_iter >= 1, got {max_iter!r}")
        self._nr = NRSettings(self.eps, self.max_iter)

    def accepts(self, result: IKResult) -> bool:
        """The closed loop's acceptance rule of this solver (see :attr:`IKSolver.accept_unreached`)."""
        return self.accept_unreached or bool(result.success)

    def episode_solver(self) -> EpisodeSolver:
        """The solver as the compiled Cartesian episode takes it (see :class:`EpisodeSolver`)."""
        return EpisodeSolver(IK_EXACT, self.accept_unreached, _UNUSED_LM, _UNUSED_LB, self._nr)

    def solve(self, pose: ArrayLike, q_seed: ArrayLike) -> IKResult:
        """Newton-Raphson from ``q_seed`` towards ``pose``.

        Parameters
        ----------
        pose : array-like, shape (7,)
            Target (x, y, z, qw, qx, qy, qz) [m]; the quaternion is normalised.
        q_seed : array-like, shape (n_joints,)
            Start [rad]. It is not clipped: like KDL, only the iterates after each step are.

        Returns
        -------
        IKResult
            On failure ``success`` is False and ``q`` is the last iterate (inside the limits unless no step was
            taken).
        """
        r = self.robot
        pose, q_seed = _as_inputs(pose, q_seed, r.n_joints)
        valid, q, it, ok, dp, dr = _ik_kernels.exact_ik(pose, q_seed, r.lower, r.upper, r.chain, self._nr)
        if not valid:
            _raise_bad(pose, q_seed, r.n_joints)
        return IKResult(q, ok, dp, dr, it, dp * dp + dr * dr)
