"""Benchmark problems: a serialisable spec plus a reward function, executed in one of the three policy spaces.

>>> problem = make_problem("viapoint", "cartesian-approx")
>>> problem.n_weights, problem.initial_sigma
(300, 100.0)
>>> reward = problem.evaluate(np.zeros(problem.n_weights))

``problem.spec`` is plain data (str, bool, numbers, lists); ``problem_from_spec(problem.spec)`` rebuilds an
identical problem in another process, and ``make_problem(name, space, **overrides)`` defines variants (other via
points, other penalties, ...) without code.
"""
from __future__ import annotations

import copy
import json
import math
from dataclasses import dataclass, field

import numpy as np

from .. import policies
from ..dmp import DMPConstants, dmp_constants
from ..ik import ApproximateIK, ExactIK
from ..robot import iiwa14
from . import _kinematic, pouring

__all__ = ["PROBLEMS", "SPACES", "Problem", "Rollout", "default_spec", "make_problem", "problem_from_spec",
           "spec_n_weights"]

SPACES = policies.SPACES

#: Settings every problem has, with their defaults (the reference experiments' values).
COMMON = {
    "robot": "iiwa14",
    # approximate IK of cartesian-approx: the reference's L-BFGS-B ("lbfgsb"), the precise LM ("lm") or scipy's
    # L-BFGS-B ("scipy", slow: the oracle of the tests)
    "position_weight": 1.0,
    "rotation_weight": 0.001,
    "approx_method": "lbfgsb",
    "lbfgsb_max_iter": 100000,
    "ik_gradient": "analytic",
    "ik_max_iter": 100,
    "ik_tolerance": 1e-5,
    # exact IK of cartesian-exact (and of the joint space's start/goal)
    "exact_eps": 1e-5,
    "exact_max_iter": 150,
}

_SHAPES = {
    "start": (7,), "goal": (7,), "viapoints": (-1, 4), "obstacles": (-1, 3),
    "start_joints": (7,), "goal_joints": (7,), "sphere": (3,),
    "table_center": (3,), "table_half_extents": (3,), "glass_center": (3,), "obstacle_boxes": (-1, 6),
    "joint_forces": (7,), "keyframes": (-1, 5),
}
_CHOICES = {"robot": ("iiwa14",), "approx_method": ("lbfgsb", "lm", "scipy"), "ik_gradient": ("analytic", "central")}
_POSITIVE = {"execution_time", "dt", "ik_tolerance", "exact_eps", "obstacle_dist", "pendulum_length", "sim_dt",
             "glass_radius", "glass_height", "bottle_radius", "bottle_height", "bottle_mass", "wall_thickness",
             "marble_radius", "marble_mass", "position_gain", "marble_rolling_friction",
             "contact_distance", "flange_mass", "bob_mass", "gravity", "initial_sigma"}
_INTEGER = {"n_features", "ik_max_iter", "lbfgsb_max_iter", "exact_max_iter", "marbles", "solver_iterations"}

#: Upper bounds, so that one episode costs at most a few seconds and a bounded amount of memory whatever a spec
#: says (the defaults are far below them). Numbers: largest value; arrays: most rows.
_UPPER = {
    "n_features": 200,  # RBFs per dimension
    "ik_max_iter": 10000,  # LM iterations per solve
    "lbfgsb_max_iter": 100000,  # the reference's own cap; its stopping rules end a solve after tens
    "exact_max_iter": 1000,  # Newton iterations per solve (the reference: 150)
    "marbles": 60,
    "solver_iterations": 200,  # PyBullet solver iterations per physics step
    "execution_time": 60.0,  # [s]
    "settle_time": 5.0,  # [s]
    "initial_sigma": 1e6,
}
_MAX_ROWS = {"viapoints": 100, "obstacles": 100, "obstacle_boxes": 20, "keyframes": 50}
#: Most policy steps (execution_time / dt + 1) and physics steps per policy step (dt / sim_dt).
MAX_STEPS = 5001
MAX_SUBSTEPS = 100
#: Largest coordinate or penalty magnitude accepted [m or reward units].
MAX_MAGNITUDE = 1e6
_SIGNED = {"collision_reward", "fall_reward"}


PROBLEMS = ("viapoint", "obstacle", "pendulum", "pouring")
_DEFAULTS = dict(_kinematic.DEFAULTS, pouring=pouring.POURING)


