"""Benchmark problems: a serialisable spec plus a reward function, executed in one of the three policy spaces.

>>> problem = make_problem("viapoint", "cartesian-approx")
>>> problem.n_weights, problem.initial_sigma
(300, 100.0)
>>> reward = problem.evaluate(np.zeros(problem.n_weights))

``problem.spec`` is plain data (str, bool, numbers, lists); ``problem_from_spec(problem.spec)`` rebuilds an
identical problem in another process (in the same thread it returns the problem already built), and
``make_problem(name, space, **overrides)`` defines variants (other via points, other penalties, ...) without code.

Each problem is one module of this package that defines ``DEFINITION``, a :class:`ProblemDefinition`: its spec
schema (types, shapes, bounds and defaults), initial step sizes, the reference's budget, report thresholds, how an
episode runs and is rewarded, and the scene a recording draws. The registry finds the modules itself: adding a
problem is adding a module.

Other distributions add problems without touching this package: a module defining ``DEFINITION``, declared in the
entry point group ``approxik.problems`` of its ``pyproject.toml``::

    [project.entry-points."approxik.problems"]
    reach = "approxik_reach.reach"

is problem ``approxik-reach:reach`` (``<distribution>:<entry point name>``) everywhere a problem is named, in the
command lines, the specs and the service; its module is imported when the problem is first used. The kinematic
environment's helpers (:func:`kinematic_rollout`, :func:`start_from_poses`, :func:`scene_item`, ...) are part of
this package's API for them.
"""
from __future__ import annotations

import copy
import dataclasses
import functools
import importlib
import importlib.metadata
import json
import pkgutil
import re
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from .. import policies
from .._validation import ProblemNotInstalled, check_weights
from ..dmp import DMPConstants, dmp_constants
from ..ik import LBFGSB, LM, ApproximateIK, ExactIK, ScipyLBFGSB
from ._kinematic import (
    joint_velocity_penalties,
    kinematic_rollout,
    rescale_reaching,
    scene_item,
    start_from_joints,
    start_from_poses,
)
from ._schema import Field, ProblemDefinition, Start, pose, validate

__all__ = [
    "ENTRY_POINT_GROUP",
    "PROBLEMS",
    "SPACES",
    "Field",
    "Problem",
    "ProblemDefinition",
    "ProblemNotInstalled",
    "Rollout",
    "Start",
    "check_problem",
    "default_spec",
    "definition",
    "for_robot",
    "joint_velocity_penalties",
    "kinematic_rollout",
    "make_problem",
    "pose",
    "problem_from_spec",
    "rescale_reaching",
    "scene_item",
    "spec_n_weights",
    "start_from_joints",
    "start_from_poses",
    "warm_up",
]

SPACES = policies.SPACES


def _discover():
    found = {}
    for info in pkgutil.iter_modules(__path__):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        d = getattr(module, "DEFINITION", None)
        if isinstance(d, ProblemDefinition):
            found[d.name] = d
    return {k: found[k] for k in sorted(found, key=lambda k: (found[k].rank, k))}


#: The entry point group in which installed distributions declare their problems.
ENTRY_POINT_GROUP = "approxik.problems"


def _distribution_name(name):
    """A distribution's name in its normal form (PEP 503: lower case, runs of ``-_.`` as one ``-``)."""
    return re.sub(r"[-_.]+", "-", name).lower()


def _discover_plugins():
    """The problems other installed distributions declare, by name ``<distribution>:<entry point name>``, not
    loaded (a plug-in's module is imported when its problem is first used).
    """
    found = {}
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        dist = getattr(ep, "dist", None)
        if dist is None or not dist.name:
            continue
        found[f"{_distribution_name(dist.name)}:{ep.name}"] = ep
    return dict(sorted(found.items()))


_REGISTRY = _discover()
_PLUGINS = _discover_plugins()
#: Names of the problems: the shipped ones, then those of installed plug-ins (``<distribution>:<name>``).
PROBLEMS = tuple(_REGISTRY) + tuple(_PLUGINS)


