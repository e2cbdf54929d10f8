"""Where the CMA-ES instances of an experiment run: in the coordinator's process, or sharded over engine processes.

Every run (space, run) of an experiment is an independent CMA-ES; its candidates depend only on its own rewards.
A pool holds the strategies and answers "here are the rewards of generation g, ask generation g + 1"
asynchronously, so the coordinator keeps serving while the eigendecompositions run:

* :class:`LocalPool` (``engines=0``): the strategies live in this process; a tell is answered at once.
* :class:`ProcessPool` (``engines=N``): N engine processes (``spawn``), each owning a fixed subset of the runs
  (the k-th run in experiment order goes to engine k mod N). Results are bit-identical for every N: a run sees the
  same rewards in the same order wherever its strategy lives (BLAS is single-threaded in every process).

Pools exchange plain data (candidate matrices, reward lists) over pipes; the coordinator's journal, leases and
outputs do not change with N, so a folder written with one N resumes with any other.
"""
from __future__ import annotations

import contextlib
import hashlib
import logging
import multiprocessing
import os
import signal
import threading
import time
from collections import deque
from multiprocessing.connection import wait

import numpy as np

from . import cmaes

__all__ = [
    "EngineFailed",
    "LocalPool",
    "ProcessPool",
    "candidates_digest",
    "default_engines",
    "make_pool",
    "one_blas_thread",
    "single_threaded_blas",
    "start_with_one_blas_thread",
]

log = logging.getLogger("approxik.coordinator")


class EngineFailed(RuntimeError):
    """An engine process ended or failed; the journal holds every completed generation (resume with any N)."""


def default_engines(cpu_count=None):
    """Engine processes of a coordinator on its own machine: one per core beside the serve loop's and the
    router's, at most 4.

    Measured on 2 cores (``benchmarks/service.py --capacity``, 8 synthetic workers): 2 engines serve about 12 %
    more episodes per second than none, one engine 6 % fewer (a round trip per generation and no core of its own);
    on such a machine the cores are better left to the workers. One serve loop feeds about one engine's worth of
    episodes (50-58 us per episode against an engine's 60-68); beyond that, serve processes
    (:mod:`coordinator.shards`) scale further, so more than 4 engines per coordinator would only cost memory.
    """
    n = cpu_count or os.cpu_count() or 1
    return min(4, max(0, n - 2))


_BLAS = None
_ONE_THREAD = 0  # depth of one_blas_thread() scopes in this process

#: The environment variables that make BLAS start with one thread in a new process.
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _controller():
    global _BLAS
    if _BLAS is None:
        # scipy ships a BLAS of its own beside numpy's (CMA-ES's covariance update calls it): loaded first, so that
        # the controller, which sees only the libraries loaded when it scans, limits both
        import scipy.linalg.blas  # noqa: F401
        from threadpoolctl import ThreadpoolController  # scanning the loaded libraries is slow: once, when needed

        _BLAS = ThreadpoolController()
    return _BLAS


def single_threaded_blas():
    """Context in which BLAS/LAPACK use one thread (nothing to do inside :func:`one_blas_thread`).

    CMA-ES's eigendecompositions give results that differ in the last bits with the number of BLAS threads, which
    would make runs depend on the environment (OPENBLAS_NUM_THREADS) of the process they run in.
    """
    if _ONE_THREAD:
        return contextlib.nullcontext()
    return _controller().limit(limits=1, user_api="blas")


@contextlib.contextmanager
def one_blas_thread():
    """BLAS/LAPACK with one thread for as long as a job runs in this process, set once.

    Switching the thread count around every CMA-ES call (:func:`single_threaded_blas` alone) cost more than the
    calls where BLAS starts with several threads: OpenBLAS wakes or creates its threads again each time (measured
    with the strategy pool alone on 2 cores: 120 instead of 61 us of CPU per episode in this process, 315 instead
    of 65 in two engine processes, and 4 times fewer episodes per second). The earlier setting is restored after.
    """
    global _ONE_THREAD
    with contextlib.nullcontext() if _ONE_THREAD else _controller().limit(limits=1, user_api="blas"):
        _ONE_THREAD += 1
        try:
            yield
        finally:
            _ONE_THREAD -= 1


def start_with_one_blas_thread(process):
    """``process.start()`` (a ``spawn`` process) with :data:`BLAS_THREAD_VARIABLES` set to 1 in its environment,
    so that its BLAS never starts other threads.
    """
    saved = {k: os.environ.get(k) for k in BLAS_THREAD_VARIABLES}
    os.environ.update({k: "1" for k in BLAS_THREAD_VARIABLES})
    try:
        process.start()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def candidates_digest(X):
    """Digest of a generation's candidate matrix (checks that a replay reproduces the recorded asks)."""
    return hashlib.sha256(np.ascontiguousarray(X, dtype="<f8").tobytes()).hexdigest()[:16]


