"""A parameter sweep: evaluate one weight vector per space with one weight shifted over a range of offsets.

It is a job (:class:`coordinator.engine.Job`) like :class:`coordinator.experiment.ExperimentJob`, so its evaluations go
through the scheduler and the workers like any other work. The paper's reward-surface figure (g) is a sweep of
weight 50 of the best policy after 1000 episodes over -3000 .. 3000.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field

import numpy as np

import approxik
from protocol import Task

from .experiment import spec_key
from .strategies import candidates_digest

__all__ = ["Sweep", "SweepConfig", "parse_offsets"]


def parse_offsets(text):
    """``"START:STOP:NUM"`` -> ``numpy.linspace(START, STOP, NUM)``; raises ValueError on bad input."""
    parts = str(text).split(":")
    if len(parts) != 3:
        raise ValueError(f"Expected offsets as START:STOP:NUM, got {text!r}")
    try:
        start, stop, num = float(parts[0]), float(parts[1]), int(parts[2])
    except ValueError as exc:
        raise ValueError(f"Expected offsets as START:STOP:NUM with numbers, got {text!r}") from exc
    if num < 2 or not (np.isfinite(start) and np.isfinite(stop)):
        raise ValueError(f"Expected finite START, STOP and NUM >= 2, got {text!r}")
    return np.linspace(start, stop, num)


@dataclass
class SweepConfig:
    """The sweep's definition: per space a base weight vector, the swept index and the offsets."""

    problem: str
    spaces: list
    weight_index: int
    offsets: list
    base_weights: dict  # space -> list of floats
    overrides: dict = field(default_factory=dict)
    failure_reward: float = -1e6
    max_attempts: int = 3
    runs: int = 1

    @property
    def episodes(self):
        return len(self.offsets)

    @property
    def popsize(self):
        return len(self.offsets)

    def to_dict(self):
        """The options as plain data (JSON-ready)."""
        return asdict(self)

    @property
    def experiment_id(self):
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return "sweep-" + hashlib.sha256(text.encode()).hexdigest()[:16]


class _SweepState:
    def __init__(self, sweep, space, problem, base):
        self.space = space
        self.run = 0
        self.generation = 0
        self.problem = problem
        self.spec_key = spec_key(problem.spec)
        self.X = np.tile(base, (len(sweep.config.offsets), 1))
        self.X[:, sweep.config.weight_index] += np.asarray(sweep.config.offsets)
        self.rewards = [None] * len(self.X)
        self.records = [None] * len(self.X)
        self.history = []
        self.best_reward = -np.inf  # a sweep learns nothing: no best sample (best.npz stays empty)
        self.best_weights = None
        self.best_episode = 0
        self.done = False
        self.experiment_id = sweep.id

    def _task(self, i):
        return Task(self.experiment_id, self.space, 0, 0, i, 0, self.problem.spec, self.spec_key, self.X[i])

    def tasks(self):
        if self.done:
            return []
        return [self._task(i) for i, r in enumerate(self.rewards) if r is None]

    def unrecord_by(self, worker):
        """Forget the rewards ``worker`` delivered (it is no longer trusted); returns their tasks."""
        if self.done:
            return []
        forget = [i for i, info in enumerate(self.records)
                  if self.rewards[i] is not None and isinstance(info, dict) and info.get("worker") == worker]
        for i in forget:
            self.rewards[i] = self.records[i] = None
        return [self._task(i) for i in forget]

    def record(self, index, reward, info):
        self.rewards[index] = float(reward)
        self.records[index] = info
        if any(r is None for r in self.rewards):
            return None
        return self._finish()

    def _finish(self):
        rec = {"space": self.space, "run": 0, "generation": 0, "digest": candidates_digest(self.X),
               "rewards": list(self.rewards), "info": list(self.records)}
        self.history = list(self.rewards)
        self.done = True
        return rec

    def replay(self, rec):
        if rec["digest"] != candidates_digest(self.X):
            raise ValueError(f"Sweep journal for {self.space} does not match these candidates; cannot resume")
        self.rewards, self.records = list(rec["rewards"]), list(rec["info"])
        return self._finish()


class Sweep:
    """All evaluations of a sweep (a :class:`coordinator.engine.Job`)."""

    def __init__(self, config: SweepConfig):
        approxik.problems.definition(config.problem)  # ValueError naming the known problems
        self.config = config
        self.id = config.experiment_id
        self.problems = {s: approxik.make_problem(config.problem, s, **config.overrides) for s in config.spaces}
        self.runs = {}
        for s in config.spaces:
            base = self.problems[s].check_weights(config.base_weights[s])
            if not 0 <= config.weight_index < len(base):
                raise ValueError(f"Expected --weight-index in [0, {len(base) - 1}] for {s}, got {config.weight_index}")
            self.runs[(s, 0)] = _SweepState(self, s, self.problems[s], base)
        self.generation_records = []

    @property
    def total_episodes(self):
        return len(self.runs) * len(self.config.offsets)

    @property
    def done(self):
        return all(st.done for st in self.runs.values())

    def pending_tasks(self):
        """Tasks without a reward yet."""
        return [t for st in self.runs.values() for t in st.tasks()]

    def record(self, space, run, generation, index, reward, info):
        """Store one episode's reward; returns the journal record once every offset of the space has one."""
        state = self.runs[(space, run)]
        if generation != 0 or state.done:
            raise ValueError(f"Result for {space}/{run}/{generation}/{index} does not belong to this sweep")
        rec = state.record(index, reward, info)
        if rec is not None:
            self.generation_records.append(rec)
        return rec

    def tell(self, record):
        """A sweep has no strategy to tell."""

    def poll(self, timeout=0.0):
        """A sweep's tasks are all known at the start: nothing becomes ready later."""
        return []

    def set_notify(self, callback):
        """Nothing becomes ready later, so ``callback`` is never called."""

    def unrecord_by(self, worker):
        """Tasks whose rewards from ``worker`` were forgotten."""
        return [t for st in self.runs.values() for t in st.unrecord_by(worker)]

    def replay(self, records):
        """Re-apply journal records (resume)."""
        for rec in records:
            self.runs[(rec["space"], rec["run"])].replay(rec)
            self.generation_records.append(rec)

    def episodes_done(self):
        """Episodes with a reward."""
        return sum(len(st.history) for st in self.runs.values())
