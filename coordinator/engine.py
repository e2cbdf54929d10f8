"""The engine: carries out what the coordinator's core decides, except the replies to workers.

A job (:class:`Job`: an :class:`coordinator.experiment.ExperimentJob` or a :class:`coordinator.sweep.Sweep`) says which
tasks to evaluate and takes their rewards. The :class:`coordinator.core.Core` decides everything about them (leases,
results, blame, verification); the :class:`Engine` hands it events and carries out its instructions: journal
appends, tells to the job's strategies, evaluations in this process (referees, second opinions no worker can give)
and the observers' events (progress bar, recording; :mod:`coordinator.observers`). Reply instructions go to
whoever asked (``Engine.reply``: the Zenoh server), or nowhere when the job runs in this process
(:meth:`Engine.run_in_process`). The engine does no networking and writes no files itself.
"""
from __future__ import annotations

import contextlib
import gc
import logging
import time
from collections import deque
from typing import Protocol, runtime_checkable

from protocol import STATUS_OK, Result, ResultBatch, WorkRequest
from protocol.messages import MAX_TASKS

from .core import (
    COORDINATOR,
    IN_PROCESS,
    AppendJournal,
    Core,
    EpisodeRecorded,
    Evaluate,
    Evaluated,
    GenerationBooked,
    GenerationCompleted,
    LeaseRequested,
    Notice,
    ReplyAck,
    ReplyLease,
    ResultsArrived,
    TasksReady,
    Tell,
    Unsupported,
)
from .strategies import one_blas_thread

__all__ = ["Engine", "Job", "Observer", "evaluate_locally"]

log = logging.getLogger("approxik.coordinator")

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

    def record(self, space, run, generation, index, reward, info) -> dict | None:
        """Store one episode's reward; returns the journal record of the generation it completed, or None.
        Raises ValueError or KeyError for an episode that is not outstanding. No I/O.
        """

    def tell(self, record) -> None:
        """Give a completed generation (its journal ``record``) to its strategy; the successor's tasks come from
        :meth:`poll`.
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
        its evaluation returned (:meth:`approxik.Problem.trajectory`, empty when the task did not ask or failed).
        """

    def generation(self, engine, record):
        """A generation completed (its journal ``record`` is written, the next generation's tasks are queued)."""

    def close(self, engine):
        """The job's outputs are being written: flush and close."""


#: Allocations between two collections of the youngest generation while a job runs (Python's default: 700).
GC_THRESHOLD = 20_000


@contextlib.contextmanager
def few_collections():
    """Collect the youngest generation every :data:`GC_THRESHOLD` allocations instead of every 700 while a job
    runs: a job allocates a few short-lived objects per episode (results, tasks, outcomes) beside many long-lived
    ones (problems, strategies, the tables of the scheduler), and frequent collections scanned them too (measured:
    the core's results path 21 -> 15 us per episode). The earlier thresholds are restored afterwards.
    """
    before = gc.get_threshold()
    gc.set_threshold(GC_THRESHOLD, *before[1:])
    try:
        yield
    finally:
        gc.set_threshold(*before)


def evaluate_locally(problem, task, worker):
    """Evaluate ``task`` in this process like a worker does: a :class:`protocol.Result` from ``worker``, with the
    trajectory when the task asks for it.
    """
    t0 = time.perf_counter()
    if task.trajectory:
        rollout = problem.rollout(task.weights)
        reward, trajectory = rollout.reward, problem.trajectory(rollout)
    else:
        reward, trajectory = problem.evaluate(task.weights), {}
    return Result(task.experiment, task.space, task.run, task.generation, task.index, task.attempt, STATUS_OK,
                  reward, "", worker, time.perf_counter() - t0, trajectory)


