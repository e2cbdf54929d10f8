"""The output folder of a job: its lock, its journal (what resuming replays) and its result files.

One coordinator per folder: an exclusive ``flock`` on ``.coordinator.lock`` is held for the folder's lifetime. A
folder holds one job (named by its id in the journal's header); starting another one there, starting the same one
again without ``--resume``, or resuming without a journal is refused, and the folder is left as it was. A start
refused later (another coordinator serves the namespace, the router refuses the credentials, a stop before the
first episode) ends with :meth:`OutputFolder.abandon`, which removes what this process created.
"""
from __future__ import annotations

import fcntl
import io
import json
import logging
import os
import secrets
import socket
import time
import uuid

import numpy as np

from .journal import (
    FOLDER_MODE,
    Journal,
    JournalDamaged,
    JournalUnrepairable,
    atomic_write,
    read_journal,
    repair_journal,
)
from .outputs import summary, write_episodes, write_summary

__all__ = [
    "BEST",
    "EPISODES",
    "JOURNAL",
    "LOCK",
    "RECORDING",
    "SUMMARY",
    "OutputFolder",
    "OutputFolderError",
    "lock_folder",
]

log = logging.getLogger("approxik.coordinator")

JOURNAL = "checkpoint.journal"
EPISODES = "episodes.parquet"
SUMMARY = "summary.json"
RECORDING = "recording.rrd"
BEST = "best.npz"
LOCK = ".coordinator.lock"


class OutputFolderError(ValueError):
    """The output folder holds another experiment, or a finished one, or resume was asked without a journal, or
    another coordinator uses it, or its journal is damaged.
    """


def lock_folder(out_dir):
    """Take the exclusive lock of an output folder (released when the process ends); returns the open lock file.

    Raises OutputFolderError naming the holder when another process has it.
    """
    path = os.path.join(out_dir, LOCK)
    f = open(path, "a+")
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        holder = f.read().strip() or "another process"
        f.close()
        raise OutputFolderError(f"{out_dir} is in use by another coordinator ({holder}); wait for it to end or "
                                "choose another --out") from None
    f.seek(0)
    f.truncate()
    f.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%Y-%m-%dT%H:%M:%S")}))
    f.flush()
    return f


def _missing_dirs(path):
    """The folders ``os.makedirs(path)`` would create, outermost first."""
    missing = []
    path = os.path.abspath(path)
    while not os.path.exists(path):
        missing.append(path)
        parent = os.path.dirname(path)
        if parent == path:
            break
        path = parent
    return missing[::-1]


