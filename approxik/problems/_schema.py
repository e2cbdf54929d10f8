"""Spec schemas: each problem declares its settings as :class:`Field` entries; :func:`validate` checks a spec
against them (specs come from the network: every bad spec raises ``ValueError`` naming the key and what was
expected, and every value is bounded so that one episode costs at most a few seconds and a bounded amount of memory).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

__all__ = ["COMMON", "MAX_IK_WORK", "MAX_MAGNITUDE", "MAX_STEPS", "MAX_SUBSTEPS", "Field", "ProblemDefinition",
           "RobotSection", "Start", "check_work", "default_robot", "default_trajectory", "no_final_scene", "validate"]

#: Largest coordinate or penalty magnitude accepted [m or reward units].
MAX_MAGNITUDE = 1e6
#: Most policy steps (execution_time / dt + 1).
MAX_STEPS = 5001
#: Most physics steps per policy step (dt / sim_dt).
MAX_SUBSTEPS = 100


@dataclass(frozen=True)
class Field:
    """One setting of a problem spec.

    The type follows from ``default``: bool, str (one of ``choices``), a number (float, or int when ``integer``) or
    an array of numbers of ``shape`` (-1: any length, at most ``max_rows`` rows).

    Attributes
    ----------
    default : bool, str, float, int or list
    shape : tuple of int, optional
        Arrays only.
    choices : tuple of str, optional
        Strings only.
    positive : bool
        Numbers: > 0 (otherwise >= 0, unless ``signed``).
    signed : bool
        Numbers: any sign.
    integer : bool
        Numbers: a positive integer.
    upper : float
        Numbers: the largest value accepted.
    max_rows : int
        Arrays with a free first dimension: most rows.
    per_joint : bool
        A vector with one value per joint of the spec's robot (its length is checked against the robot's).
    doc : str
        What it is, with its unit.
    """

    default: object
    shape: tuple | None = None
    choices: tuple | None = None
    positive: bool = False
    signed: bool = False
    integer: bool = False
    upper: float = MAX_MAGNITUDE
    max_rows: int = 1000
    doc: str = ""
    per_joint: bool = False

    def check(self, key, value):
        """``value`` normalised (plain Python types) or ValueError."""
        if self.per_joint:
            return _array(key, value, (-1,), self.max_rows)
        if self.shape is not None:
            return _array(key, value, self.shape, self.max_rows)
        if isinstance(self.default, bool):
            if not isinstance(value, (bool, np.bool_)):
                raise ValueError(f"Expected {key} as a bool, got {value!r}")
            return bool(value)
        if isinstance(self.default, str):
            if self.choices is not None and value not in self.choices:
                raise ValueError(f"Expected {key} in {self.choices}, got {value!r}")
            if not isinstance(value, str):
                raise ValueError(f"Expected {key} as a string, got {value!r}")
            return value
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise ValueError(f"Expected {key} as a number, got {value!r}")
        v = float(value)
        if self.signed:
            if not math.isfinite(v) or abs(v) > MAX_MAGNITUDE:
                raise ValueError(f"Expected a finite {key} of magnitude <= {MAX_MAGNITUDE:g}, got {value!r}")
            return v
        if not math.isfinite(v) or v < 0 or (self.positive and v == 0):
            raise ValueError(f"Expected a finite {'positive' if self.positive else 'non-negative'} {key}, "
                             f"got {value!r}")
        if v > self.upper:
            raise ValueError(f"Expected {key} <= {self.upper:g}, got {value!r}")
        if self.integer:
            if v != int(v) or v < 1:
                raise ValueError(f"Expected {key} as a positive integer, got {value!r}")
            return int(v)
        return v


def _array(key, value, want, max_rows):
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Expected {key} as numbers of shape {want}, got {value!r}") from exc
    ok = arr.ndim == len(want) and all(w in (-1, s) for w, s in zip(want, arr.shape))
    if not ok or not np.all(np.isfinite(arr)):
        raise ValueError(f"Expected finite {key} with shape {want} (-1: any), got shape {arr.shape}")
    if arr.ndim == 2 and arr.shape[0] > max_rows:
        raise ValueError(f"Expected at most {max_rows} rows of {key}, got {arr.shape[0]}")
    if np.any(np.abs(arr) > MAX_MAGNITUDE):
        raise ValueError(f"Expected {key} values of magnitude <= {MAX_MAGNITUDE:g}")
    return arr.tolist()


class RobotSection(Field):
    """The ``robot`` setting: a shipped robot's name or a URDF section (see
    :func:`approxik.robot.check_robot_section`).
    """

    def check(self, key, value):
        from ..robot import check_robot_section

        return check_robot_section(value)


def pose(default, doc):
    """A pose field (x, y, z, qw, qx, qy, qz) [m]."""
    return Field(default, shape=(7,), doc=doc)


#: Settings of every problem: the policy (DMP), the IKs and the search's start, with the reference experiments'
#: values. A problem's own fields may change these defaults.
COMMON = {
    "robot": RobotSection("iiwa14", doc="a shipped robot (iiwa14, panda, xarm6) or a URDF section "
                                        "(approxik.robot.urdf_section)"),
    "execution_time": Field(1.0, positive=True, upper=60.0, doc="T [s]"),
    "dt": Field(0.01, positive=True, doc="policy step [s]"),
    "n_features": Field(50, integer=True, upper=200, doc="RBFs per DMP dimension"),
    "clip": Field(True, doc="clip commands to the joint limits"),
    "initial_sigma": Field(1.0, positive=True, upper=1e6, doc="initial CMA-ES step size"),
    # approximate IK of cartesian-approx: the reference's L-BFGS-B ("lbfgsb"), the precise LM ("lm") or the whole
    # episode in approxik.oracle ("oracle": NumPy DMP, pinocchio kinematics, scipy's L-BFGS-B; slow, the tests'
    # independent implementation)
    "position_weight": Field(1.0, doc="w_pos [1/m^2]"),
    "rotation_weight": Field(0.001, doc="w_rot [1/rad^2]"),
    "approx_method": Field("lbfgsb", choices=("lbfgsb", "lm", "oracle"), doc="approximate IK"),
    "lbfgsb_max_iter": Field(100000, integer=True, upper=100000,
                             doc="L-BFGS-B iterations per solve (the reference's cap; its stopping rules end a "
                                 "solve after tens)"),
    "ik_gradient": Field("analytic", choices=("analytic", "central"), doc="gradient of the L-BFGS-B objective"),
    "ik_max_iter": Field(100, integer=True, upper=10000, doc="LM iterations per solve"),
    "ik_tolerance": Field(1e-5, positive=True, doc="LM tolerance per component [m, rad]"),
    # exact IK of cartesian-exact (and of the joint space's start/goal)
    "exact_eps": Field(1e-5, positive=True, doc="exact IK twist tolerance [m, rad]"),
    "exact_max_iter": Field(150, integer=True, upper=1000, doc="Newton iterations per solve"),
}


def validate(spec, fields, name):
    """Check a full spec against ``fields`` ({key: Field}); return a normalised copy.

    Besides the fields the spec has its ``problem`` and ``space`` keys (checked by the caller). A spec without
    ``robot`` is the iiwa 14's (specs written before the robot was a setting).
    """
    if "robot" in fields and "robot" not in spec:
        spec = {**spec, "robot": fields["robot"].default}
    known = set(fields) | {"problem", "space"}
    missing = sorted(known - set(spec))
    unknown = sorted(set(spec) - known)
    if missing or unknown:
        raise ValueError(f"Malformed {name} spec: missing keys {missing}, unknown keys {unknown}")
    out = {"problem": spec["problem"], "space": spec["space"]}
    for key, f in fields.items():
        out[key] = f.check(key, spec[key])
    if out["dt"] > out["execution_time"]:
        raise ValueError(f"Expected dt <= execution_time, got dt={out['dt']}, execution_time={out['execution_time']}")
    if out["execution_time"] / out["dt"] + 1 > MAX_STEPS:
        raise ValueError(f"Expected at most {MAX_STEPS} steps (execution_time / dt + 1), got "
                         f"{out['execution_time'] / out['dt'] + 1:.0f}")
    if out["position_weight"] == 0 and out["rotation_weight"] == 0:
        raise ValueError("Expected position_weight or rotation_weight > 0")
    check_work(out)
    per_joint = [key for key, f in fields.items() if f.per_joint]
    if per_joint:
        from ..robot import robot_from_section

        n = robot_from_section(out["robot"]).n_joints
        for key in per_joint:
            if len(out[key]) != n:
                raise ValueError(f"Expected {key} with {n} values (one per joint of the robot), got "
                                 f"{len(out[key])}")
    return out


#: The most IK iterations one episode may be allowed in all (steps x the cap per solve): ten times the reference
#: episode's (101 steps x 100,000 L-BFGS-B iterations, its cap; its stopping rules end a solve after tens) and ten
#: times the same product of the LM's, the exact IK's and the oracle's largest caps and defaults. Episodes of more
#: than ten times the reference's steps need lower caps, so that no valid spec can be made much more expensive
#: than the reference's own worst case.
MAX_IK_WORK = {"lbfgsb": 10 * 101 * 100000, "lm": 10 * 101 * 10000, "oracle": 10 * 101 * 100,
               "exact": 10 * 101 * 1000}


def check_work(spec):
    """Raise ValueError when a normalised spec allows the IK of its policy space more iterations per episode than
    :data:`MAX_IK_WORK` (joint space solves no IK per step).
    """
    steps = int(round(spec["execution_time"] / spec["dt"])) + 1
    if spec["space"] == "cartesian-approx":
        method = spec["approx_method"]
        key, what = ("lbfgsb_max_iter" if method == "lbfgsb" else "ik_max_iter"), f"approx_method={method!r}"
    elif spec["space"] == "cartesian-exact":
        method, key, what = "exact", "exact_max_iter", "the exact IK"
    else:
        return
    if spec[key] * steps > MAX_IK_WORK[method]:
        raise ValueError(f"Expected {key} x steps <= {MAX_IK_WORK[method]} for {what} (ten times the reference "
                         f"episode's), got {spec[key]} x {steps}: lower {key} or the number of steps")


@dataclass(frozen=True)
class Start:
    """Where a problem's episodes begin and what their policy moves between, computed once per problem.

    Attributes
    ----------
    q_init : array, shape (n_joints,)
        The joints the robot starts every episode at [rad].
    x0, goal : array, shape (7,)
        Start and goal poses (x, y, z, qw, qx, qy, qz) of the Cartesian DMP [m], unit quaternions.
    joint_start, joint_goal : array, shape (n_joints,)
        Start and goal of the joint-space DMP [rad].
    initial_weights : array, shape (n_weights,) or None
        The CMA-ES mean at the start of a search; None: zeros (the DMP's straight movement).
    task : object, optional
        What else the problem's own rollout needs, owned by its module (pouring: its physics task).

    A problem is built once per spec and thread, and shared: treat the arrays as read-only.
    """

    q_init: np.ndarray
    x0: np.ndarray
    goal: np.ndarray
    joint_start: np.ndarray
    joint_goal: np.ndarray
    initial_weights: np.ndarray | None = None
    task: object = None

    def __post_init__(self):
        for name in ("q_init", "x0", "goal", "joint_start", "joint_goal", "initial_weights"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, np.ascontiguousarray(value, dtype=np.float64))


def default_robot(spec):
    """The robot of a spec's ``robot`` setting (the KUKA LBR iiwa 14 R820 by default), see
    :func:`approxik.robot.robot_from_section`.
    """
    from ..robot import robot_from_section

    return robot_from_section(spec.get("robot", "iiwa14"))


def default_trajectory(problem, rollout):
    """What a result carries for the recording of a best episode: ``joints`` (n_steps, n_joints) [rad] and the
    flange ``positions`` (n_steps, 3) [m] (name -> float64 array, see :class:`protocol.Result`).
    """
    return {"joints": np.asarray(rollout.joints, dtype=np.float64),
            "positions": np.asarray(rollout.poses, dtype=np.float64)[:, :3]}


def no_final_scene(problem, trajectory):
    """Nothing drawn at the end of a best episode besides its path and the robot."""
    return []


@dataclass(frozen=True)
class ProblemDefinition:
    """Everything that makes a problem, declared once.

    Attributes
    ----------
    name : str
    fields : dict of str to Field
        The problem's own settings; :data:`COMMON` adds the policy and IK settings
        (a problem's field of the same name replaces the common default).
    initial_sigma : dict of str to float
        The initial CMA-ES step size per policy space.
    budget : int
        Episodes per run in the reference experiments.
    thresholds : tuple of float
        Rewards for the report's "episodes to reach" columns.
    axes : tuple (str, tuple or None)
        The paper's y scale ("symlog" or "linear") and y limits of the learning curves.
    start : callable(Problem) -> Start
        Where the episodes begin, from the problem's spec, robot and IKs (see :class:`Start`).
    rollout : callable(Problem, weights) -> (EpisodeTrace, float, dict)
        One episode: the trace, the reward and problem-specific extras.
    scene : callable(dict) -> list of dict
        What a recording draws of the problem (plain data, see :func:`approxik.problems._kinematic.scene_item`).
    check : callable(dict) -> None, optional
        Cross-field checks of a normalised spec (ValueError).
    trajectory : callable(Problem, Rollout) -> dict of str to array
        What a result carries for the recording of a best episode (default: :func:`default_trajectory`).
    final_scene : callable(Problem, dict) -> list of dict
        What a recording draws at the end of a best episode, from that episode's ``trajectory`` (scene items as
        for ``scene``, logged per policy space; default: nothing).
    robot : callable(dict) -> approxik.robot.Robot
        The robot of a spec (default: :func:`default_robot`); it also sets the number of weights.
    rank : int
        Where the problem is listed (lower first; then by name).
    widen_ylim : bool
        Whether the learning curves' y limits widen to show curves beyond ``axes`` (True), or stay the paper's.
    rescale : callable(dict, callable, float) -> dict, optional
        How the task's geometry moves to another robot (see :func:`approxik.problems.for_robot`): given the
        default spec, a function mapping points (m, 3) [m] and the length scale, the overrides of the spec's
        positions and lengths. None: the problem does not move (it has no Cartesian geometry or is robot-bound).
    """

    name: str
    fields: dict
    initial_sigma: dict
    budget: int
    thresholds: tuple
    axes: tuple
    start: Callable
    rollout: Callable
    scene: Callable
    check: Callable | None = None
    trajectory: Callable = default_trajectory
    final_scene: Callable = no_final_scene
    robot: Callable = default_robot
    rank: int = 100
    widen_ylim: bool = True
    rescale: Callable | None = None

    def schema(self):
        """All fields of a spec of this problem: the common ones, then its own."""
        return {**COMMON, **self.fields}