class Engine:
    """Runs a job through a :class:`coordinator.core.Core` and carries out the core's instructions.

    Parameters
    ----------
    job : Job
    scheduler : coordinator.scheduler.Scheduler
    journal : object with ``append(record)``, optional
        Where completed generations are written (an :class:`coordinator.folder.OutputFolder`); nowhere if None.
    verify : float
        Share of episodes evaluated a second time by another worker (see :class:`coordinator.core.Core`).
    trajectories : bool
        Tasks ask for the trajectory of their episode (for a recording).
    observers : list of Observer

    Attributes
    ----------
    core : coordinator.core.Core
        All state of the running job (``counters``, ``live_workers``, ``untrusted``, ``best`` are the core's).
    reply : callable or None
        ``reply(instruction)`` answers a query (the reply instructions of :mod:`coordinator.core`); None: replies
        go nowhere (in-process).
    evaluate : callable or None
        ``evaluate(task)`` evaluates an :class:`coordinator.core.Evaluate` elsewhere and later hands the core an
        :class:`coordinator.core.Evaluated` (the server: on a thread of its own); None: here, at once.
    notice : callable or None
        ``notice(text)`` shows the core's notices; None: they are logged.
    """

    def __init__(self, job, scheduler, journal=None, verify=0.0, trajectories=False, observers=(),
                 verify_secret=None):
        self.core = Core(job, scheduler, verify=verify, trajectories=trajectories, verify_secret=verify_secret)
        self.job = job
        self.journal = journal
        self.observers = list(observers)
        self.reply = None
        self.evaluate = None
        self.notice = None
        self.unsupported = None  # the first Unsupported instruction: the job cannot go on with this cluster
        self.t0 = time.perf_counter()

    # the core's state, read by observers and callers
    scheduler = property(lambda self: self.core.scheduler)
    counters = property(lambda self: self.core.counters)
    live_workers = property(lambda self: self.core.live_workers)
    untrusted = property(lambda self: self.core.untrusted)
    best = property(lambda self: self.core.best)
    episodes_done = property(lambda self: self.core.episodes_done)
    episodes_this_process = property(lambda self: self.core.episodes_this_process)
    done = property(lambda self: self.core.done)

    @property
    def verify(self):
        return self.core.verify

    @verify.setter
    def verify(self, share):
        self.core.verify = float(share)

    def handle(self, event, now=None):
        """Hand ``event`` to the core at ``now`` (default: the monotonic clock) and carry out its instructions,
        and those of the events they cause (a local evaluation, the strategies' next tasks); returns them all.
        """
        events, done = deque([event]), []
        while events:
            t = time.monotonic() if now is None else now
            instructions = self.core.handle(events.popleft(), t)
            told = False
            for instruction in instructions:
                told |= self._carry_out(instruction, events)
            if told:
                tasks = self.job.poll()  # strategies in this process answer at once: all successors in one event
                if tasks:
                    events.append(TasksReady(tuple(tasks)))
            done.extend(instructions)
        return done

    def _carry_out(self, instruction, events):
        """Carry out one instruction (events it causes go to ``events``); returns whether it was a tell."""
        kind = type(instruction)
        if kind is EpisodeRecorded:
            for observer in self.observers:
                observer.episode(self, instruction.key, instruction.reward, instruction.trajectory)
        elif kind is AppendJournal:
            if self.journal is not None:
                self.journal.append(instruction.record)
        elif kind is Tell:
            self.job.tell(instruction.record)
            return True
        elif kind is GenerationCompleted:
            for observer in self.observers:
                observer.generation(self, instruction.record)
        elif kind is Evaluate:
            if self.evaluate is not None:
                self.evaluate(instruction.task)
            else:
                events.append(Evaluated(self.evaluate_here(instruction.task)))
        elif kind is Unsupported:
            if self.unsupported is None:
                self.unsupported = instruction
        elif kind is Notice:
            if self.notice is not None:
                self.notice(instruction.text)
            else:
                log.info("%s", instruction.text)
        elif self.reply is not None:
            self.reply(instruction)
        return False

    def evaluate_here(self, task):
        """Evaluate ``task`` in this process as the coordinator (a :class:`protocol.Result`)."""
        return evaluate_locally(self.job.problems[task.space], task, COORDINATOR)

    def pump(self, timeout=0.0):
        """Queue the tasks the job has made ready (the next generations of runs whose strategies live in engine
        processes); returns how many.
        """
        tasks = self.job.poll(timeout)
        if tasks:
            self.handle(TasksReady(tuple(tasks)))
        return len(tasks)

    def book(self, record, best_row, trajectories=None):
        """Take a generation completed elsewhere (by a serve process of this job, which holds the run's strategy):
        into the job (one with ``book(record, best_row)``, as :class:`coordinator.experiment.ExperimentJob`), the
        journal and the observers, as if its episodes were recorded here. ``best_row`` is the run's best candidate
        so far, ``trajectories`` {candidate index: trajectory} what the observers get with those episodes. Raises
        ValueError for a record that does not follow its run's last generation.
        """
        self.job.book(record, best_row)
        self.handle(GenerationBooked(record, dict(trajectories or {})))

    def handle_result(self, result, lease_id=None, token=None):
        """Apply one result (a :class:`protocol.Result`) claimed to answer lease ``lease_id`` with ``token``;
        returns what became of it (:class:`coordinator.scheduler.OutcomeStatus`).
        """
        batch = ResultBatch(result.worker, lease_id, [result], token)
        for instruction in self.handle(ResultsArrived(None, batch)):
            if type(instruction) is ReplyAck:
                return instruction.statuses[0]
        raise RuntimeError("the core did not acknowledge a result")  # pragma: no cover - the core always acks

    def lease(self, worker, max_tasks=MAX_TASKS, seconds_per_task=0.0):
        """Ask the core for a lease for ``worker`` now; returns the :class:`protocol.Lease` or None (no work)."""
        request = WorkRequest(worker, max_tasks, seconds_per_task)
        hold_s, self.core.hold_s = self.core.hold_s, 0.0  # answer at once
        reply, self.reply = self.reply, None
        try:
            for instruction in self.handle(LeaseRequested(None, request)):
                if type(instruction) is ReplyLease:
                    return instruction.lease
            return None
        finally:
            self.core.hold_s, self.reply = hold_s, reply

    def run_in_process(self, stop, deliver=None):
        """Evaluate every task in this process (no Zenoh) until the job is done or ``stop`` (an Event) is set;
        each result goes to ``deliver(result, lease_id, token)`` (default: :meth:`handle_result`). Returns "done"
        or "interrupted".
        """
        deliver = deliver or self.handle_result
        with few_collections(), one_blas_thread():
            while not self.done:
                if stop.is_set():
                    return "interrupted"
                lease = self.lease(IN_PROCESS)
                if lease is None:  # every run waits for its next generation from the strategy pool
                    self.pump(timeout=1.0)
                    continue
                for task in lease.tasks:
                    deliver(evaluate_locally(self.job.problems[task.space], task, IN_PROCESS), lease.lease_id,
                            lease.token)
        return "done"

    def trajectory(self, space, weights):
        """The trajectory of an episode with ``weights`` in ``space``, evaluated here (for a recording that starts
        after the episode was evaluated: the history of a resumed job).
        """
        problem = self.job.problems[space]
        return problem.trajectory(problem.rollout(weights))

    def close(self):
        """Tell the observers that the job's outputs are being written."""
        for observer in self.observers:
            observer.close(self)
