"""The engine: a job's bookkeeping between the scheduler and wherever its tasks are evaluated.

A job (:class:`Job`: an :class:`coordinator.experiment.Experiment` or a :class:`coordinator.sweep.Sweep`) says which
tasks to evaluate and takes their rewards; the :class:`Engine` queues the tasks in a
:class:`coordinator.scheduler.Scheduler`, applies the results of whoever evaluated them (the Zenoh server's workers
or :meth:`Engine.run_in_process`), checks a share of them a second time (``verify``), journals every completed
generation and tells its observers (progress bar, recording; :mod:`coordinator.observers`) what happened. It does
no networking and writes no files itself, so it runs without Zenoh and an output folder.
"""
from __future__ import annotations

import logging
import random
import time
from typing import Protocol, runtime_checkable

import numpy as np

from protocol import STATUS_OK, Result, rollout_trajectory

from .scheduler import OutcomeStatus

__all__ = ["Job", "Observer", "Engine", "evaluate_locally"]

log = logging.getLogger("approxik.coordinator")

#: Worker names of the evaluations this process does itself (they are never verified or distrusted).
IN_PROCESS = "in-process"
COORDINATOR = "coordinator"


@runtime_checkable
class Job(Protocol):
    """What the engine needs of a job.

    Attributes
    ----------
    id : str
        Digest of the options that determine the results (the journal's and the tasks' ``experiment``).
    config
        The job's configuration: ``to_dict()``, ``spaces``, ``runs``, ``episodes``, ``popsize``, ``problem``,
        ``failure_reward`` and ``max_attempts``.
    problems : dict
        Space -> :class:`approxik.Problem`.
    runs : dict
        (space, run) -> run state with ``history`` (rewards in episode order), ``best_reward``,
        ``best_weights``, ``best_episode``, ``records`` (infos of the current generation) and ``done``.
    generation_records : list of dict
        Journal records of the completed generations, in completion order.
    total_episodes : int
    done : bool
    """

    id: str
    problems: dict
    runs: dict
    generation_records: list

    @property
    def total_episodes(self) -> int: ...

    @property
    def done(self) -> bool: ...

    def pending_tasks(self) -> list:
        """Tasks (:class:`protocol.Task`) of the current generations without a reward yet."""

    def record(self, space, run, generation, index, reward, info) -> tuple:
        """Store one episode's reward; returns (journal record of the completed generation or None, new tasks).
        Raises ValueError or KeyError for an episode that is not outstanding.
        """

    def poll(self, timeout=0.0) -> list:
        """Tasks that became ready since the last call (an experiment's next generations, asked by its strategy
        pool); waits up to ``timeout`` seconds for the first.
        """

    def set_notify(self, callback) -> None:
        """Call ``callback()`` (from any thread) whenever :meth:`poll` has new tasks; None: stop calling."""

    def unrecord_by(self, worker) -> list:
        """Forget the rewards of the current generations that ``worker`` delivered; returns their tasks."""

    def replay(self, records) -> None:
        """Re-apply journal records (resume)."""

    def episodes_done(self) -> int:
        """Episodes of completed generations."""


class Observer:
    """Receives the engine's events; every method does nothing unless overridden.

    Events are delivered on the thread that applies results (the serve loop or the in-process loop), so an
    observer must be quick and must never evaluate an episode.
    """

    def episode(self, engine, key, reward, trajectory):
        """The reward of episode ``key`` = (space, run, generation, index) was recorded; ``trajectory`` is what
        its evaluation returned (:func:`protocol.rollout_trajectory`, empty when the task did not ask or failed).
        """

    def generation(self, engine, record):
        """A generation completed (its journal ``record`` is written, the next generation's tasks are queued)."""

    def close(self, engine):
        """The job's outputs are being written: flush and close."""


def evaluate_locally(problem, task, worker):
    """Evaluate ``task`` in this process like a worker does: a :class:`protocol.Result` from ``worker``, with the
    trajectory when the task asks for it.
    """
    t0 = time.perf_counter()
    if task.trajectory:
        rollout = problem.rollout(task.weights)
        reward, trajectory = rollout.reward, rollout_trajectory(rollout)
    else:
        reward, trajectory = problem.evaluate(task.weights), {}
    return Result(task.experiment, task.space, task.run, task.generation, task.index, task.attempt, STATUS_OK,
                  reward, "", worker, time.perf_counter() - t0, trajectory)


