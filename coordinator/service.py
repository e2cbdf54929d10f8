"""The coordinator: a job in its output folder, run by the engine, served over Zenoh or evaluated in-process.

:class:`Coordinator` wires the pieces together; each does one job:

* :class:`coordinator.folder.OutputFolder`: the lock, the journal (resume) and the result files;
* :class:`coordinator.core.Core`: every decision about the job's tasks (leases, results, blame, verification), as
  a state machine without I/O;
* :class:`coordinator.engine.Engine`: hands the core its events and carries out its instructions (journal,
  strategies, observers, local evaluations);
* :class:`coordinator.server.Server`: translates Zenoh queries and liveliness into events and replies;
* :mod:`coordinator.observers`: the progress bar and the Rerun recording.
"""
from __future__ import annotations

import os
import threading
import time

from .engine import Engine
from .experiment import ExperimentConfig, ExperimentJob
from .folder import RECORDING, OutputFolder, OutputFolderError
from .observers import ProgressBar, Recording
from .recording import Recorder, next_segment
from .scheduler import Scheduler
from .server import Server
from .strategies import one_blas_thread

__all__ = ["Coordinator", "OutputFolderError"]


class Coordinator:
    """Runs a job to completion, evaluating tasks in-process or through Zenoh workers.

    Parameters
    ----------
    config : ExperimentConfig (or the job's config)
    out_dir : str
        Output folder (created when missing).
    resume : bool
        Continue the experiment whose journal is in ``out_dir``.
    scheduler : Scheduler, optional
    progress : bool
        Show a progress bar on stderr.
    record, viewer, viewer_url
        Write ``recording.rrd`` / also stream to a spawned viewer / also stream to a viewer at this URL.
    job : Job, optional
        Run this job instead of ``ExperimentJob(config)`` (e.g. a :class:`coordinator.sweep.Sweep`).
    repair_journal : bool
        Resume past a damaged journal record (a copy of the file is kept).
    verify : float
        Share of episodes evaluated a second time by another worker (see :class:`coordinator.core.Core`).
    engines : int
        Processes the CMA-ES strategies are sharded over (0: this process; see :mod:`coordinator.strategies`).
        Results do not depend on it.
    serve_processes : int
        Processes that serve the namespace, each the leases of its share of the runs and their CMA-ES (see
        :mod:`coordinator.shards`; 1: the serve loop of this process). Results do not depend on it. More than one
        needs an experiment (not a sweep) and no ``engines``.
    """

    def __init__(self, config: ExperimentConfig, out_dir, resume=False, scheduler=None, progress=True,
                 record=False, viewer=False, viewer_url=None, job=None, repair_journal=False, verify=0.0, engines=0,
                 serve_processes=1):
        if isinstance(serve_processes, bool) or not isinstance(serve_processes, int) or serve_processes < 1:
            raise ValueError(f"Expected serve_processes >= 1, got {serve_processes!r}")
        if serve_processes > 1:
            if job is not None:
                raise ValueError("serve_processes > 1 serves an experiment's runs from several processes; a sweep "
                                 "is served by one")
            if engines:
                raise ValueError("serve_processes > 1 runs the CMA-ES of each process's runs in that process: give "
                                 "no engines with it")
        self.serve_processes = serve_processes
        self._shards = None
        self.config = config
        self.out_dir = out_dir
        self.experiment = job if job is not None else ExperimentJob(config, engines=engines)
        try:
            self.folder = OutputFolder(out_dir, self.experiment.id, config, resume=resume,
                                       repair_journal=repair_journal)
        except BaseException:
            self._close_job()
            raise
        recording = bool(record or viewer or viewer_url)
        try:
            try:
                with one_blas_thread():  # (a resume replays every generation's CMA-ES)
                    self.experiment.replay(self.folder.records)
            except ValueError as exc:  # records out of order, of other runs, or replaying other candidates
                raise OutputFolderError(f"{self.folder.journal_path} is not a consistent journal of this experiment "
                                        f"({exc}): it was edited or mixed with another experiment's. It is left as "
                                        "it is; start the experiment again with another --out") from None
            self.folder.open_journal()
            self.engine = Engine(self.experiment, scheduler or Scheduler(max_attempts=config.max_attempts),
                                 journal=self.folder, verify=verify, trajectories=recording,
                                 verify_secret=self.folder.verify_secret)
            if progress:
                self.engine.observers.append(ProgressBar(config.problem, config.spaces))
            if recording:
                self.engine.observers.append(self._recording(viewer, viewer_url))
        except BaseException:
            self._close_job()
            self.folder.abandon()  # what this start created goes again
            raise
        self.server = Server(self.engine)
        self.stop_requested = threading.Event()
        # this process's work, in the journal now and then: a later summary counts it even if this process is killed
        self.folder.progress = lambda: (time.perf_counter() - self.engine.t0, self._counters(),
                                        self.engine.episodes_this_process)

    def _recording(self, viewer, viewer_url):
        records = self.folder.records
        path = self.folder.file(RECORDING)
        segment = bool(records) and os.path.exists(path)
        if segment:  # continue the recording in a new file: the viewer merges files of one recording id
            path = next_segment(path)
        self.folder.created(path)
        recorder = Recorder(path, self.experiment, viewer=viewer, connect=viewer_url,
                            elapsed_offset=self.folder.elapsed_before)
        # without a recording of the earlier processes: start with their history
        return Recording(recorder, self.engine, history=() if segment else records, caught_up=segment)

    # -- the pieces' state, for callers and tests -----------------------------------------------------------------
    @property
    def scheduler(self):
        return self.engine.scheduler

    @property
    def counters(self):
        return self.engine.counters

    @property
    def untrusted(self):
        return self.engine.untrusted

    @property
    def verify(self):
        return self.engine.verify

    @verify.setter
    def verify(self, share):
        self.engine.verify = float(share)

    @property
    def journal(self):
        return self.folder.journal

    @property
    def journal_path(self):
        return self.folder.journal_path

    @property
    def done(self):
        return self.engine.done

    @property
    def shards(self):
        """The serve processes of the last :meth:`serve` with ``serve_processes`` > 1
        (:class:`coordinator.shards.ServeProcesses`: their sessions, when all of them served, their CPU), else None.
        """
        return self._shards

    # -- running --------------------------------------------------------------------------------------------------
    def handle_result(self, result, lease_id=None, token=None):
        """Apply one worker result (see :meth:`coordinator.engine.Engine.handle_result`)."""
        return self.engine.handle_result(result, lease_id, token)

    def run_in_process(self):
        """Evaluate every task in this process (no Zenoh); returns "done" or "interrupted"."""
        return self.engine.run_in_process(self.stop_requested, self.handle_result)

    def serve(self, session, keys, hold_s=1.0, poll_s=0.05, notice=None, keyring=None, zenoh_config=None):
        """Serve the job to the workers of ``keys``' namespace over ``session`` (see :class:`Server`; ``notice``
        is told while no worker is there; with a ``keyring``, a :class:`protocol.auth.Keyring`, only to workers
        with a credential of its cluster key). With several :attr:`serve_processes`, they open their sessions
        with ``zenoh_config`` (a ``zenoh.Config`` or its JSON text), and ``session`` checks the namespace.
        """
        if self.serve_processes > 1:
            if zenoh_config is None:
                raise ValueError("serve_processes > 1: give the Zenoh configuration the serve processes connect "
                                 "with (zenoh_config)")
            from .shards import ServeProcesses

            self._shards = ServeProcesses(self, self.serve_processes)
            return self._shards.serve(session, keys, self.stop_requested, zenoh_config, hold_s, poll_s, notice,
                                      keyring)
        self.server.keyring = keyring
        return self.server.serve(session, keys, self.stop_requested, hold_s, poll_s, notice)

    def finish(self, status):
        """Write ``best.npz``, ``episodes.parquet`` and ``summary.json`` (also after an interruption), close the
        progress bar and the recording and release the folder; returns the summary dict.
        """
        wall = time.perf_counter() - self.engine.t0
        counters = self._counters()
        data = self.folder.write_outputs(self.experiment, status, wall, counters,
                                         self.engine.episodes_this_process)
        self.engine.close()
        self.release()
        return data

    def _counters(self):
        if self._shards is not None:  # the serve processes' counters (this process served nothing)
            mine = self.engine.core.summary_counters()
            return {k: mine.get(k, 0) + v for k, v in self._shards.counters().items()} or mine
        return self.engine.core.summary_counters()

    def release(self):
        """End the job's engine processes and give up the output folder's lock (another coordinator may resume it
        from here on).
        """
        self._close_job()
        self.folder.release()

    def give_up(self):
        """End a start that cannot finish: leave the output folder as it was when this process evaluated nothing
        (:meth:`abandon`), else keep what it did for a resume (:meth:`release`). Returns whether the folder is as it
        was.
        """
        if self.engine.episodes_this_process == 0:
            self.abandon()
            return True
        self.release()
        return False

    def abandon(self):
        """Undo a start that evaluated nothing (refused, or stopped before the first episode): close the progress
        bar and the recording, end the engine processes and leave the output folder as it was
        (:meth:`coordinator.folder.OutputFolder.abandon`).
        """
        self.engine.close()
        self._close_job()
        self.folder.abandon()

    def _close_job(self):
        close = getattr(self.experiment, "close", None)
        if close is not None:
            close()
