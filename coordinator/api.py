"""The Python API: an experiment from a script or a notebook, with the output folder, resume and determinism of
``approxik run`` (it runs the same coordinator, router and workers).

>>> from coordinator import Experiment
>>> results = Experiment("viapoint", spaces=["joint", "cartesian-approx"], runs=5, episodes=500).run(workers=2)
>>> results.table()                      # one row per episode (a pyarrow.Table)
>>> print(results.report())              # the table of ``approxik report``
>>> results.plot()                       # the learning curves (a matplotlib Figure)
>>> results.best_weights["joint", 0]     # the best weights of run 0 in joint space

Run again with the same arguments, an interrupted or finished experiment continues from its journal (``resume``):
a finished one returns its results at once, one stopped with Ctrl-C (or the notebook's stop button) goes on
where it stopped.
"""
from __future__ import annotations

import functools
import os
import signal
import threading
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from approxik import SPACES
from approxik.problems import definition, warm_up

from .experiment import ExperimentConfig, problem_overrides
from .folder import BEST, JOURNAL
from .observers import ProgressBar
from .scheduler import Scheduler
from .server import ProblemUnsupported
from .service import Coordinator

__all__ = ["Experiment", "Results"]


@dataclass
class Experiment:
    """One problem in several policy spaces, ``runs`` CMA-ES runs per space, ``episodes`` episodes per run.

    Parameters
    ----------
    problem : str
        A shipped problem (``approxik.PROBLEMS``) or a plug-in's (``"<distribution>:<name>"``).
    spaces : sequence of str
        Policy spaces (default: all three).
    runs : int
        Runs 0 .. runs - 1 per space; run r samples from ``RandomState(r)``.
    episodes : int, optional
        Episodes per run (default: the problem's reference budget).
    robot : str or dict, optional
        A shipped robot's name or a URDF section (:func:`approxik.robot.urdf_section`); default the iiwa 14.
    fit_task : bool
        Move the task's positions to the robot's reach (:func:`approxik.problems.for_robot`); ``settings`` win.
    settings : dict
        Problem-spec overrides (as ``--set``), e.g. ``{"penalty_vel": 0.0}``.
    out : str, optional
        The output folder (default: ``out/<problem>``); the same files as ``approxik run``.
    popsize, cma, failure_reward, max_attempts
        As the command line's ``--popsize``, ``--cma``, ``--failure-reward``, ``--max-attempts``.
    """

    problem: str
    spaces: list = field(default_factory=lambda: list(SPACES))
    runs: int = 30
    episodes: int | None = None
    robot: str | dict | None = None
    fit_task: bool = False
    settings: dict = field(default_factory=dict)
    out: str | None = None
    popsize: int = 21
    cma: str = "reference"
    failure_reward: float = -1e6
    max_attempts: int = 3

    def config(self) -> ExperimentConfig:
        """The :class:`coordinator.experiment.ExperimentConfig` (validated: ValueError naming the first bad
        option).
        """
        overrides = problem_overrides(self.problem, self.settings, self.robot, self.fit_task)
        episodes = self.episodes if self.episodes is not None else definition(self.problem).budget
        cfg = ExperimentConfig(problem=self.problem, spaces=list(self.spaces), runs=self.runs, episodes=episodes,
                               popsize=self.popsize, overrides=overrides, failure_reward=self.failure_reward,
                               max_attempts=self.max_attempts, cma=self.cma)
        cfg.validate()
        return cfg

    @property
    def out_dir(self) -> str:
        """Where the outputs go."""
        return self.out or os.path.join("out", self.problem)

    def run(self, workers: int | None = None, resume: bool | str = "auto", progress: bool = True,
            record: bool = True, verify: float = 0.0, engines: int = 0, lease_timeout: float = 60.0,
            serve_processes: int = 1) -> Results:
        """Run the experiment to its end on this machine and return its :class:`Results`.

        Parameters
        ----------
        workers : int, optional
            Worker processes behind a Zenoh router on loopback, both started here and stopped at the end
            (default: one per core); 0 evaluates in this process.
        resume : bool or "auto"
            Continue the experiment in ``out`` (True: it must be there; "auto": if it is there; False: start a
            new one, refused when the folder holds another experiment's journal).
        progress : bool
            Show a progress bar (a widget in a notebook, where ipywidgets is installed).
        record : bool
            Write the Rerun recording ``recording.rrd``.
        verify, engines, lease_timeout, serve_processes
            As ``--verify``, ``--engines``, ``--lease-timeout``, ``--serve-processes`` (more than one: with
            ``workers`` > 0).

        Returns
        -------
        Results
            With ``status`` "done", or "interrupted" after Ctrl-C / a notebook's stop (the outputs so far are
            written; run again to continue).

        Raises
        ------
        ValueError
            A bad option (nothing is written).
        coordinator.folder.OutputFolderError
            ``out`` holds another experiment or is used by another coordinator.
        coordinator.server.ProblemUnsupported
            A worker cannot run the problem (a plug-in it lacks).
        """
        from .launcher import run_embedded

        workers = (os.cpu_count() or 1) if workers is None else int(workers)
        if workers < 0:
            raise ValueError(f"Expected workers >= 0, got {workers}")
        if serve_processes != 1 and workers == 0:
            raise ValueError("serve_processes > 1 serves workers: give workers > 0 with it")
        if resume not in (True, False, "auto"):
            raise ValueError(f"Expected resume True, False or 'auto', got {resume!r}")
        cfg = self.config()
        out = self.out_dir
        if resume == "auto":
            resume = os.path.exists(os.path.join(out, JOURNAL))
        warm_up(spaces=cfg.spaces)  # compiled here once (a minute on a first run), then loaded by the workers
        coord = Coordinator(cfg, out, resume=resume, scheduler=Scheduler(max_attempts=cfg.max_attempts,
                                                                         lease_timeout=lease_timeout),
                            progress=False, record=record, verify=verify, engines=engines,
                            serve_processes=serve_processes)
        if progress:
            from tqdm.auto import tqdm

            coord.engine.observers.insert(0, ProgressBar(cfg.problem, cfg.spaces, factory=tqdm))
        try:
            with _stopped_by_interrupt(coord.stop_requested):
                status = run_embedded(coord, workers)
        except ProblemUnsupported:
            coord.give_up()
            raise
        except BaseException:
            coord.release()
            raise
        coord.finish(status)
        return Results(out, status)


