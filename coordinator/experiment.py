"""An experiment: one problem, several policy spaces, R independent CMA-ES runs per space, E episodes per run.

Each run is a pycma CMA-ES (update rules of the ``cma`` preset, see :mod:`coordinator.cmaes`) with mean = the
problem's ``initial_weights``, step size = its ``initial_sigma`` and a private sampling stream
``numpy.random.RandomState(run).randn``, so run r's first generation equals the reference implementation's run r
(exactly with the reference preset, which starts from C = I; pycma's own preset spreads the initial eigenvalues by
up to 1e-4). CMA-ES is told -reward in candidate order. With E episodes a run has ceil(E / popsize) generations; the
last one is evaluated only up to episode E and never told, like the reference's budget.

The state of every run is a pure function of the rewards it has been told, so an experiment is resumed by
replaying its journal: the same asks, the same tells, bit-identical CMA-ES states, without pickling megabytes of
covariance per generation. CMA-ES's linear algebra runs with single-threaded BLAS so that the results do not
depend on the process's thread settings (they can still differ in the last bits between BLAS builds).
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field, fields

import numpy as np

import approxik
from approxik.problems import check_problem, for_robot
from protocol import Task

from . import cmaes
from .strategies import Strategies, candidates_digest, make_pool

__all__ = ["ExperimentConfig", "ExperimentJob", "RunState", "problem_overrides"]


@dataclass
class ExperimentConfig:
    """Everything that defines an experiment's results (not how fast or where it runs).

    Attributes
    ----------
    problem : str
    spaces : list of str
    runs : int
        Runs 0 .. runs - 1 per space; run r samples from RandomState(r).
    episodes : int
        Episodes per run.
    popsize : int
        CMA-ES population size (21 in the reference for 300 and 350 weights).
    overrides : dict
        Problem-spec overrides (see :func:`approxik.make_problem`).
    failure_reward : float
        Reward given to a task that failed ``max_attempts`` times (finite, never NaN).
    max_attempts : int
    cma : {"reference", "pycma"}
        CMA-ES (:mod:`coordinator.cmaes`): the reference experiments' in NumPy (default) or pycma with its own
        update rules. Both refresh the eigendecomposition of C on the reference's schedule (about every 11-12
        generations for 300 and 350 weights instead of pycma's 3 to 4).
    cma_options : dict
        Extra pycma options (``cma="pycma"`` only), applied on top of the preset.
    """

    problem: str
    spaces: list = field(default_factory=lambda: list(approxik.SPACES))
    runs: int = 30
    episodes: int = 2000
    popsize: int = 21
    overrides: dict = field(default_factory=dict)
    failure_reward: float = -1e6
    max_attempts: int = 3
    cma: str = "reference"
    cma_options: dict = field(default_factory=dict)

    def validate(self):
        """Raise ValueError naming the first bad option."""
        approxik.problems.definition(self.problem)  # ValueError naming the known problems
        if not self.spaces:
            raise ValueError("Expected at least one policy space")
        for s in self.spaces:
            if s not in approxik.SPACES:
                raise ValueError(f"Unknown policy space {s!r}; expected one of {', '.join(approxik.SPACES)}")
        if len(set(self.spaces)) != len(self.spaces):
            raise ValueError(f"Policy spaces given twice: {self.spaces}")
        for name in ("runs", "episodes", "popsize", "max_attempts"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise ValueError(f"Expected a positive integer for {name}, got {v!r}")
        if self.popsize < 2:
            raise ValueError(f"Expected popsize >= 2, got {self.popsize}")
        if self.cma not in cmaes.PRESETS:
            raise ValueError(f"Unknown CMA-ES preset {self.cma!r}; expected one of {', '.join(cmaes.PRESETS)}")
        if not isinstance(self.cma_options, dict):
            raise ValueError(f"Expected cma_options as a dict, got {type(self.cma_options).__name__}")
        if self.cma_options and self.cma == "reference":
            raise ValueError("cma_options are pycma options: they need cma='pycma' (the reference preset has none)")
        if not math.isfinite(self.failure_reward):
            raise ValueError(f"Expected a finite failure_reward, got {self.failure_reward}")
        for s in self.spaces:  # checked without building the problems (which compiles the kernels on a first run)
            check_problem(self.problem, s, **self.overrides)
        return self

    def to_dict(self):
        """The options as plain data (JSON-ready)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d):
        """Options from :meth:`to_dict`'s data; ValueError for unknown keys."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"Unknown experiment option(s) {unknown}; expected some of {sorted(known)}")
        if "cma" not in d:  # written before presets existed: those runs used pycma's own rules
            d = dict(d, cma="pycma")
        return cls(**d)

    @property
    def experiment_id(self):
        """A digest of the options that determine the results."""
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def problem_overrides(problem, settings, robot=None, fit_task=False, parse=None,
                      names=("robot=...", "settings={'robot': ...}")):
    """The problem-spec overrides of an experiment: ``settings`` with ``robot`` (a robot section, or what
    ``parse`` turns into one) and, with ``fit_task``, the task moved to the robot (:func:`approxik.problems.for_robot`;
    ``settings`` win). ``names`` are how the caller's user gives the robot, for the error when both are given.
    """
    overrides = dict(settings)
    if robot is not None and "robot" in overrides:
        raise ValueError(f"Expected the robot once: {names[0]} or {names[1]}, not both")
    if robot is not None and parse is not None:
        robot = parse(robot)
    if fit_task:
        return {**for_robot(problem, overrides.get("robot", "iiwa14") if robot is None else robot), **overrides}
    if robot is not None:
        overrides["robot"] = robot
    return overrides


def spec_key(spec):
    """Short digest of a problem spec, used by workers to cache built problems."""
    return hashlib.sha256(json.dumps(spec, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:16]


class RunState:
    """One CMA-ES run's bookkeeping: the current generation's candidates and the rewards received so far.

    Its strategy lives in a pool (:mod:`coordinator.strategies`): after a generation completes, the run waits
    (``X`` is None) until the pool has asked its successor.
    """

    def __init__(self, experiment_id, config, space, run, problem):
        self.experiment_id = experiment_id
        self.space = space
        self.run = run
        self.popsize = config.popsize
        self.episodes = config.episodes
        self.problem = problem
        self.spec_key = spec_key(problem.spec)
        self.generation = -1
        self.X = None
        self.digest = None
        self.rewards = None
        self.records = None
        self.missing = 0
        self.history = []  # per-episode rewards of this run, in episode order
        self.best_reward = -np.inf
        self.best_weights = None
        self.best_episode = 0
        self.done = False

    @property
    def n_generations(self):
        return math.ceil(self.episodes / self.popsize)

    def _size(self, generation):
        return min(self.popsize, self.episodes - generation * self.popsize)

    def receive(self, generation, X, digest=None):
        """The pool asked ``generation``'s candidates (None: the run is complete); ``digest`` is theirs
        (:func:`coordinator.strategies.candidates_digest`; None: taken when the generation completes).
        """
        self.generation = generation
        if X is None or generation >= self.n_generations:
            self.done = True
            self.X = None
            return
        self.X = np.asarray(X)
        self.digest = digest
        n = self._size(generation)
        self.rewards = [None] * n
        self.records = [None] * n
        self.missing = n  # rewards still to come in this generation

    def tasks(self):
        """Tasks for the candidates of the current generation that have no reward yet."""
        if self.done or self.X is None:
            return []
        return [
            Task(self.experiment_id, self.space, self.run, self.generation, i, 0, self.problem.spec, self.spec_key,
                 self.X[i])
            for i in range(len(self.rewards)) if self.rewards[i] is None
        ]

    def record(self, index, reward, info):
        """Store candidate ``index``'s reward; returns the generation record when the generation is complete."""
        if self.rewards[index] is not None:
            raise ValueError(f"Reward for {self.space}/{self.run}/{self.generation}/{index} recorded twice")
        self.rewards[index] = float(reward)
        self.records[index] = info
        self.missing -= 1
        if self.missing:
            return None
        return self.finish_generation()

    def unrecord_by(self, worker):
        """Forget the rewards of the current generation that ``worker`` delivered (it is no longer trusted);
        returns their tasks, to be evaluated again.
        """
        if self.done or self.X is None:
            return []
        tasks = []
        for i, info in enumerate(self.records):
            if self.rewards[i] is not None and isinstance(info, dict) and info.get("worker") == worker:
                self.rewards[i] = None
                self.records[i] = None
                self.missing += 1
                tasks.append(Task(self.experiment_id, self.space, self.run, self.generation, i, 0, self.problem.spec,
                                  self.spec_key, self.X[i]))
        return tasks

    def finish_generation(self):
        """Close the current generation (the run then waits for its successor); returns the journal record."""
        rec = {
            "space": self.space, "run": self.run, "generation": self.generation,
            "digest": self.digest or candidates_digest(self.X), "rewards": list(self.rewards),
            "info": list(self.records),
        }
        self._close(self.X[int(np.argmax(self.rewards))])
        return rec

    def _close(self, best_row):
        """Book the completed generation's rewards; ``best_row`` is the candidate of its best reward."""
        i = int(np.argmax(self.rewards))
        if self.rewards[i] > self.best_reward:  # the best sample ever evaluated, as the reference reports it
            self.best_reward = float(self.rewards[i])
            self.best_weights = np.array(best_row, dtype=np.float64)
            self.best_episode = len(self.history) + i + 1
        self.history.extend(self.rewards)
        self.X = None
        if self.generation + 1 >= self.n_generations:
            self.done = True

    def book(self, rec, best_row):
        """Take a generation completed elsewhere (by a serve process of its own): its journal ``rec`` and
        ``best_row``, the run's best candidate so far after it (used only when the generation improved on it).
        """
        if self.X is not None:  # the generation asked here is the one completed elsewhere: close it as a replay
            self.generation, self.X = self.generation - 1, None
        self.replay(rec, best_row)

    def replay(self, rec, best_row):
        """Re-apply a journal record of the current generation (resume); the pool has replayed the strategy."""
        if rec["generation"] != self.generation + 1 or len(rec["rewards"]) != self._size(rec["generation"]):
            raise ValueError(f"Journal record {rec['space']}/{rec['run']}/{rec['generation']} does not follow "
                             f"generation {self.generation}")
        self.generation = rec["generation"]
        self.rewards = list(rec["rewards"])
        self.records = list(rec["info"])
        self._close(best_row)