class Engine:
    """Runs a job's tasks through a scheduler and applies the results.

    Parameters
    ----------
    job : Job
    scheduler : coordinator.scheduler.Scheduler
    journal : object with ``append(record)``, optional
        Where completed generations are written (an :class:`coordinator.folder.OutputFolder`); nowhere if None.
    verify : float
        Share of episodes evaluated a second time by another worker before their reward counts (rollouts are
        bit-deterministic). On a mismatch the engine evaluates the episode itself; a worker that delivered a
        wrong reward is no longer trusted: its results of the current generations are dropped and evaluated again,
        its leases are taken back and its later results rejected.
    trajectories : bool
        Tasks ask for the trajectory of their episode (for a recording).
    observers : list of Observer

    Attributes
    ----------
    counters : dict
        Event counts (accepted results, duplicates, retries, ...; the server adds its own) for ``summary.json``.
    live_workers : set
        The workers the server currently sees (kept by the server; empty in-process).
    untrusted : set
        Workers whose results are rejected.
    best : dict
        (space, run) -> best reward so far.
    """

    def __init__(self, job, scheduler, journal=None, verify=0.0, trajectories=False, observers=()):
        if not 0.0 <= float(verify) <= 1.0:
            raise ValueError(f"Expected --verify in [0, 1], got {verify!r}")
        self.job = job
        self.scheduler = scheduler
        self.journal = journal
        self.verify = float(verify)
        self.trajectories = bool(trajectories)
        self.observers = list(observers)
        self.counters = {"accepted": 0, "duplicates": 0, "retries": 0, "failed": 0, "malformed": 0,
                         "lost_leases": 0, "stale": 0, "rejected": 0, "requeued_lost": 0, "handler_errors": 0,
                         "verified": 0, "mismatches": 0, "untrusted_results": 0, "isolated": 0,
                         "freezes": 0}
        self.live_workers = set()
        self.untrusted = set()
        self._warned = {}
        self._verify_rng = random.Random(job.id)  # which episodes are checked: reproducible
        self._held = {}  # key -> (first result, its task): waiting for the second opinion
        self.best = {key: (max(st.history) if st.history else -np.inf) for key, st in job.runs.items()}
        self.episodes_done = job.episodes_done()
        self.episodes_at_start = self.episodes_done
        self.t0 = time.perf_counter()
        self._queue(job.pending_tasks())

    @property
    def done(self):
        return self.job.done

    @property
    def episodes_this_process(self):
        return self.episodes_done - self.episodes_at_start

    def _queue(self, tasks, **kw):
        for task in tasks:
            task.trajectory = self.trajectories
        self.scheduler.add(tasks, **kw)

    # -- results --------------------------------------------------------------------------------------------------
    def _record(self, key, reward, info, trajectory=None):
        space, run, generation, index = key
        rec, new_tasks = self.job.record(space, run, generation, index, reward, info)
        self.best[(space, run)] = max(self.best[(space, run)], reward)
        self.episodes_done += 1
        for observer in self.observers:
            observer.episode(self, key, reward, trajectory or {})
        if rec is not None:
            if self.journal is not None:
                self.journal.append(rec)
            self._queue(list(new_tasks) + self.job.poll())
            for observer in self.observers:
                observer.generation(self, rec)

    def _apply(self, outcome):
        if outcome.status == OutcomeStatus.ACCEPTED:
            r = outcome.result
            self.counters["accepted"] += 1
            if outcome.key in self._held:
                self._settle(outcome.key, r)
            elif self.verify and r.worker != IN_PROCESS and self._verify_rng.random() < self.verify:
                self._held[outcome.key] = (r, outcome.task)
                self._queue([outcome.task], exclude={r.worker}, front=True)  # a second opinion, elsewhere
            else:
                self._record(outcome.key, r.reward, {"status": "ok", "worker": r.worker,
                                                     "eval_seconds": r.eval_seconds, "attempts": outcome.attempts},
                             r.trajectory)
        elif outcome.status == OutcomeStatus.DUPLICATE:
            self.counters["duplicates"] += 1
        elif outcome.status == OutcomeStatus.REJECTED:
            self.counters["rejected"] += 1
            self.warn_once("rejected", "rejected a result for %s from %r: not from the holder of its lease "
                           "(counted in summary.json as 'rejected')", "/".join(map(str, outcome.key)),
                           outcome.result.worker)
        elif outcome.status == OutcomeStatus.STALE:  # a late answer to another coordinator (before a resume)
            self.counters["stale"] += 1
            self.warn_once("stale", "ignored a result for %s from %r: for a lease of another coordinator (e.g. the "
                           "one before this resume; counted in summary.json as 'stale')",
                           "/".join(map(str, outcome.key)), outcome.result.worker)
        elif outcome.status == OutcomeStatus.REQUEUED:
            self.counters["requeued_lost"] += 1
        elif outcome.status == OutcomeStatus.ISOLATED:
            self.counters["isolated"] += 1
        elif outcome.status == OutcomeStatus.RETRY:
            self.counters["retries"] += 1
            log.warning("task %s: attempt %d failed (%s)", "/".join(map(str, outcome.key)), outcome.attempts,
                        outcome.errors[-1])
        elif outcome.status == OutcomeStatus.FAILED:
            self.counters["failed"] += 1
            failure_reward = self.job.config.failure_reward
            log.error("task %s failed %d times (%s); recorded with reward %g", "/".join(map(str, outcome.key)),
                      len(outcome.errors), outcome.errors[-1], failure_reward)
            self._record(outcome.key, failure_reward,
                         {"status": "failed", "worker": "", "eval_seconds": 0.0, "attempts": len(outcome.errors),
                          "error": outcome.errors[-1][:500]})

    def pump(self, timeout=0.0):
        """Queue the tasks the job has made ready (the next generations of runs whose strategies live in engine
        processes); returns how many.
        """
        tasks = self.job.poll(timeout)
        self._queue(tasks)
        return len(tasks)

    def handle_result(self, result, lease_id=None, token=None):
        """Apply one worker result (a :class:`protocol.Result`) claimed to answer lease ``lease_id`` with
        ``token``; returns the outcome status.
        """
        if result.experiment != self.job.id:
            self.counters["stale"] += 1
            return OutcomeStatus.STALE
        if result.worker in self.untrusted:
            self.counters["untrusted_results"] += 1
            return OutcomeStatus.REJECTED
        outcome = self.scheduler.complete(result, result.status == STATUS_OK, lease_id, token)
        if outcome.status == OutcomeStatus.RETRY and result.status != STATUS_OK:
            log.warning("worker %s: %s", result.worker, result.error)
        self._apply(outcome)
        return outcome.status

    def handle_lost(self, outcomes):
        """Apply the outcomes of lost leases (a vanished worker, an expired or revoked lease)."""
        if outcomes:
            self.counters["lost_leases"] += 1
            self.warn_once("lost", "a lease was lost (worker gone, expired or no longer trusted): %d task(s) "
                           "re-queued; a lost lease counts as an attempt only for a task evaluated alone",
                           len(outcomes))
        for outcome in outcomes:
            self._apply(outcome)

    def warn_once(self, topic, message, *args):
        """Log a warning the first time (and every 1000th time) a kind of event happens."""
        n = self._warned.get(topic, 0)
        self._warned[topic] = n + 1
        if n % 1000 == 0:
            log.warning(message + (f" [{n + 1} so far]" if n else ""), *args)

    # -- verification ---------------------------------------------------------------------------------------------
    def _settle(self, key, second):
        """Compare a held result with its second opinion; record the agreed reward or referee."""
        first, task = self._held.pop(key)
        info = {"status": "ok", "worker": first.worker, "eval_seconds": first.eval_seconds, "attempts": 2,
                "verified_by": second.worker}
        if first.reward == second.reward:
            self.counters["verified"] += 1
            self._record(key, first.reward, info, first.trajectory or second.trajectory)
            return
        self.counters["mismatches"] += 1
        referee = evaluate_locally(self.job.problems[task.space], task, COORDINATOR)  # the coordinator referees
        reward = referee.reward
        for r in (first, second):
            if r.reward != reward and r.worker not in (COORDINATOR, IN_PROCESS):
                self._untrust(r.worker, f"reward {r.reward!r} for {'/'.join(map(str, key))}, expected {reward!r}")
        self._record(key, reward, dict(info, worker=COORDINATOR, verified_by="referee"), referee.trajectory)

    def _untrust(self, worker, why):
        if worker in self.untrusted:
            return
        self.untrusted.add(worker)
        log.warning("worker %s is no longer trusted (%s): its results of the current generations are evaluated "
                    "again", worker, why)
        for key in [k for k, (r, _) in self._held.items() if r.worker == worker]:
            self._held.pop(key)  # its second-opinion task is queued already and now counts as a first result
        self.handle_lost(self.scheduler.revoke(worker))
        tasks = [t for t in self.job.unrecord_by(worker) if not self.scheduler.has(t.key)]
        self.episodes_done -= len(tasks)
        self._queue(tasks, front=True)

    def verify_locally(self, worker):
        """Evaluate, in this process, a second opinion that only ``worker`` could take (no other worker is there)."""
        task = self.scheduler.take_excluded(worker)
        if task is None:
            return
        self._settle(task.key, evaluate_locally(self.job.problems[task.space], task, COORDINATOR))

    # -- in-process evaluation ------------------------------------------------------------------------------------
    def run_in_process(self, stop, deliver=None):
        """Evaluate every task in this process (no Zenoh) until the job is done or ``stop`` (an Event) is set;
        each result goes to ``deliver(result, lease_id, token)`` (default: :meth:`handle_result`). Returns "done"
        or "interrupted".
        """
        deliver = deliver or self.handle_result
        while not self.done:
            if stop.is_set():
                return "interrupted"
            lease = self.scheduler.lease(IN_PROCESS, 1 << 30, 0.0, 1, time.monotonic())
            if lease is None:  # every run waits for its next generation from the strategy pool
                self.pump(timeout=1.0)
                continue
            lease_id, _, tasks, token = lease
            for task in tasks:
                deliver(evaluate_locally(self.job.problems[task.space], task, IN_PROCESS), lease_id, token)
        return "done"

    def trajectory(self, space, weights):
        """The trajectory of an episode with ``weights`` in ``space``, evaluated here (for a recording that starts
        after the episode was evaluated: the history of a resumed job).
        """
        return rollout_trajectory(self.job.problems[space].rollout(weights))

    def close(self):
        """Tell the observers that the job's outputs are being written."""
        for observer in self.observers:
            observer.close(self)