def _load_plugin(name, ep):
    """The :class:`ProblemDefinition` an entry point names (a definition, or a module defining ``DEFINITION``),
    named as the registry names it.
    """
    dist = name.split(":", 1)[0]
    try:
        obj = ep.load()
    except Exception as exc:  # the plug-in's own code: an ImportError, a bug at import time, ...
        raise ProblemNotInstalled(f"Problem {name!r} of distribution {dist!r} does not load here "
                                  f"({type(exc).__name__}: {str(exc)[:200]})") from exc
    d = getattr(obj, "DEFINITION", obj)
    if not isinstance(d, ProblemDefinition):
        raise ProblemNotInstalled(f"Entry point {ep.name!r} of distribution {dist!r} (group {ENTRY_POINT_GROUP!r}) "
                                  f"names {ep.value!r}, which is not a ProblemDefinition nor a module defining "
                                  "DEFINITION")
    return dataclasses.replace(d, name=name) if d.name != name else d


def definition(name: str) -> ProblemDefinition:
    """The :class:`ProblemDefinition` of problem ``name``.

    Raises
    ------
    ProblemNotInstalled
        For a plug-in's name (``<distribution>:<name>``) whose distribution is not installed or does not load; the
        message names the distribution.
    ValueError
        For any other unknown name (naming the known ones).
    """
    d = _REGISTRY.get(name) if isinstance(name, str) else None
    if d is not None:
        return d
    ep = _PLUGINS.get(name) if isinstance(name, str) else None
    if ep is not None:
        d = _load_plugin(name, ep)
        _REGISTRY[name] = d
        return d
    if isinstance(name, str) and ":" in name and len(name) <= 200:
        dist, short = name.split(":", 1)
        raise ProblemNotInstalled(f"Problem {name!r} is not installed here: install the distribution {dist!r} (it "
                                  f"declares {short!r} in its {ENTRY_POINT_GROUP!r} entry points); installed "
                                  f"problems are {', '.join(PROBLEMS)}")
    raise ValueError(f"Unknown problem {str(name)[:200]!r}; expected one of {', '.join(PROBLEMS)}")


def default_spec(name: str, space: str) -> dict:
    """The default spec of problem ``name`` in policy space ``space`` (a fresh dict)."""
    d = definition(name)
    policies.policy_space(space)
    spec: dict = {"problem": name, "space": space}
    spec.update({key: copy.deepcopy(f.default) for key, f in d.schema().items()})
    spec["initial_sigma"] = float(d.initial_sigma[space])
    return spec