def default_spec(name, space):
    """The default spec of problem ``name`` in policy space ``space`` (a fresh dict)."""
    if name not in _DEFAULTS:
        raise ValueError(f"Unknown problem {name!r}; expected one of {', '.join(PROBLEMS)}")
    if space not in SPACES:
        raise ValueError(f"Unknown policy space {space!r}; expected one of {', '.join(SPACES)}")
    spec = copy.deepcopy(COMMON)
    spec.update(copy.deepcopy(_DEFAULTS[name]))  # a problem may change a common default
    spec["initial_sigma"] = float(spec["initial_sigma"][space])
    spec["space"] = space
    return spec


def _validate(spec):
    """Check a full spec against its problem's schema; return a normalised copy."""
    if not isinstance(spec, dict):
        raise ValueError(f"Expected a problem spec as a dict, got {type(spec).__name__}")
    name = spec.get("problem")
    space = spec.get("space")
    reference = default_spec(name, space) if isinstance(name, str) and isinstance(space, str) else None
    if reference is None:
        raise ValueError(f"Expected a spec with string 'problem' and 'space' keys, got problem={name!r}, "
                         f"space={space!r}")
    missing = sorted(set(reference) - set(spec))
    unknown = sorted(set(spec) - set(reference))
    if missing or unknown:
        raise ValueError(f"Malformed {name} spec: missing keys {missing}, unknown keys {unknown}")
    out = {}
    for key, default in reference.items():
        value = spec[key]
        if key in _SHAPES:
            try:
                arr = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"Expected {key} as numbers of shape {_SHAPES[key]}, got {value!r}") from exc
            want = _SHAPES[key]
            ok = arr.ndim == len(want) and all(w in (-1, s) for w, s in zip(want, arr.shape))
            if not ok or not np.all(np.isfinite(arr)):
                raise ValueError(f"Expected finite {key} with shape {want} (-1: any), got shape {arr.shape}")
            if arr.ndim == 2 and arr.shape[0] > _MAX_ROWS.get(key, 1000):
                raise ValueError(f"Expected at most {_MAX_ROWS.get(key, 1000)} rows of {key}, got {arr.shape[0]}")
            if np.any(np.abs(arr) > MAX_MAGNITUDE):
                raise ValueError(f"Expected {key} values of magnitude <= {MAX_MAGNITUDE:g}")
            out[key] = arr.tolist()
        elif isinstance(default, bool):
            if not isinstance(value, (bool, np.bool_)):
                raise ValueError(f"Expected {key} as a bool, got {value!r}")
            out[key] = bool(value)
        elif isinstance(default, str):
            if key in _CHOICES and value not in _CHOICES[key]:
                raise ValueError(f"Expected {key} in {_CHOICES[key]}, got {value!r}")
            out[key] = value
        else:
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise ValueError(f"Expected {key} as a number, got {value!r}")
            v = float(value)
            if key in _SIGNED:
                if not math.isfinite(v) or abs(v) > MAX_MAGNITUDE:
                    raise ValueError(f"Expected a finite {key} of magnitude <= {MAX_MAGNITUDE:g}, got {value!r}")
                out[key] = v
                continue
            if not math.isfinite(v) or v < 0 or (key in _POSITIVE and v == 0):
                raise ValueError(f"Expected a finite {'positive' if key in _POSITIVE else 'non-negative'} {key}, "
                                 f"got {value!r}")
            if v > _UPPER.get(key, MAX_MAGNITUDE):
                raise ValueError(f"Expected {key} <= {_UPPER.get(key, MAX_MAGNITUDE):g}, got {value!r}")
            if key in _INTEGER:
                if v != int(v) or v < 1:
                    raise ValueError(f"Expected {key} as a positive integer, got {value!r}")
                v = int(v)
            out[key] = v
    if out["dt"] > out["execution_time"]:
        raise ValueError(f"Expected dt <= execution_time, got dt={out['dt']}, execution_time={out['execution_time']}")
    if out["execution_time"] / out["dt"] + 1 > MAX_STEPS:
        raise ValueError(f"Expected at most {MAX_STEPS} steps (execution_time / dt + 1), got "
                         f"{out['execution_time'] / out['dt'] + 1:.0f}")
    if "sim_dt" in out and out["dt"] / out["sim_dt"] > MAX_SUBSTEPS:
        raise ValueError(f"Expected at most {MAX_SUBSTEPS} physics steps per policy step (dt / sim_dt), got "
                         f"{out['dt'] / out['sim_dt']:.0f}")
    if "keyframes" in out:
        times = [k[0] for k in out["keyframes"]]
        if len(times) < 2 or any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError("Expected at least two keyframes with strictly increasing times")
    if out["position_weight"] == 0 and out["rotation_weight"] == 0:
        raise ValueError("Expected position_weight or rotation_weight > 0")
    for key in ("start", "goal"):
        if key in out and np.linalg.norm(out[key][3:]) < 1e-12:
            raise ValueError(f"Expected a non-zero quaternion in {key}[3:]")
    return out


