"""The coordinator: CMA-ES runs, the lease scheduler, the journal and the output files, served over Zenoh.

One thread owns all state. Zenoh callbacks only put queries and liveliness samples into an inbox; the main loop
answers them. A lease request that finds the queue empty is held (long poll) until work appears or ``hold_s``
passes, then answered with a Wait. Malformed messages get an error reply and a log line; nothing crashes the loop.
"""
from __future__ import annotations

import fcntl
import json
import logging
import os
import queue
import random
import socket
import sys
import threading
import time

import numpy as np

import protocol
from protocol import (
    STATUS_OK,
    Ack,
    Keys,
    Lease,
    ProtocolError,
    ResultBatch,
    Wait,
    WorkRequest,
)
from protocol.cli import install_stop_handlers

from . import cmaes
from .experiment import Experiment, ExperimentConfig
from .journal import DiskError, Journal, JournalDamaged, read_journal, repair_journal
from .outputs import summary, write_episodes, write_summary
from .scheduler import Scheduler

__all__ = ["Coordinator", "OutputFolderError"]

log = logging.getLogger("approxik.coordinator")

JOURNAL = "checkpoint.journal"
EPISODES = "episodes.parquet"
SUMMARY = "summary.json"
RECORDING = "recording.rrd"
BEST = "best.npz"


class OutputFolderError(ValueError):
    """The output folder holds another experiment, or a finished one, or resume was asked without a journal, or
    another coordinator uses it, or its journal is damaged."""


class NamespaceBusy(RuntimeError):
    """Another coordinator is alive in the namespace."""


LOCK = ".coordinator.lock"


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