def _validate(spec):
    """Check a full spec against its problem's schema; return a normalised copy."""
    if not isinstance(spec, dict):
        raise ValueError(f"Expected a problem spec as a dict, got {type(spec).__name__}")
    name, space = spec.get("problem"), spec.get("space")
    if not (isinstance(name, str) and isinstance(space, str)):
        raise ValueError(f"Expected a spec with string 'problem' and 'space' keys, got problem={name!r}, "
                         f"space={space!r}")
    d = definition(name)
    policies.policy_space(space)
    out = validate(spec, d.schema(), name)
    if d.check is not None:
        d.check(out)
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
        the commands before the IK, the per-step IK errors [m], [rad] and the steps whose command was dropped.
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
    definition : ProblemDefinition
    policy_space : approxik.policies.PolicySpace
    robot : approxik.robot.Robot
        The problem's robot (:attr:`ProblemDefinition.robot` of the spec).
    constants : approxik.dmp.DMPConstants
        The DMP's time constants and basis tables.
    n_weights : int
        Length of the weight vector (350 for ``joint``, 300 for the Cartesian spaces with 50 RBFs).
    start : Start
        Where the episodes begin (:attr:`ProblemDefinition.start`).
    initial_weights : array, shape (n_weights,)
        The CMA-ES mean at the start (zeros for the kinematic problems, as in the reference).
    initial_sigma : float
        The initial CMA-ES step size for this space.
    exact_ik, approx_ik : ExactIK, ApproximateIK
        The spec's IKs; ``ik`` is the one of the policy space (None in ``joint``).
    """

    def __init__(self, spec: dict) -> None:
        spec = _validate(spec)
        self.spec = spec
        self.name = spec["problem"]
        self.space = spec["space"]
        self.definition = definition(self.name)
        self.policy_space = policies.policy_space(self.space)
        self.robot = self.definition.robot(spec)
        self.constants: DMPConstants = dmp_constants(spec["execution_time"], spec["dt"], spec["n_features"])
        self.n_weights = self.policy_space.n_weights(self.robot.n_joints, self.constants.n_features)
        self.initial_sigma = float(spec["initial_sigma"])
        self.exact_ik = ExactIK(self.robot, spec["exact_eps"], spec["exact_max_iter"])
        method: LBFGSB | LM | ScipyLBFGSB
        if spec["approx_method"] == "lbfgsb":
            method = LBFGSB(spec["lbfgsb_max_iter"], spec["ik_gradient"])
        elif spec["approx_method"] == "lm":
            method = LM(spec["ik_max_iter"])
        else:  # "oracle": approxik.oracle's episode with scipy's L-BFGS-B (these settings give its stopping rules)
            method = ScipyLBFGSB(spec["ik_max_iter"])
        self.approx_ik = ApproximateIK(self.robot, spec["position_weight"], spec["rotation_weight"], method=method,
                                       position_tolerance=spec["ik_tolerance"],
                                       rotation_tolerance=spec["ik_tolerance"])
        self.ik = {None: None, "approximate": self.approx_ik, "exact": self.exact_ik}[self.policy_space.ik]
        self.start: Start = self.definition.start(self)
        w = self.start.initial_weights
        self.initial_weights = np.zeros(self.n_weights) if w is None else self.check_weights(w).copy()

    def check_weights(self, weights: ArrayLike) -> np.ndarray:
        """Return ``weights`` as a finite float64 vector of length ``n_weights`` or raise ValueError."""
        n_dims = self.policy_space.n_dims(self.robot.n_joints)
        return check_weights(weights, n_dims, self.constants.n_features, "weights",
                             f"{self.name}/{self.space}").ravel()

    def execute(self, weights: ArrayLike) -> policies.EpisodeTrace:
        """Run the policy and return the :class:`approxik.policies.EpisodeTrace` (no reward)."""
        return self.definition.rollout(self, self.check_weights(weights))[0]

    def rollout(self, weights: ArrayLike) -> Rollout:
        """Execute the policy with these weights and compute the reward: a :class:`Rollout`."""
        trace, reward, info = self.definition.rollout(self, self.check_weights(weights))
        return Rollout(**vars(trace), reward=reward, info=info)

    def evaluate(self, weights: ArrayLike) -> float:
        """The episode return for these weights (deterministic: same weights, same float, in any process)."""
        return self.definition.rollout(self, self.check_weights(weights))[1]

    def scene(self) -> list[dict]:
        """What a recording draws of this problem: a list of plain-data items (see
        :func:`approxik.problems._kinematic.scene_item`).
        """
        return self.definition.scene(self.spec)

    def trajectory(self, rollout: Rollout) -> dict:
        """What a result carries for the recording of a best episode (:attr:`ProblemDefinition.trajectory`):
        name -> float64 array, at least ``joints`` (n_steps, n_joints) [rad] and ``positions`` (n_steps, 3) [m].
        """
        return self.definition.trajectory(self, rollout)

    def final_scene(self, trajectory: dict) -> list[dict]:
        """What a recording draws at the end of a best episode, from its :meth:`trajectory` (scene items)."""
        return self.definition.final_scene(self, trajectory)

    def __repr__(self):
        return f"Problem({self.name!r}, {self.space!r}, n_weights={self.n_weights})"


def spec_n_weights(spec: dict) -> int:
    """Length of the weight vector a spec's policy needs, checking only its problem, space and n_features.

    Cheap (no problem is built): used to validate messages before running anything.
    """
    if not isinstance(spec, dict):
        raise ValueError(f"Expected a problem spec as a dict, got {type(spec).__name__}")
    d = definition(spec.get("problem"))  # type: ignore[arg-type]  # (anything else is refused by name)
    space = policies.policy_space(spec.get("space"))  # type: ignore[arg-type]
    nf = spec.get("n_features")
    if isinstance(nf, bool) or not isinstance(nf, int) or nf < 2:
        raise ValueError(f"Expected n_features as an integer >= 2, got {nf!r}")
    return space.n_weights(d.robot(spec).n_joints, nf)


@functools.lru_cache(maxsize=32)
def shoulder_and_reach(robot) -> tuple:
    """The second joint's origin at q = 0 (the shoulder), read-only array (3,) [m], and the largest flange distance
    from it over 100,000 fixed pseudo-random joint vectors within the limits [m] (what :func:`for_robot` scales
    by). Computed once per robot (robots are immutable and built once per section).
    """
    fixed = robot.chain[0]
    shoulder = (fixed[0] @ fixed[1])[:3, 3] if robot.n_joints > 1 else fixed[0][:3, 3].copy()
    shoulder.setflags(write=False)
    Q = np.random.RandomState(0).uniform(robot.lower, robot.upper, size=(100_000, robot.n_joints))
    return shoulder, float(np.linalg.norm(robot.forward_batch(Q)[:, :3] - shoulder, axis=1).max())


def for_robot(name: str, robot: str | dict) -> dict:
    """Overrides that move problem ``name``'s task from the iiwa 14 to ``robot`` (a ``robot`` section): every
    position p of the task becomes ``shoulder + s (p - shoulder_iiwa)`` with ``s = reach / reach_iiwa``, where the
    shoulder is the second joint's origin and the reach the flange's largest distance from it; orientations,
    times, penalties and CMA-ES settings stay. The result includes ``robot``: ``make_problem(name, space,
    **for_robot(name, "panda"))``.

    Raises
    ------
    ValueError
        For an unknown problem or robot, or a problem whose task does not move (no ``rescale``).
    """
    from ..robot import check_robot_section, iiwa14, robot_from_section

    d = definition(name)
    if d.rescale is None:
        raise ValueError(f"Problem {name!r} does not define how its task moves to another robot")
    section = check_robot_section(robot)
    target, reference = robot_from_section(section), iiwa14()
    (s0, r0), (s1, r1) = shoulder_and_reach(reference), shoulder_and_reach(target)
    scale = r1 / r0

    def move(points):
        return s1 + scale * (np.atleast_2d(np.asarray(points, dtype=np.float64)) - s0)

    spec = default_spec(name, SPACES[0])
    return {"robot": section, **d.rescale(spec, move, scale)}


def _spec_with(name, space, overrides):
    spec = default_spec(name, space)
    unknown = sorted(set(overrides) - set(spec))
    if unknown:
        known = sorted(set(spec) - {"problem", "space"})
        raise ValueError(f"Unknown {name} setting(s) {unknown}; known settings are {known}")
    spec.update(overrides)
    return spec


def check_problem(name: str, space: str, **overrides: object) -> dict:
    """The validated spec of :func:`make_problem` with the same arguments, without building the problem (nothing
    is compiled or simulated); raises the same ValueError for a bad name, space or setting.
    """
    return _validate(_spec_with(name, space, overrides))


def warm_up(name: str | None = None, spaces=SPACES, notice=None) -> None:
    """Compile the episode kernels of ``spaces`` (on a first run, about a minute) or load them from numba's cache:
    one episode of problem ``name`` (default: the first registered, a kinematic one) with its initial weights in
    every space. Afterwards a first task runs as fast as any other. ``notice(text)``, if given, is told before a
    compilation starts.
    """
    if notice is not None and not policies.kernels_compiled():
        notice("first run: compiling the numerical kernels (about a minute on 2 cores, once per installation)")
    for space in spaces:
        problem = make_problem(name or PROBLEMS[0], space)
        problem.evaluate(problem.initial_weights)


def make_problem(name: str, space: str, **overrides: object) -> Problem:
    """Build a problem by name in a policy space, with optional overrides of its spec.

    Parameters
    ----------
    name : {"viapoint", "obstacle", "pendulum", "pouring"}
    space : {"joint", "cartesian-approx", "cartesian-exact"}
    **overrides
        Spec entries to replace, e.g. ``viapoints=[[0.5, 0.0, -0.5, 0.6]]`` or ``penalty_vel=0``.

    Raises
    ------
    ValueError
        Unknown problem, space or spec key, or a value of the wrong type or shape.
    """
    return _built(_spec_with(name, space, overrides))


#: Problems built by this thread, by spec (least recently used last out): a problem holds compiled settings, IK
#: workspaces and, for pouring, a physics client, so that one is neither rebuilt per use nor shared by threads.
_BUILT = threading.local()
CACHE_SIZE = 16


def _built(spec):
    """The problem of ``spec``, built once per thread and spec."""
    spec = _validate(spec)
    key = json.dumps(spec, sort_keys=True)
    cache = getattr(_BUILT, "problems", None)
    if cache is None:
        cache = _BUILT.problems = OrderedDict()
    problem = cache.get(key)
    if problem is None:
        problem = cache[key] = Problem(spec)
        if len(cache) > CACHE_SIZE:
            cache.popitem(last=False)
    cache.move_to_end(key)
    return problem


def problem_from_spec(spec: dict | str | bytes) -> Problem:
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
        return _built(spec)
    except ValueError:
        raise
    except Exception as exc:  # a spec that passes the schema but cannot be built
        raise ValueError(f"Invalid problem spec ({type(exc).__name__}: {str(exc)[:200]})") from exc