@dataclass
class Rollout(policies.EpisodeTrace):
    """One executed episode: the :class:`approxik.policies.EpisodeTrace` plus its reward.

    Attributes
    ----------
    reward : float
        The episode return.
    info : dict
        Problem-specific extras (e.g. the pendulum bob's final position).
    joints, poses, desired, ik_position_error, ik_rotation_error, ik_failed
        See :class:`approxik.policies.EpisodeTrace`: executed joints (101, 7) [rad], their flange poses (101, 7),
        the commands before the IK, the per-step IK errors [m], [rad] and the steps where the exact IK failed.
    """

    reward: float = 0.0
    info: dict = field(default_factory=dict)


class Problem:
    """A benchmark problem in one policy space; build it with :func:`make_problem` or :func:`problem_from_spec`.

    Attributes
    ----------
    name, space : str
    spec : dict
        The complete, serialisable definition (JSON/msgpack-ready).
    n_weights : int
        Length of the weight vector (350 for ``joint``, 300 for the Cartesian spaces with 50 RBFs).
    initial_weights : array, shape (n_weights,)
        The CMA-ES mean at the start (zeros for the kinematic problems, as in the reference).
    initial_sigma : float
        The initial CMA-ES step size for this space.
    """

    def __init__(self, spec):
        spec = _validate(spec)
        self.spec = spec
        self.name = spec["problem"]
        self.space = spec["space"]
        self._reward = _kinematic.REWARDS.get(self.name)
        self.robot = iiwa14()
        self.constants: DMPConstants = dmp_constants(spec["execution_time"], spec["dt"], spec["n_features"])
        nf = self.constants.n_features
        self.n_weights = (self.robot.n_joints if self.space == "joint" else 6) * nf
        self.initial_weights = np.zeros(self.n_weights)
        self.initial_sigma = float(spec["initial_sigma"])
        self.exact_ik = ExactIK(self.robot, spec["exact_eps"], spec["exact_max_iter"])
        method = spec["approx_method"]
        self.approx_ik = ApproximateIK(self.robot, spec["position_weight"], spec["rotation_weight"],
                                       method=method,
                                       max_iter=spec["lbfgsb_max_iter"] if method == "lbfgsb" else spec["ik_max_iter"],
                                       position_tolerance=spec["ik_tolerance"],
                                       rotation_tolerance=spec["ik_tolerance"], gradient=spec["ik_gradient"])
        self._setup()

    def _setup(self):
        spec, robot = self.spec, self.robot
        if self.name == "pouring":
            self._pouring = pouring.PouringTask(spec, self.space, robot, self.constants, self.approx_ik,
                                                self.exact_ik)
            self.initial_weights = self._pouring.initial_weights.copy()
            self.q_init = self._pouring.q_init
            self.x0, self.goal = self._pouring.demo[0], self._pouring.demo[-1]
            self._ik = self.approx_ik if self.space == "cartesian-approx" else self.exact_ik
            return
        zero = np.zeros(robot.n_joints)
        if "start_joints" in spec:  # the robot starts at given joints; Cartesian start/goal are their FK
            q0 = np.asarray(spec["start_joints"], dtype=np.float64)
            qg = np.asarray(spec["goal_joints"], dtype=np.float64)
            self.q_init = q0.copy()
            self.joint_start, self.joint_goal = q0, qg
            self.x0, self.goal = robot.forward(q0), robot.forward(qg)
        else:  # start and goal are poses; the robot starts at the IK solution of the start pose from q = 0
            self.x0 = np.asarray(spec["start"], dtype=np.float64)
            self.goal = np.asarray(spec["goal"], dtype=np.float64)
            self.x0[3:] /= np.linalg.norm(self.x0[3:])
            self.goal[3:] /= np.linalg.norm(self.goal[3:])
            start = self.exact_ik.solve(self.x0, zero)
            self.joint_start = start.q
            self.joint_goal = self.exact_ik.solve(self.goal, start.q).q
            if self.space == "joint":
                self.q_init = self.joint_start
            elif self.space == "cartesian-exact":
                self.q_init = start.q
            else:
                self.q_init = self.approx_ik.solve(self.x0, zero).q
        self.q_init = self.robot.clip(self.q_init) if spec["clip"] else self.q_init
        self._ik = self.approx_ik if self.space == "cartesian-approx" else self.exact_ik

    def check_weights(self, weights):
        """Return ``weights`` as a finite float64 vector of length ``n_weights`` or raise ValueError."""
        try:
            w = np.asarray(weights, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"Expected {self.n_weights} weights as numbers, got {type(weights).__name__}") from exc
        if w.shape != (self.n_weights,):
            raise ValueError(f"Expected a weight vector of length {self.n_weights} for {self.name}/{self.space}, "
                             f"got shape {w.shape}")
        if not np.all(np.isfinite(w)):
            raise ValueError(f"Expected finite weights; {int(np.sum(~np.isfinite(w)))} are NaN or infinite")
        return np.ascontiguousarray(w)

    def execute(self, weights):
        """Run the policy and return the :class:`approxik.policies.EpisodeTrace` (no reward)."""
        w = self.check_weights(weights)
        if self.name == "pouring":
            return self._pouring.execute(w)[0]
        nf = self.constants.n_features
        clip = self.spec["clip"]
        if self.space == "joint":
            return policies.run_joint_episode(self.robot, self.constants, w.reshape(-1, nf), self.joint_start,
                                              self.joint_goal, clip)
        if self.space == "cartesian-approx" and self.spec["approx_method"] == "scipy":
            return policies.run_cartesian_episode_python(self.robot, self.constants, w.reshape(6, nf), self.x0,
                                                         self.goal, self.q_init, self._ik, clip)
        return policies.run_cartesian_episode(self.robot, self.constants, w.reshape(6, nf), self.x0, self.goal,
                                              self.q_init, self._ik, clip)

    def rollout(self, weights):
        """Execute the policy with these weights and compute the reward: a :class:`Rollout`."""
        if self.name == "pouring":
            tr, info = self._pouring.execute(self.check_weights(weights))
            return Rollout(**vars(tr), reward=info.pop("reward"), info=info)
        tr = self.execute(weights)
        reward = self._reward(self.spec, tr.joints, tr.poses)
        info = {}
        if self.name == "pendulum":
            info["bob"] = _kinematic.pendulum_bob(self.spec, tr.poses)
        return Rollout(**vars(tr), reward=reward, info=info)

    def evaluate(self, weights):
        """The episode return for these weights (deterministic: same weights, same float, in any process)."""
        if self.name == "pouring":
            return self._pouring.execute(self.check_weights(weights))[1]["reward"]
        tr = self.execute(weights)
        return self._reward(self.spec, tr.joints, tr.poses)

    def __repr__(self):
        return f"Problem({self.name!r}, {self.space!r}, n_weights={self.n_weights})"


