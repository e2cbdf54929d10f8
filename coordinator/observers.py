"""Observers of the engine (:class:`coordinator.engine.Observer`): the progress bar and the Rerun recording."""
from __future__ import annotations

import os
import sys
import time

import numpy as np
from tqdm import tqdm

from .engine import Observer

__all__ = ["ProgressBar", "Recording", "silence"]


def silence(stream):
    """Point a standard stream whose reader is gone (a closed pipe) at /dev/null, so that writing, including the
    interpreter's final flush, no longer raises.
    """
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, stream.fileno())
        os.close(devnull)
    except (OSError, ValueError):  # pragma: no cover - not a real file descriptor
        pass


class ProgressBar(Observer):
    """A tqdm bar on stderr: episodes done, the mean best reward of each space and the live workers.

    The bar starts with the first result, so that its rate (and ETA) does not include the start-up (numba
    compilation on a first run, workers joining). A closed stderr ends the bar, never the job.
    """

    def __init__(self, desc, spaces, stream=None, factory=None):
        self.desc = desc
        self.spaces = list(spaces)
        self.stream = stream
        self.factory = tqdm if factory is None else factory  # e.g. tqdm.auto.tqdm: a widget in a notebook
        self.bar = None
        self._want = True
        self._last_postfix = 0.0

    def _start(self, engine):
        self._want = False
        try:
            self.bar = self.factory(total=engine.job.total_episodes, initial=engine.episodes_done - 1, unit="ep",
                            dynamic_ncols=True, desc=self.desc, file=self.stream)
        except OSError:
            self._drop()

    def _drop(self):
        self.bar = None
        silence(self.stream or sys.stderr)

    def postfix(self, engine):
        """The bar's text after the counts: each space's best reward so far."""
        parts = []
        for space in self.spaces:
            vals = [b for (s, _), b in engine.best.items() if s == space and np.isfinite(b)]
            if vals:
                parts.append(f"{space} {np.mean(vals):.3g}")
        parts.append(f"workers {len(engine.live_workers)}")
        return ", ".join(parts)

    def episode(self, engine, key, reward, trajectory):
        """Advance the bar by one episode."""
        if self.bar is None and self._want:
            self._start(engine)
        if self.bar is None:
            return
        try:
            self.bar.update(1)
            now = time.perf_counter()
            if now - self._last_postfix > 0.5:
                self._last_postfix = now
                self.bar.set_postfix_str(self.postfix(engine), refresh=False)
        except OSError:  # stderr went away (a closed pipe): keep working without the bar
            self._drop()

    def close(self, engine):
        """Close the bar with the final counts."""
        if self.bar is None:
            return
        try:
            self.bar.set_postfix_str(self.postfix(engine), refresh=False)
            self.bar.close()
        except OSError:
            self._drop()


class Recording(Observer):
    """Feeds a :class:`coordinator.recording.Recorder`: learning curves per generation, the best episode of every
    space whenever a run improves on it (from the trajectory its evaluation returned) and the service's throughput.

    Only the trajectories of episodes that beat the space's best so far are kept, until their generation
    completes.

    Parameters
    ----------
    recorder : coordinator.recording.Recorder
    engine : coordinator.engine.Engine
    history : list of dict, optional
        Journal records of earlier processes to log first (a resumed job whose recording starts now); the best
        episode among them is evaluated here, once, before any result is applied.
    caught_up : bool
        The recording continues an earlier process's recording: log only new data.
    """

    def __init__(self, recorder, engine, history=(), caught_up=False):
        self.recorder = recorder
        self._kept = {}  # (space, run) -> {candidate index: trajectory}
        self._last_service_log = 0.0
        if caught_up:
            recorder.catch_up()
        for rec in history:
            space = rec["space"]
            self._generation(engine, rec, lambda state, space=space: engine.trajectory(space, state.best_weights))

    def episode(self, engine, key, reward, trajectory):
        """Keep the trajectory of the episode until its generation is complete."""
        space, run, _, index = key
        kept = self._kept.setdefault((space, run), {})
        if trajectory and reward > self.recorder.best[space]:
            kept[index] = trajectory
        else:
            kept.pop(index, None)  # e.g. a re-evaluation after a worker lost the coordinator's trust

    def generation(self, engine, record):
        """Log the generation's band and a new best episode with its trajectory."""
        kept = self._kept.pop((record["space"], record["run"]), {})
        # a new best of the space is the best candidate of this generation: the space's best only grows
        self._generation(engine, record, lambda state: kept.get(int(np.argmax(record["rewards"]))))

    def _generation(self, engine, rec, best_trajectory):
        space, run = rec["space"], rec["run"]
        state = engine.job.runs[(space, run)]
        n = len(rec["rewards"])
        start = rec["generation"] * engine.job.config.popsize
        best_so_far = np.maximum.accumulate(state.history[:start + n])[start:]
        self.recorder.generation(space, run, rec["generation"], best_so_far)
        if state.best_reward > self.recorder.best[space]:
            self.recorder.improved(space, run, state.best_episode, state.best_reward, best_trajectory(state))
        now = time.perf_counter()
        if now - self._last_service_log > 1.0:
            self._last_service_log = now
            elapsed = now - engine.t0
            rate = engine.episodes_this_process / elapsed if elapsed > 0 else 0.0
            self.recorder.service(elapsed, rate, len(engine.live_workers))

    def close(self, engine):
        """Close the recording."""
        self.recorder.close()