@contextmanager
def _stopped_by_interrupt(event):
    """While inside, SIGINT (Ctrl-C, a notebook's stop button) sets ``event`` instead of raising
    KeyboardInterrupt in the middle of the serve loop; outside the main thread nothing changes.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, lambda signum, frame: event.set())
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


class Results:
    """The results in an output folder (of :meth:`Experiment.run`, ``approxik run`` or any coordinator).

    Parameters
    ----------
    out : str
        The output folder.
    status : str
        "done" or "interrupted" (read from ``summary.json`` when not given).

    Attributes
    ----------
    summary : dict
        ``summary.json``: options, environment, per space the best-so-far statistics, counters.
    """

    def __init__(self, out: str, status: str | None = None) -> None:
        from approxik.analysis import load

        self.out = out
        self.summary, self._cols = load(out)
        self.status = status if status is not None else self.summary.get("status", "done")

    @property
    def spaces(self) -> list:
        return list(self.summary["options"]["spaces"])

    def table(self):
        """One row per episode (``episodes.parquet``) as a ``pyarrow.Table``; ``.to_pandas()`` gives a DataFrame
        where pandas is installed.
        """
        import pyarrow.parquet as pq

        return pq.read_table(os.path.join(self.out, "episodes.parquet"))

    @property
    def curves(self) -> dict:
        """space -> best-so-far reward per run and episode, array (runs, episodes)."""
        from approxik.analysis import best_so_far_curves

        return {s: best_so_far_curves(self._cols, s) for s in self.spaces}

    def report(self, thresholds=None) -> str:
        """The Markdown table of ``approxik report``: mean +- s.e.m. of the best-so-far reward at selected
        episodes and the median episodes to reach each threshold (default: the problem's).
        """
        from approxik.analysis import report_table

        return report_table(self.summary, self._cols, thresholds)

    def plot(self, path: str | None = None):
        """The learning curves (mean +- s.e.m. per space) as a matplotlib Figure; with ``path`` also saved there
        (PNG and SVG).
        """
        from approxik.analysis import learning_curves_figure, save_figure

        fig = learning_curves_figure(self.summary, self._cols)
        if path is not None:
            save_figure(fig, path)
        return fig

    @functools.cached_property
    def best_weights(self) -> dict:
        """(space, run) -> the best weights of that run, array (n_weights,)."""
        return {key: value[0] for key, value in self._best.items()}

    @functools.cached_property
    def best_rewards(self) -> dict:
        """(space, run) -> (best reward, the episode it came from)."""
        return {key: (value[1], value[2]) for key, value in self._best.items()}

    @functools.cached_property
    def _best(self):
        out = {}
        with np.load(os.path.join(self.out, BEST)) as data:
            for name in data.files:
                space, run, what = name.rsplit("/", 2)
                out.setdefault((space, int(run)), {})[what] = data[name]
        return {key: (v["weights"], float(v["reward"]), int(v["episode"])) for key, v in sorted(out.items())}

    def __repr__(self):
        lines = [f"Results({self.out!r}, {self.status}): {self.summary['options']['problem']}, "
                 f"{self.summary.get('episodes', '?')} episodes"]
        for space, curves in self.curves.items():
            if curves.size:
                last = curves[:, -1]
                lines.append(f"  {space:17s} best-so-far {last.mean():.4g} over {len(last)} runs")
        return "\n".join(lines)