class OutputFolder:
    """A job's output folder, locked and checked; the journal is open for appending.

    Parameters
    ----------
    out_dir : str
        Created when missing.
    job_id : str
        The id of the job that will use the folder.
    config
        The job's configuration (its ``to_dict()`` goes into the journal's header of a new folder).
    resume : bool
        Continue the job whose journal is in the folder.
    repair_journal : bool
        Resume past a damaged journal record (a copy of the file is kept).

    Attributes
    ----------
    records : list of dict
        The journal's generation records (without the header) to replay; empty for a new job.
    previous : dict
        What the processes that ran this job before did: ``processes``, ``wall_seconds`` and ``counters``, summed
        over their process records in the journal (killed processes included), or from ``summary.json`` for a
        journal without them.
    progress : callable or None
        Returns this process's (wall seconds, counters dict, episodes) for its process records.

    Besides the generation records, every process appends a process record (``{"process": id, "wall_seconds",
    "episodes", "counters"}``) at most every :attr:`PROCESS_RECORD_S` seconds and when it writes its outputs, so that
    the summary counts the work of processes that were killed before they could write one.
    """

    #: Seconds between a process's records in the journal.
    PROCESS_RECORD_S = 1.0

    def __init__(self, out_dir, job_id, config, resume=False, repair_journal=False):
        self.path = out_dir
        self.job_id = job_id
        self.config = config
        self.journal_path = os.path.join(out_dir, JOURNAL)
        self.repair_journal = repair_journal
        self._lock = None
        self.journal = None
        self.process_id = uuid.uuid4().hex[:12]
        self.progress = None
        self._last_process_record = time.monotonic()
        # which episodes --verify checks: a secret of the experiment, kept in its journal, never sent
        self.verify_secret = secrets.token_bytes(32)
        # what this process creates, removed again by abandon(): folders (outermost first), then files
        self._created_dirs = _missing_dirs(out_dir)
        os.makedirs(out_dir, exist_ok=True)
        for folder in self._created_dirs:  # listable by everyone, whatever the umask
            os.chmod(folder, FOLDER_MODE)
        self._created = [] if os.path.exists(os.path.join(out_dir, LOCK)) else [os.path.join(out_dir, LOCK)]
        try:
            self._lock = lock_folder(out_dir)  # one coordinator per folder, for the lifetime of this object
            self.records, valid_length = self._check(resume)
        except BaseException:
            self.abandon()
            raise
        self.journal = None
        self._valid_length = valid_length
        records = self.records
        self.records = [r for r in records if "process" not in r]
        self.previous = self._previous(records) if self.records else {}

    def _check(self, resume):
        """(records to replay, length of the journal's valid part), or OutputFolderError."""
        if not os.path.exists(self.journal_path):
            if resume:
                raise OutputFolderError(f"--resume: no experiment journal in {self.path}")
            if os.path.exists(os.path.join(self.path, EPISODES)):
                raise OutputFolderError(f"{self.path} holds results ({EPISODES}) but no journal ({JOURNAL}): it was "
                                        "removed or never written, so no experiment can continue or start there; "
                                        f"restore {JOURNAL} or choose another --out")
            return [], 0
        try:
            records, valid_length = read_journal(self.journal_path)
        except JournalDamaged as exc:
            if not (resume and self.repair_journal):
                raise OutputFolderError(str(exc)) from None
            try:
                records, valid_length, copy = repair_journal(self.journal_path)
            except JournalUnrepairable as unrepairable:
                raise OutputFolderError(str(unrepairable)) from None
            log.warning("journal repaired: the damaged file is kept as %s; continuing from %d records before the "
                        "damage at byte %d", copy, len(records), exc.offset)
        header = records[0] if records and records[0].get("header") else None
        if header is None:
            raise OutputFolderError(f"{self.journal_path} is not an approxik experiment journal")
        if header["experiment"] != self.job_id:
            other = header.get("config", {})
            what = ", ".join(f"{k} {other[k]}" for k in ("problem", "runs", "episodes", "weight_index") if k in other)
            raise OutputFolderError(f"{self.path} holds experiment {header['experiment']} ({what}), not this one "
                                    f"({self.job_id}); choose another --out")
        if not resume:
            raise OutputFolderError(f"{self.path} already holds this experiment; pass --resume to continue it "
                                    "or choose another --out")
        secret = header.get("verify_secret")
        if isinstance(secret, str) and len(secret) == 64:
            self.verify_secret = bytes.fromhex(secret)
        return records[1:], valid_length

    def _previous(self, records):
        last = {}  # the last record of each earlier process
        for r in records:
            if "process" in r:
                last[r["process"]] = r
        if last:
            counters = {}
            for r in last.values():
                for k, v in r.get("counters", {}).items():
                    counters[k] = counters.get(k, 0) + int(v)
            return {"processes": len(last), "wall_seconds": sum(float(r.get("wall_seconds", 0.0))
                                                                for r in last.values()), "counters": counters}
        try:  # a journal written before process records existed
            with open(os.path.join(self.path, SUMMARY)) as f:
                data = json.load(f)
        except (OSError, ValueError):
            return {}
        return data if data.get("experiment") == self.job_id else {}

    def open_journal(self):
        """Open the journal for appending (a torn last record is cut off); a new folder gets the header record."""
        new = not os.path.exists(self.journal_path)
        self.journal = Journal(self.journal_path, self._valid_length)
        if new:
            self._created.append(self.journal_path)
        if not self.records and self._valid_length == 0:
            self.journal.append({"header": True, "experiment": self.job_id, "config": self.config.to_dict(),
                                 "verify_secret": self.verify_secret.hex()})
        return self.journal

    def created(self, path):
        """Note a file this process creates in the folder (e.g. a recording), for :meth:`abandon`."""
        if not os.path.exists(path):
            self._created.append(path)

    def append(self, record):
        """Append a completed generation's record to the journal (:class:`DiskError` when writing fails), and a
        process record when the last one is :attr:`PROCESS_RECORD_S` old.
        """
        self.journal.append(record)
        if self.progress is not None and time.monotonic() - self._last_process_record >= self.PROCESS_RECORD_S:
            self._append_process_record(*self.progress())

    def _append_process_record(self, wall, counters, episodes):
        self.journal.append({"process": self.process_id, "wall_seconds": float(wall), "episodes": int(episodes),
                             "counters": {k: int(v) for k, v in counters.items()}})
        self._last_process_record = time.monotonic()

    @property
    def elapsed_before(self):
        """Wall time of the processes that ran this job before [s]."""
        return float(self.previous.get("wall_seconds", 0.0))

    def file(self, name):
        """The path of file ``name`` in the folder."""
        return os.path.join(self.path, name)

    def write_outputs(self, job, status, wall, counters, episodes_this_process):
        """Close the journal and write ``best.npz``, ``episodes.parquet`` and ``summary.json`` (counters and wall
        time accumulated over the processes that ran the job); returns the summary dict.
        """
        if self.journal is not None:
            if episodes_this_process:  # this process's last word, for the summaries of later ones
                self._append_process_record(wall, counters, episodes_this_process)
            self.journal.close()
        self._write_best(job)
        cols = write_episodes(self.file(EPISODES), self.config, job.generation_records)
        before = self.previous.get("counters", {})
        total = {k: int(v) + int(before.get(k, 0)) for k, v in counters.items()}
        effective = job.cma_effective() if hasattr(job, "cma_effective") else {}  # a sweep has no optimiser
        data = summary(self.config, cols, self.elapsed_before + wall, status, total, cma_effective=effective)
        data["processes"] = int(self.previous.get("processes", 0)) + 1
        data["this_process"] = {"episodes": episodes_this_process, "wall_seconds": wall,
                                "episodes_per_second": episodes_this_process / wall if wall > 0 else 0.0,
                                "counters": counters}
        write_summary(self.file(SUMMARY), data)
        return data

    def _write_best(self, job):
        """``best.npz``: per space and run the best sample ever evaluated, its reward and episode."""
        arrays = {}
        for (space, run), st in job.runs.items():
            if st.best_weights is not None:
                arrays[f"{space}/{run}/weights"] = st.best_weights
                arrays[f"{space}/{run}/reward"] = np.array(st.best_reward)
                arrays[f"{space}/{run}/episode"] = np.array(st.best_episode)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write(self.file(BEST), buf.getvalue())

    def release(self):
        """Give up the folder's lock (another coordinator may resume it from here on)."""
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def abandon(self):
        """Undo this process's start: close the journal, remove the files and folders it created (the lock, a new
        journal holding only its header, a recording) and give up the lock. The folder is then as it was before,
        and the same command can start again. Only for a start that evaluated nothing.
        """
        if self.journal is not None:
            self.journal.close()
            self.journal = None
        for path in reversed(self._created):
            try:
                os.remove(path)
            except FileNotFoundError:
                pass
        self._created = []
        self.release()
        for path in reversed(self._created_dirs):
            try:
                os.rmdir(path)  # only if empty: nothing of anyone else's is removed
            except OSError:
                break
        self._created_dirs = []