class ExperimentJob:
    """All runs of an experiment and the rewards they received (a :class:`coordinator.engine.Job`).

    Parameters
    ----------
    config : ExperimentConfig
    engines : int, optional (default: 0)
        Processes the CMA-ES strategies are sharded over (0: this process); results do not depend on it.
    runs : list of (str, int), optional
        Only these (space, run) of the experiment (a serve process's share, see :mod:`coordinator.shards`);
        default: all.
    """

    def __init__(self, config, engines=0, runs=None):
        self.config = config.validate()
        self.id = config.experiment_id
        self.problems = {s: approxik.make_problem(config.problem, s, **config.overrides) for s in config.spaces}
        every = [(s, r) for s in config.spaces for r in range(config.runs)]
        if runs is not None:
            wanted = set(map(tuple, runs))
            unknown = sorted(wanted - set(every))
            if unknown:
                raise ValueError(f"Runs {unknown} are not runs of this experiment (spaces {config.spaces}, "
                                 f"runs 0..{config.runs - 1})")
            every = [k for k in every if k in wanted]
        self.runs = {(s, r): RunState(self.id, config, s, r, self.problems[s]) for s, r in every}
        self.generation_records = []
        starts = {key: (self.problems[key[0]].initial_weights, self.problems[key[0]].initial_sigma)
                  for key in self.runs}
        self._pool_config = {"cma": config.cma, "cma_options": config.cma_options, "popsize": config.popsize,
                             "episodes": config.episodes}
        self.pool = make_pool(self._pool_config, starts, engines)
        try:
            for key, X in self.pool.start().items():
                self.runs[key].receive(0, X)
        except BaseException:
            self.close()
            raise

    def cma_effective(self):
        """Per space, the update-rule settings its strategies run with (see :func:`coordinator.cmaes.effective_options`;
        the same for every run of a space).
        """
        out = {}
        for space, problem in self.problems.items():
            probe = Strategies(self._pool_config, {(space, 0): (problem.initial_weights, problem.initial_sigma)})
            out[space] = cmaes.effective_options(probe.es[(space, 0)])
        return out

    @property
    def engines(self):
        """Engine processes of the strategies (0: this process)."""
        return self.pool.engines

    @property
    def total_episodes(self):
        return len(self.runs) * self.config.episodes

    @property
    def done(self):
        return all(r.done for r in self.runs.values())

    def pending_tasks(self):
        """Tasks of every run's current generation (in run order)."""
        tasks = []
        for state in self.runs.values():
            tasks.extend(state.tasks())
        return tasks

    def record(self, space, run, generation, index, reward, info):
        """Store one episode's reward; returns the journal record of the generation it completed, or None."""
        state = self.runs[(space, run)]
        if generation != state.generation or state.done or state.X is None:
            raise ValueError(f"Result for {space}/{run}/{generation}/{index} does not belong to the current "
                             f"generation {state.generation}")
        rec = state.record(index, reward, info)
        if rec is not None:
            self.generation_records.append(rec)
        return rec

    def book(self, record, best_row):
        """Take a generation completed by a serve process of its own (see :meth:`RunState.book`)."""
        self.runs[(record["space"], record["run"])].book(record, best_row)
        self.generation_records.append(record)

    def tell(self, record):
        """Give a completed generation's rewards to its run's strategy (unless the run is complete); the next
        generation's tasks come from :meth:`poll`.
        """
        key = (record["space"], record["run"])
        if not self.runs[key].done:
            self.pool.tell(key, record["generation"], record["rewards"])

    def poll(self, timeout=0.0):
        """Tasks of the generations the pool has asked since the last call (waits up to ``timeout`` seconds for
        the first).
        """
        tasks = []
        for key, generation, X, digest in self.pool.collect(timeout):
            state = self.runs[key]
            state.receive(generation, X, digest)
            tasks.extend(state.tasks())
        return tasks

    def set_notify(self, callback):
        """Call ``callback()`` (from any thread) when :meth:`poll` has new tasks."""
        self.pool.set_notify(callback)

    def unrecord_by(self, worker):
        """Tasks whose rewards from ``worker`` in the current generations were forgotten (see RunState)."""
        return [t for state in self.runs.values() for t in state.unrecord_by(worker)]

    def replay(self, records):
        """Apply journal records (in their written order) to rebuild every run's state."""
        by_run = {}
        for rec in records:
            key = (rec["space"], rec["run"])
            if key not in self.runs:
                raise ValueError(f"Journal record for unknown run {rec['space']}/{rec['run']}")
            if rec["generation"] != len(by_run.get(key, [])):
                raise ValueError(f"Journal record {rec['space']}/{rec['run']}/{rec['generation']} does not follow "
                                 f"generation {len(by_run.get(key, [])) - 1}")
            by_run.setdefault(key, []).append(rec)
        replayed = self.pool.replay(by_run)
        for key, recs in by_run.items():
            state = self.runs[key]
            X, best_rows = replayed[key]
            state.generation = -1
            for rec, row in zip(recs, best_rows):
                state.replay(rec, row)
            if not state.done:
                state.receive(state.generation + 1, X)
        self.generation_records.extend(records)

    def episodes_done(self):
        """Episodes of completed generations."""
        return sum(len(r.history) for r in self.runs.values())

    def close(self):
        """End the engine processes."""
        self.pool.close()