def spec_n_weights(spec):
    """Length of the weight vector a spec's policy needs, checking only its problem, space and n_features.

    Cheap (no problem is built): used to validate messages before running anything.
    """
    if not isinstance(spec, dict):
        raise ValueError(f"Expected a problem spec as a dict, got {type(spec).__name__}")
    name, space, nf = spec.get("problem"), spec.get("space"), spec.get("n_features")
    if name not in PROBLEMS:
        raise ValueError(f"Unknown problem {name!r}; expected one of {', '.join(PROBLEMS)}")
    if space not in SPACES:
        raise ValueError(f"Unknown policy space {space!r}; expected one of {', '.join(SPACES)}")
    if isinstance(nf, bool) or not isinstance(nf, int) or nf < 2:
        raise ValueError(f"Expected n_features as an integer >= 2, got {nf!r}")
    return (7 if space == "joint" else 6) * nf


def make_problem(name, space, **overrides):
    """Build a problem by name in a policy space, with optional overrides of its spec.

    Parameters
    ----------
    name : {"viapoint", "obstacle", "pendulum"}
    space : {"joint", "cartesian-approx", "cartesian-exact"}
    **overrides
        Spec entries to replace, e.g. ``viapoints=[[0.5, 0.0, -0.5, 0.6]]`` or ``penalty_vel=0``.

    Raises
    ------
    ValueError
        Unknown problem, space or spec key, or a value of the wrong type or shape.
    """
    spec = default_spec(name, space)
    unknown = sorted(set(overrides) - set(spec))
    if unknown:
        raise ValueError(f"Unknown {name} setting(s) {unknown}; known settings are {sorted(spec)}")
    spec.update(overrides)
    return Problem(spec)


def problem_from_spec(spec):
    """Rebuild a problem from its ``spec`` (a dict, or its JSON text).

    Raises
    ------
    ValueError
        For every spec it cannot build (never another exception type: specs come from the network).
    """
    if isinstance(spec, (str, bytes)):
        try:
            spec = json.loads(spec)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"Malformed problem spec: {exc}") from exc
    try:
        return Problem(spec)
    except ValueError:
        raise
    except Exception as exc:  # a spec that passes the schema but cannot be built
        raise ValueError(f"Invalid problem spec ({type(exc).__name__}: {str(exc)[:200]})") from exc
