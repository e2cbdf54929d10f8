"""The Zenoh side of the coordinator: translates queries and liveliness samples into the core's events, and the
core's reply instructions into replies.

One thread runs the serve loop. Zenoh callbacks only put queries and liveliness samples into an inbox; the loop
decodes each into an event of :mod:`coordinator.core`, hands it to the :class:`coordinator.engine.Engine` (which
gives it to the core and carries out the journal, strategy and observer instructions) and answers the queries as
the core says. The server holds no state of the job: held lease requests, workers alive, leases and counters are
the core's. Evaluations the core asks of the coordinator itself (a referee, a second opinion no worker can give)
run on a thread of their own, so the loop keeps answering meanwhile.
"""
from __future__ import annotations

import logging
import queue
import time
from concurrent.futures import ThreadPoolExecutor

import protocol
from protocol import Keys, ProtocolError, ResultBatch, WorkRequest

from .core import (
    Closing,
    Evaluated,
    LeaseRequested,
    MessageMalformed,
    ReplyAck,
    ReplyError,
    ReplyLease,
    ReplyWait,
    ResultsArrived,
    Tick,
    WorkerAppeared,
    WorkerGone,
)
from .engine import few_collections

__all__ = ["NamespaceBusy", "ProblemUnsupported", "Server"]

log = logging.getLogger("approxik.coordinator")


#: The field of each reply instruction that holds its message.
_MESSAGE = {ReplyLease: "lease", ReplyWait: "wait", ReplyAck: "ack"}


class ProblemUnsupported(RuntimeError):
    """A worker cannot run the job's problem (a plug-in or robot its installation lacks)."""


class NamespaceBusy(RuntimeError):
    """Another coordinator is alive in the namespace."""


class Server:
    """Serves an engine's tasks to the workers of a namespace.

    Parameters
    ----------
    engine : coordinator.engine.Engine
    """

    def __init__(self, engine):
        self.engine = engine

    def serve(self, session, keys: Keys, stop, hold_s=1.0, poll_s=0.05, notice=None):
        """Serve leases and collect results over ``session`` until the job is done or ``stop`` (an Event) is set.

        ``notice(text)`` (if given) is told while no worker is alive in the namespace (every
        :attr:`coordinator.core.Core.NOTICE_S` seconds). Returns "done" or "interrupted"; raises
        :class:`NamespaceBusy` when another coordinator serves ``keys``.
        """
        engine, core = self.engine, self.engine.core
        others = self.live_coordinators(session, keys)
        if others:
            raise NamespaceBusy(f"another coordinator (Zenoh id {others[0]}) is serving namespace "
                                f"{keys.namespace!r}; choose another --namespace or wait for it to end")
        inbox = queue.Queue()
        core.hold_s, core.poll_s, core.namespace = float(hold_s), float(poll_s), keys.namespace
        engine.reply, engine.notice = self._reply, notice
        # one thread evaluates what the core asks of the coordinator, in order, while the loop goes on answering
        aside = ThreadPoolExecutor(max_workers=1, thread_name_prefix="approxik-referee")

        def evaluate(task):
            try:
                inbox.put(("evaluated", engine.evaluate_here(task)))
            except Exception:  # pragma: no cover - the workers' own code: a bug, not a bad message
                log.exception("the coordinator's own evaluation of %s failed", task.key)

        engine.evaluate = lambda task: aside.submit(evaluate, task)
        lease_q = session.declare_queryable(keys.lease, lambda q: inbox.put(("lease", q)))
        result_q = session.declare_queryable(keys.results, lambda q: inbox.put(("results", q)))
        alive_sub = session.liveliness().declare_subscriber(keys.workers_alive, lambda s: inbox.put(("alive", s)),
                                                            history=True)
        token = session.liveliness().declare_token(keys.coordinator_alive(session.zid()))
        engine.job.set_notify(lambda: inbox.put(("engine", None)))  # wake the loop when new tasks are ready
        try:
            with few_collections():  # the serve loop allocates a few short-lived objects per episode
                while not engine.done and not stop.is_set() and engine.unsupported is None:
                    try:
                        kind, item = inbox.get(timeout=poll_s)
                    except queue.Empty:
                        kind, item = None, None
                    engine.handle(self._event(kind, item), time.monotonic())
                    engine.pump()  # outside the core: a failed engine process ends the serve loop
                status = "done" if engine.done else "interrupted"
                engine.handle(Closing())
                if engine.unsupported is not None:
                    u = engine.unsupported
                    raise ProblemUnsupported(f"worker {u.worker!r} cannot run this experiment's problem: {u.text}. "
                                             "Install it on every worker of the namespace")
                # answer what is still in the inbox so late result batches are not lost
                while True:
                    try:
                        kind, item = inbox.get_nowait()
                    except queue.Empty:
                        break
                    if kind in ("results", "lease", "evaluated"):
                        engine.handle(self._event(kind, item))
                return status
        finally:
            aside.shutdown(wait=False, cancel_futures=True)
            engine.job.set_notify(None)
            engine.reply = engine.notice = engine.evaluate = None
            for entity in (lease_q, result_q, alive_sub, token):
                try:
                    entity.undeclare()
                except Exception:  # already gone with the session
                    pass

    @staticmethod
    def live_coordinators(session, keys, timeout=2.0):
        """Zenoh ids of the other coordinators alive in the namespace (from their liveliness tokens)."""
        found = []
        try:
            for reply in session.liveliness().get(keys.coordinators_alive, timeout=timeout):
                if reply.ok is not None:
                    found.append(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        except Exception as exc:  # pragma: no cover - a session without a router answers nothing
            log.debug("liveliness query failed: %s", exc)
        return [z for z in found if z != str(session.zid())]

    # -- translation ----------------------------------------------------------------------------------------------
    @staticmethod
    def _event(kind, item):
        """The core's event for an inbox item."""
        if kind == "lease":
            return Server._decoded(item, WorkRequest, "lease request", LeaseRequested)
        if kind == "results":
            return Server._decoded(item, ResultBatch, "result batch", ResultsArrived)
        if kind == "alive":
            import zenoh  # here, not at the top: commands that never serve (report, compare-ik) start faster

            worker = Keys.worker_of(item.key_expr)
            return WorkerAppeared(worker) if item.kind == zenoh.SampleKind.PUT else WorkerGone(worker)
        if kind == "evaluated":
            return Evaluated(item)
        return Tick()

    @staticmethod
    def _decoded(query, expect, what, event):
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            return event(query, protocol.decode(payload, expect=expect))
        except ProtocolError as exc:
            return MessageMalformed(query, what, str(exc))

    # -- replies --------------------------------------------------------------------------------------------------
    def _reply(self, instruction):
        query, kind = instruction.query, type(instruction)
        if query is None:
            return
        try:
            if kind is ReplyError:
                query.reply_err(instruction.text.encode())
            else:
                query.reply(str(query.key_expr), protocol.encode(getattr(instruction, _MESSAGE[kind])))
        except Exception as exc:  # a querier that has gone never stops the loop
            log.debug("reply failed: %s", exc)
        finally:
            self._drop(query)

    @staticmethod
    def _drop(query):
        try:
            query.drop()
        except Exception:
            pass