class Strategies:
    """The CMA-ES of some runs, stepped synchronously (what :class:`LocalPool` and each engine process hold).

    Parameters
    ----------
    config : dict
        ``cma`` (preset), ``cma_options``, ``popsize``, ``episodes``.
    starts : dict
        (space, run) -> (initial mean (n_weights,), initial sigma).
    """

    def __init__(self, config, starts):
        self.popsize = int(config["popsize"])
        self.n_generations = -(-int(config["episodes"]) // self.popsize)
        self.es, self.X = {}, {}
        for key, (x0, sigma0) in starts.items():
            with single_threaded_blas():
                self.es[key] = cmaes.make_strategy(config["cma"], np.asarray(x0, dtype=np.float64), float(sigma0),
                                                   self.popsize, key[1], config["cma_options"])

    def ask(self, key):
        """The next generation's candidates (popsize, n_weights)."""
        with single_threaded_blas():
            self.X[key] = np.asarray(self.es[key].ask(), dtype=np.float64)
        return self.X[key]

    def tell(self, key, generation, rewards):
        """Give generation ``generation``'s rewards (maximised); returns the next generation's candidates, or None
        after the last generation.
        """
        if generation + 1 >= self.n_generations:
            self.X.pop(key, None)
            return None
        with single_threaded_blas():
            self.es[key].tell(self.X[key], [-float(r) for r in rewards])
        return self.ask(key)

    def replay(self, key, records):
        """Re-apply journal records of one run from generation 0 (resume).

        Returns
        -------
        (X, best_rows) : (array or None, list of array)
            The current generation's candidates (None when the run is complete) and, per record, the candidate of
            its best reward (what the coordinator keeps as the best weights).

        Raises
        ------
        ValueError
            When a replayed generation asks other candidates than recorded.
        """
        X = self.X[key]  # generation 0, asked by start
        best_rows = []
        for g, rec in enumerate(records):
            if rec["digest"] != candidates_digest(X):
                raise ValueError(f"Replaying {key[0]}/{key[1]} generation {g} asked other candidates than recorded "
                                 "(different library versions?); cannot resume")
            best_rows.append(X[int(np.argmax(rec["rewards"]))].copy())
            X = self.tell(key, g, rec["rewards"])
        return X, best_rows


class LocalPool:
    """The strategies in this process: a tell is answered at once (``engines=0``)."""

    engines = 0

    def __init__(self, config, starts):
        self._strategies = Strategies(config, starts)
        self._ready = deque()
        self._notify = None

    def start(self):
        """Generation 0 of every run: {(space, run): X}."""
        return {key: self._strategies.ask(key) for key in self._strategies.es}

    def replay(self, records):
        """Replay each run's journal records ({key: [record, ...]}); returns {key: (X, best_rows)}."""
        return {key: self._strategies.replay(key, recs) for key, recs in records.items()}

    def tell(self, key, generation, rewards):
        """Generation ``generation`` of run ``key`` is complete; its successor becomes available from
        :meth:`collect`.
        """
        self._ready.append(_asked(key, generation + 1, self._strategies.tell(key, generation, rewards)))
        if self._notify is not None:
            self._notify()

    def collect(self, timeout=0.0):
        """Asked generations that are ready: a list of (key, generation, X or None, digest of X or None)."""
        out = list(self._ready)
        self._ready.clear()
        return out

    def set_notify(self, callback):
        """Call ``callback()`` (from any thread) whenever a generation becomes ready."""
        self._notify = callback

    def close(self):
        """Nothing to release."""


def _asked(key, generation, X):
    """What a pool's :meth:`collect` gives for a run's asked generation: the digest is taken where the strategy runs
    (an engine process, not the serve loop: the journal record needs it).
    """
    return key, generation, X, None if X is None else candidates_digest(X)


def _engine_main(conn, config, starts):
    """An engine process: step its runs' strategies on request until told to close or the coordinator is gone."""
    # the coordinator owns shutdown: an interrupt of the terminal's process group must not end an engine first
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        strategies = Strategies(config, starts)
        _engine_loop(conn, strategies)
    except Exception as exc:  # report, then end: the coordinator stops with this message
        try:
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
        except Exception:
            pass


def _engine_loop(conn, strategies):
    with one_blas_thread():
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                return  # the coordinator is gone
            op = msg[0]
            if op == "start":
                conn.send(("started", {key: strategies.ask(key) for key in strategies.es}))
            elif op == "replay":
                try:
                    conn.send(("replayed", {key: strategies.replay(key, recs) for key, recs in msg[1].items()}))
                except ValueError as exc:
                    conn.send(("error", str(exc)))
            elif op == "tell":
                _, key, generation, rewards = msg
                conn.send(("asked", *_asked(key, generation + 1, strategies.tell(key, generation, rewards))))
            elif op == "close":
                return


class ProcessPool:
    """The strategies sharded over ``engines`` processes.

    Parameters
    ----------
    config, starts
        As for :class:`Strategies`; run k of ``starts`` (in its order) goes to engine k mod ``engines``.
    engines : int

    Attributes
    ----------
    answer_timeout : float
        Seconds an engine may take to answer a tell (one CMA-ES update: milliseconds) before it counts as hung and
        :meth:`collect` raises :class:`EngineFailed` (a stopped or deadlocked process never ends by itself).
    """

    answer_timeout = 300.0

    def __init__(self, config, starts, engines):
        if int(engines) < 1:
            raise ValueError(f"Expected engines >= 1, got {engines!r}")
        keys = list(starts)
        self.engines = min(int(engines), max(1, len(keys)))
        self.owner = {key: k % self.engines for k, key in enumerate(keys)}
        ctx = multiprocessing.get_context("spawn")
        self._conns, self._procs = [], []
        self._ready = deque()
        self._errors = []
        self._notify = None
        self._cond = threading.Condition()
        self._receiver = None
        self._closing = False
        self._pending = {}  # key -> (engine, monotonic time of its tell) until the engine answers
        try:
            for e in range(self.engines):
                parent, child = ctx.Pipe()
                shard = {key: starts[key] for key in keys if self.owner[key] == e}
                proc = ctx.Process(target=_engine_main, args=(child, config, shard), name=f"approxik-engine-{e}",
                                   daemon=True)
                start_with_one_blas_thread(proc)
                child.close()
                self._conns.append(parent)
                self._procs.append(proc)
        except BaseException:
            self.close()
            raise

    def _gather(self, op, payloads):
        """Send ``op`` to every engine (with its payload) and return their merged answers. Synchronous: only
        before the first :meth:`tell` (the receiver thread owns the pipes from then on).
        """
        for conn, payload in zip(self._conns, payloads):
            conn.send((op,) if payload is None else (op, payload))
        out = {}
        for e, conn in enumerate(self._conns):
            try:
                answer = conn.recv()
            except (EOFError, OSError):
                raise EngineFailed(f"engine process {e} ended unexpectedly (exit code "
                                   f"{self._procs[e].exitcode})") from None
            if answer[0] == "error":
                raise ValueError(answer[1])
            out.update(answer[1])
        return out

    def start(self):
        """Generation 0 of every run: {(space, run): X}."""
        return self._gather("start", [None] * self.engines)

    def replay(self, records):
        """Replay each run's journal records ({key: [record, ...]}) on its engine; returns {key: (X, best_rows)}.
        Raises ValueError when a replay asks other candidates than recorded.
        """
        if not records:
            return {}
        return self._gather("replay", [{k: v for k, v in records.items() if self.owner[k] == e}
                                       for e in range(self.engines)])

    def _receive(self):
        live = list(self._conns)
        while live and not self._closing:
            for conn in wait(live, timeout=0.2):
                e = self._conns.index(conn)
                try:
                    msg = conn.recv()
                except (EOFError, OSError):
                    live.remove(conn)
                    msg = ("error", "ended unexpectedly")
                with self._cond:
                    if msg[0] == "asked":
                        self._ready.append(msg[1:])
                        self._pending.pop(msg[1], None)
                    elif not self._closing:
                        self._errors.append(f"engine process {e}: {msg[1]}")
                    self._cond.notify_all()
                if self._notify is not None:
                    self._notify()

    def tell(self, key, generation, rewards):
        """Send generation ``generation``'s rewards of run ``key`` to its engine; the next generation arrives
        through :meth:`collect`.
        """
        if self._receiver is None:
            self._receiver = threading.Thread(target=self._receive, name="engines", daemon=True)
            self._receiver.start()
        try:
            with self._cond:
                self._pending[key] = (self.owner[key], time.monotonic())
            self._conns[self.owner[key]].send(("tell", key, generation, [float(r) for r in rewards]))
        except (BrokenPipeError, OSError):
            raise EngineFailed(f"engine process {self.owner[key]} ended unexpectedly") from None

    def collect(self, timeout=0.0):
        """Asked generations that are ready: a list of (key, generation, X or None, digest of X or None); waits up
        to ``timeout`` seconds for the first one. Raises :class:`EngineFailed` when an engine failed.
        """
        with self._cond:
            if not self._ready and not self._errors and timeout > 0:
                self._cond.wait(timeout)
            if self._errors:
                raise EngineFailed(self._errors[0])
            if self._pending:
                engine, since = min(self._pending.values(), key=lambda p: p[1])
                waited = time.monotonic() - since
                if waited > self.answer_timeout:
                    raise EngineFailed(f"engine process {engine} (pid {self._procs[engine].pid}) has not answered "
                                       f"for {waited:.0f} s: it is stopped or hung")
            out = list(self._ready)
            self._ready.clear()
        return out

    def set_notify(self, callback):
        """Call ``callback()`` (from the receiver thread) whenever a generation becomes ready."""
        self._notify = callback

    def close(self):
        """End the engine processes (they also end by themselves when this process is gone)."""
        self._closing = True
        for conn in self._conns:
            try:
                conn.send(("close",))
            except Exception:
                pass
        for proc in self._procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=5)
        if self._receiver is not None:
            self._receiver.join(timeout=5)
            self._receiver = None
        for conn in self._conns:
            conn.close()
        self._conns, self._procs = [], []


def make_pool(config, starts, engines=0):
    """A :class:`LocalPool` (``engines=0``) or a :class:`ProcessPool` of ``engines`` processes."""
    if engines == 0:
        return LocalPool(config, starts)
    return ProcessPool(config, starts, engines)