class Coordinator:
    """Runs an experiment to completion, evaluating tasks in-process or through Zenoh workers.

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
    job : optional
        Run this job instead of ``Experiment(config)`` (same interface, e.g. a :class:`coordinator.sweep.Sweep`).
    repair_journal : bool
        Resume past a damaged journal record (a copy of the file is kept).
    verify : float
        Share of episodes evaluated a second time by another worker before their reward counts (rollouts are
        bit-deterministic). On a mismatch the coordinator evaluates the episode itself; a worker that delivered a
        wrong reward is no longer trusted: its results of the current generations are dropped and evaluated again,
        its leases are taken back and its later results rejected.
    """

    def __init__(self, config: ExperimentConfig, out_dir, resume=False, scheduler=None, progress=True,
                 record=False, viewer=False, viewer_url=None, job=None, repair_journal=False, verify=0.0):
        self.config = config
        self.out_dir = out_dir
        # the job: a CMA-ES experiment, or any object with its interface (e.g. coordinator.sweep.Sweep)
        self.experiment = job if job is not None else Experiment(config)
        self.scheduler = scheduler or Scheduler(max_attempts=config.max_attempts)
        self.journal_path = os.path.join(out_dir, JOURNAL)
        self.repair_journal = repair_journal
        os.makedirs(out_dir, exist_ok=True)
        self._lock = lock_folder(out_dir)  # one coordinator per folder, for the lifetime of this object
        try:
            records = self._prepare_folder(resume)
        except BaseException:
            self.release()
            raise
        self.experiment.replay(records)
        self.journal = Journal(self.journal_path, self._valid_length)
        if not records and self._valid_length == 0:
            self.journal.append({"header": True, "experiment": self.experiment.id, "config": config.to_dict()})
        self.scheduler.add(self.experiment.pending_tasks())
        self.live_workers = set()
        self.counters = {"accepted": 0, "duplicates": 0, "retries": 0, "failed": 0, "malformed": 0,
                         "lost_leases": 0, "stale": 0, "rejected": 0, "requeued_lost": 0, "handler_errors": 0}
        self._warned = {}
        if not 0.0 <= float(verify) <= 1.0:
            raise ValueError(f"Expected --verify in [0, 1], got {verify!r}")
        self.verify = float(verify)
        self._verify_rng = random.Random(self.experiment.id)  # which episodes are checked: reproducible
        self._held = {}  # key -> (first result, its task): waiting for the second opinion
        self.untrusted = set()
        for name in ("verified", "mismatches", "untrusted_results"):
            self.counters[name] = 0
        self._best = {key: (max(st.history) if st.history else -np.inf) for key, st in self.experiment.runs.items()}
        self._done_results = self.experiment.episodes_done()
        self._results_at_start = self._done_results
        self._progress = None
        self._want_progress = progress  # the bar starts with the first result, so that its rate (and ETA) does
        # not include the start-up (numba compilation on a first run, workers joining)
        self._t0 = time.perf_counter()
        self._last_postfix = 0.0
        self._last_service_log = 0.0
        self.stop_requested = threading.Event()
        self._previous = self._previous_summary() if records else {}
        self._elapsed_before = float(self._previous.get("wall_seconds", 0.0))
        self.recorder = None
        if record or viewer or viewer_url:
            from .recording import Recorder, next_segment

            path = os.path.join(out_dir, RECORDING)
            segment = records and os.path.exists(path)
            if segment:  # continue the recording in a new file: the viewer merges files of one recording id
                path = next_segment(path)
            self.recorder = Recorder(path, self.experiment, viewer=viewer, connect=viewer_url,
                                     elapsed_offset=self._elapsed_before)
            if segment:
                self.recorder.catch_up()
            else:
                for rec in records:  # no recording of the earlier processes: start with the history
                    self._record_generation(rec)

    # -- output folder --------------------------------------------------------------------------------------------
    def _previous_summary(self):
        """The summary.json of the processes that ran this experiment before (empty when there is none)."""
        try:
            with open(os.path.join(self.out_dir, SUMMARY)) as f:
                data = json.load(f)
        except (OSError, ValueError):
            return {}
        return data if data.get("experiment") == self.experiment.id else {}

    def _prepare_folder(self, resume):
        self._valid_length = 0
        if not os.path.exists(self.journal_path):
            if resume:
                raise OutputFolderError(f"--resume: no experiment journal in {self.out_dir}")
            if os.path.exists(os.path.join(self.out_dir, EPISODES)):
                raise OutputFolderError(f"{self.out_dir} holds results of another experiment; choose another --out")
            return []
        try:
            records, self._valid_length = read_journal(self.journal_path)
        except JournalDamaged as exc:
            if not (resume and self.repair_journal):
                raise OutputFolderError(str(exc)) from None
            records, self._valid_length, copy = repair_journal(self.journal_path)
            log.warning("journal repaired: the damaged file is kept as %s; continuing from %d records before the "
                        "damage at byte %d", copy, len(records), exc.offset)
        header = records[0] if records and records[0].get("header") else None
        if header is None:
            raise OutputFolderError(f"{self.journal_path} is not an approxik experiment journal")
        if header["experiment"] != self.experiment.id:
            other = header.get("config", {})
            what = ", ".join(f"{k} {other[k]}" for k in ("problem", "runs", "episodes", "weight_index") if k in other)
            raise OutputFolderError(f"{self.out_dir} holds experiment {header['experiment']} ({what}), not this one "
                                    f"({self.experiment.id}); choose another --out")
        if not resume:
            raise OutputFolderError(f"{self.out_dir} already holds this experiment; pass --resume to continue it "
                                    "or choose another --out")
        return records[1:]

    # -- results --------------------------------------------------------------------------------------------------
    def _record(self, key, reward, info):
        space, run, generation, index = key
        rec, new_tasks = self.experiment.record(space, run, generation, index, reward, info)
        self._best[(space, run)] = max(self._best[(space, run)], reward)
        self._done_results += 1
        if rec is not None:
            self.journal.append(rec)
            if new_tasks:
                self.scheduler.add(new_tasks)
            if self.recorder is not None:
                self._record_generation(rec)
        if self._progress is None and self._want_progress:
            self._start_progress()
        if self._progress is not None:
            try:
                self._progress.update(1)
                now = time.perf_counter()
                if now - self._last_postfix > 0.5:
                    self._last_postfix = now
                    self._progress.set_postfix_str(self._postfix(), refresh=False)
            except OSError:  # stderr went away (a closed pipe): keep working without the bar
                self._drop_progress()

    def _record_generation(self, rec):
        space, run = rec["space"], rec["run"]
        state = self.experiment.runs[(space, run)]
        n = len(rec["rewards"])
        start = rec["generation"] * self.config.popsize
        best_so_far = np.maximum.accumulate(state.history[:start + n])[start:]
        self.recorder.generation(space, run, rec["generation"], best_so_far)
        if state.best_reward > self.recorder.best[space]:
            rollout = self.experiment.problems[space].rollout(state.best_weights)
            self.recorder.improved(space, run, state.best_episode, state.best_reward, rollout)
        now = time.perf_counter()
        if now - self._last_service_log > 1.0:
            self._last_service_log = now
            elapsed = now - self._t0
            rate = (self._done_results - self._results_at_start) / elapsed if elapsed > 0 else 0.0
            self.recorder.service(elapsed, rate, len(self.live_workers))

    def _start_progress(self):
        self._want_progress = False
        try:
            from tqdm import tqdm

            self._progress = tqdm(total=self.experiment.total_episodes, initial=self._done_results - 1,
                                  unit="ep", dynamic_ncols=True, desc=self.config.problem)
        except ImportError:  # pragma: no cover
            self._progress = None
        except OSError:
            self._drop_progress()

    def _drop_progress(self):
        self._progress = None
        silence(sys.stderr)

    def _postfix(self):
        parts = []
        for space in self.config.spaces:
            vals = [b for (s, _), b in self._best.items() if s == space and np.isfinite(b)]
            if vals:
                parts.append(f"{space} {np.mean(vals):.3g}")
        parts.append(f"workers {len(self.live_workers)}")
        return ", ".join(parts)

    def _apply(self, outcome):
        if outcome.status == "accepted":
            r = outcome.result
            self.counters["accepted"] += 1
            if outcome.key in self._held:
                self._settle(outcome.key, r)
            elif self.verify and r.worker != "in-process" and self._verify_rng.random() < self.verify:
                self._held[outcome.key] = (r, outcome.task)
                self.scheduler.add([outcome.task], exclude={r.worker}, front=True)  # a second opinion, elsewhere
            else:
                self._record(outcome.key, r.reward, {"status": "ok", "worker": r.worker,
                                                     "eval_seconds": r.eval_seconds, "attempts": outcome.attempts})
        elif outcome.status == "duplicate":
            self.counters["duplicates"] += 1
        elif outcome.status == "rejected":
            self.counters["rejected"] += 1
            self._warn_once("rejected", "rejected a result for %s from %r: not from the holder of its lease "
                            "(counted in summary.json as 'rejected')", "/".join(map(str, outcome.key)),
                            outcome.result.worker)
        elif outcome.status == "requeued":
            self.counters["requeued_lost"] += 1
        elif outcome.status == "retry":
            self.counters["retries"] += 1
            log.warning("task %s will be retried: %s", "/".join(map(str, outcome.key)), outcome.errors[-1])
        elif outcome.status == "failed":
            self.counters["failed"] += 1
            log.error("task %s failed %d times (%s); recorded with reward %g", "/".join(map(str, outcome.key)),
                      len(outcome.errors), outcome.errors[-1], self.config.failure_reward)
            self._record(outcome.key, self.config.failure_reward,
                         {"status": "failed", "worker": "", "eval_seconds": 0.0, "attempts": len(outcome.errors),
                          "error": outcome.errors[-1][:500]})

    # -- verification ---------------------------------------------------------------------------------------------
    def _settle(self, key, second):
        """Compare a held result with its second opinion; record the agreed reward or referee."""
        first, task = self._held.pop(key)
        info = {"status": "ok", "worker": first.worker, "eval_seconds": first.eval_seconds, "attempts": 2,
                "verified_by": second.worker}
        if first.reward == second.reward:
            self.counters["verified"] += 1
            self._record(key, first.reward, info)
            return
        self.counters["mismatches"] += 1
        reward = self.experiment.problems[task.space].evaluate(task.weights)  # the coordinator referees
        for r in (first, second):
            if r.reward != reward and r.worker not in ("coordinator", "in-process"):
                self._untrust(r.worker, f"reward {r.reward!r} for {'/'.join(map(str, key))}, expected {reward!r}")
        self._record(key, reward, dict(info, worker="coordinator", verified_by="referee"))

    def _untrust(self, worker, why):
        if worker in self.untrusted:
            return
        self.untrusted.add(worker)
        log.warning("worker %s is no longer trusted (%s): its results of the current generations are evaluated "
                    "again", worker, why)
        for key in [k for k, (r, _) in self._held.items() if r.worker == worker]:
            self._held.pop(key)  # its second-opinion task is queued already and now counts as a first result
        self._handle_lost(self.scheduler.revoke(worker))
        tasks = [t for t in self.experiment.unrecord_by(worker) if not self.scheduler.has(t.key)]
        self._done_results -= len(tasks)
        self.scheduler.add(tasks, front=True)

    def _verify_locally(self, worker):
        """Evaluate, in this process, a second opinion that only ``worker`` could take (no other worker is there)."""
        task = self.scheduler.take_excluded(worker)
        if task is None:
            return
        t0 = time.perf_counter()
        reward = self.experiment.problems[task.space].evaluate(task.weights)
        result = protocol.Result(task.experiment, task.space, task.run, task.generation, task.index, task.attempt,
                                 STATUS_OK, reward, "", "coordinator", time.perf_counter() - t0)
        self._settle(task.key, result)

    def _warn_once(self, topic, message, *args):
        """Log a warning the first time (and every 1000th time) a kind of event happens."""
        n = self._warned.get(topic, 0)
        self._warned[topic] = n + 1
        if n % 1000 == 0:
            log.warning(message + (f" [{n + 1} so far]" if n else ""), *args)

    def handle_result(self, result, lease_id=None, token=None):
        """Apply one worker result (a :class:`protocol.Result`) claimed to answer lease ``lease_id`` with
        ``token``; returns the outcome status."""
        if result.experiment != self.experiment.id:
            self.counters["stale"] += 1
            return "stale"
        if result.worker in self.untrusted:
            self.counters["untrusted_results"] += 1
            return "rejected"
        outcome = self.scheduler.complete(result, result.status == STATUS_OK, lease_id, token)
        if outcome.status == "retry" and result.status != STATUS_OK:
            log.warning("worker %s: %s", result.worker, result.error)
        self._apply(outcome)
        return outcome.status

    def _handle_lost(self, outcomes):
        if outcomes:
            self.counters["lost_leases"] += 1
            self._warn_once("lost", "a lease was lost (worker gone, expired or no longer trusted): %d task(s) "
                            "re-queued; lost leases do not count as attempts", len(outcomes))
        for outcome in outcomes:
            self._apply(outcome)

    @property
    def done(self):
        return self.experiment.done

    # -- in-process evaluation ------------------------------------------------------------------------------------
    def run_in_process(self):
        """Evaluate every task in this process (no Zenoh); returns "done" or "interrupted"."""
        while not self.done:
            if self.stop_requested.is_set():
                return "interrupted"
            lease = self.scheduler.lease("in-process", 1 << 30, 0.0, 1, time.monotonic())
            if lease is None:
                raise RuntimeError("No tasks queued but the experiment is not done")  # pragma: no cover
            lease_id, _, tasks, token = lease
            for task in tasks:
                t0 = time.perf_counter()
                reward = self.experiment.problems[task.space].evaluate(task.weights)
                result = protocol.Result(task.experiment, task.space, task.run, task.generation, task.index,
                                         task.attempt, STATUS_OK, reward, "", "in-process",
                                         time.perf_counter() - t0)
                self.handle_result(result, lease_id, token)
        return "done"

    # -- Zenoh service --------------------------------------------------------------------------------------------
    def serve(self, session, keys: Keys, hold_s=1.0, poll_s=0.05):
        """Serve leases and collect results over ``session`` until the experiment is done or a stop is requested.

        Returns "done" or "interrupted".
        """
        others = self._live_coordinators(session, keys)
        if others:
            raise NamespaceBusy(f"another coordinator (Zenoh id {others[0]}) is serving namespace "
                                f"{keys.namespace!r}; choose another --namespace or wait for it to end")
        inbox = queue.Queue()
        lease_q = session.declare_queryable(keys.lease, lambda q: inbox.put(("lease", q)))
        result_q = session.declare_queryable(keys.results, lambda q: inbox.put(("results", q)))
        alive_sub = session.liveliness().declare_subscriber(keys.workers_alive, lambda s: inbox.put(("alive", s)),
                                                            history=True)
        token = session.liveliness().declare_token(keys.coordinator_alive(session.zid()))
        held = []  # (arrival time, query, request)
        try:
            while not self.done and not self.stop_requested.is_set():
                try:
                    kind, item = inbox.get(timeout=poll_s)
                except queue.Empty:
                    kind, item = None, None
                now = time.monotonic()
                try:
                    if kind == "lease":
                        self._on_lease(item, held, now)
                    elif kind == "results":
                        self._on_results(item)
                    elif kind == "alive":
                        self._on_alive(item)
                except DiskError:
                    raise  # not the message's fault: stop with a message that names the file
                except Exception as exc:  # no message ends the coordinator
                    self.counters["handler_errors"] += 1
                    self._warn_once("handler", "dropped a %s message: %s: %s", kind, type(exc).__name__,
                                    str(exc)[:200])
                    if kind in ("lease", "results"):
                        self._reply_err(item, "internal error")
                self._handle_lost(self.scheduler.expire(now))
                held = self._serve_held(held, now, hold_s)
            status = "done" if self.done else "interrupted"
            for _, q, _ in held:  # release workers waiting for work
                self._reply(q, keys.lease, Wait(1.0))
            # answer what is still in the inbox so late result batches are not lost
            while True:
                try:
                    kind, item = inbox.get_nowait()
                except queue.Empty:
                    break
                if kind == "results":
                    self._on_results(item)
                elif kind == "lease":
                    self._reply(item, keys.lease, Wait(1.0))
            return status
        finally:
            for entity in (lease_q, result_q, alive_sub, token):
                try:
                    entity.undeclare()
                except Exception:  # already gone with the session
                    pass

    @staticmethod
    def _live_coordinators(session, keys, timeout=2.0):
        """Zenoh ids of the coordinators alive in the namespace (from their liveliness tokens)."""
        found = []
        try:
            for reply in session.liveliness().get(keys.coordinators_alive, timeout=timeout):
                if reply.ok is not None:
                    found.append(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        except Exception as exc:  # pragma: no cover - a session without a router answers nothing
            log.debug("liveliness query failed: %s", exc)
        return [z for z in found if z != str(session.zid())]

    @staticmethod
    def _answer(query, send):
        """Call ``send(query)`` and finalise the query; a querier that has gone never stops the loop."""
        try:
            send(query)
        except Exception as exc:
            log.debug("reply failed: %s", exc)
        finally:
            try:
                query.drop()
            except Exception:
                pass

    def _reply(self, query, key, message):
        self._answer(query, lambda q: q.reply(key, protocol.encode(message)))

    def _reply_err(self, query, text):
        self._answer(query, lambda q: q.reply_err(text.encode()))

    def _decode_query(self, query, expect, what):
        """The query's message, or None after answering a malformed one with an error reply."""
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            return protocol.decode(payload, expect=expect)
        except ProtocolError as exc:
            self.counters["malformed"] += 1
            log.warning("malformed %s: %s", what, exc)
            self._reply_err(query, f"malformed {what}: {exc}")
            return None

    def _on_lease(self, query, held, now):
        request = self._decode_query(query, WorkRequest, "lease request")
        if request is None:
            return
        self.live_workers.add(request.worker)
        held.append((now, query, request))

    def _serve_held(self, held, now, hold_s):
        remaining = []
        for arrived, q, req in held:
            if req.worker in self.untrusted:
                self._reply_err(q, "this worker is not trusted by the coordinator")
                continue
            if self.scheduler.queued and not self.scheduler.eligible(req.worker):
                if len(self.live_workers - self.untrusted - {req.worker}) == 0:
                    self._verify_locally(req.worker)  # nobody else can give the second opinion
            if self.scheduler.queued and self.scheduler.eligible(req.worker):
                n_workers = max(1, len(self.live_workers))
                lease_id, deadline_s, tasks, token = self.scheduler.lease(req.worker, req.max_tasks,
                                                                          req.seconds_per_task, n_workers, now)
                self._reply(q, str(q.key_expr), Lease(lease_id, deadline_s, tasks, token))
            elif now - arrived >= hold_s or self.done:
                self._reply(q, str(q.key_expr), Wait(0.0))
            else:
                remaining.append((arrived, q, req))
        return remaining

    def _on_results(self, query):
        batch = self._decode_query(query, ResultBatch, "result batch")
        if batch is None:
            return
        accepted = duplicates = rejected = 0
        for result in batch.results:
            try:
                status = self.handle_result(result, batch.lease_id, batch.token)
            except (KeyError, ValueError) as exc:  # a result naming a run or candidate that does not exist
                self.counters["malformed"] += 1
                self._warn_once("bad-result", "result %s rejected: %s", result.key, exc)
                continue
            accepted += status == "accepted"
            duplicates += status in ("duplicate", "stale")
            rejected += status == "rejected"
        self._reply(query, str(query.key_expr), Ack(accepted, duplicates, rejected))

    def _on_alive(self, sample):
        import zenoh

        worker = Keys.worker_of(sample.key_expr)
        if sample.kind == zenoh.SampleKind.PUT:
            self.live_workers.add(worker)
        else:
            self.live_workers.discard(worker)
            lost = self.scheduler.worker_gone(worker)
            if lost:
                log.warning("worker %s disappeared; %d leased tasks re-queued", worker, len(lost))
            self._handle_lost(lost)

    # -- end ------------------------------------------------------------------------------------------------------
    def finish(self, status):
        """Close the journal and write ``episodes.parquet`` and ``summary.json`` (also after an interruption)."""
        self.journal.close()
        self._write_best()
        if self._progress is not None:
            try:
                self._progress.set_postfix_str(self._postfix(), refresh=False)
                self._progress.close()
            except OSError:
                self._drop_progress()
        wall = time.perf_counter() - self._t0
        records = self.experiment.generation_records
        cols = write_episodes(os.path.join(self.out_dir, EPISODES), self.config, records)
        counters = dict(self.counters, requeued=self.scheduler.requeued)
        before = self._previous.get("counters", {})
        total = {k: int(v) + int(before.get(k, 0)) for k, v in counters.items()}
        effective = {}
        for (space, _), state in self.experiment.runs.items():
            if space not in effective and hasattr(state, "es"):  # a sweep has no optimiser
                effective[space] = cmaes.effective_options(state.es)
        data = summary(self.config, cols, self._elapsed_before + wall, status, total, cma_effective=effective)
        data["processes"] = int(self._previous.get("processes", 0)) + 1
        this = self._done_results - self._results_at_start
        data["this_process"] = {"episodes": this, "wall_seconds": wall,
                                "episodes_per_second": this / wall if wall > 0 else 0.0, "counters": counters}
        write_summary(os.path.join(self.out_dir, SUMMARY), data)
        if self.recorder is not None:
            self.recorder.close()
        self.release()
        return data

    def release(self):
        """Give up the output folder's lock (another coordinator may resume it from here on)."""
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def _write_best(self):
        """``best.npz``: per space and run the best sample ever evaluated, its reward and episode."""
        import io

        from .journal import atomic_write

        arrays = {}
        for (space, run), st in self.experiment.runs.items():
            if st.best_weights is not None:
                arrays[f"{space}/{run}/weights"] = st.best_weights
                arrays[f"{space}/{run}/reward"] = np.array(st.best_reward)
                arrays[f"{space}/{run}/episode"] = np.array(st.best_episode)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write(os.path.join(self.out_dir, BEST), buf.getvalue())


def silence(stream):
    """Point a standard stream whose reader is gone (a closed pipe) at /dev/null, so that writing, including the
    interpreter's final flush, no longer raises."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, stream.fileno())
        os.close(devnull)
    except (OSError, ValueError):  # pragma: no cover - not a real file descriptor
        pass


def install_signal_handlers(stop_event):
    """SIGINT and SIGTERM set ``stop_event`` (the loops then checkpoint and exit cleanly)."""
    install_stop_handlers(stop_event)
