"""The Zenoh side of the coordinator: lease and result queryables, worker liveliness, held lease requests.

One thread owns all state. Zenoh callbacks only put queries and liveliness samples into an inbox; the serve loop
answers them and hands results to the :class:`coordinator.engine.Engine`. A lease request that finds the queue
empty is held (long poll) until work appears or ``hold_s`` passes, then answered with a Wait. Malformed messages
get an error reply and a log line; nothing crashes the loop.
"""
from __future__ import annotations

import logging
import queue
import time

import protocol
from protocol import Ack, Keys, Lease, ProtocolError, ResultBatch, Wait, WorkRequest

from .journal import DiskError

__all__ = ["Server", "NamespaceBusy"]

log = logging.getLogger("approxik.coordinator")


class NamespaceBusy(RuntimeError):
    """Another coordinator is alive in the namespace."""


class Server:
    """Serves an engine's tasks to the workers of a namespace.

    Parameters
    ----------
    engine : coordinator.engine.Engine
        Its ``live_workers`` are kept up to date from the workers' liveliness tokens and lease requests.
    """

    def __init__(self, engine):
        self.engine = engine
        self.scheduler = engine.scheduler
        self.counters = engine.counters
        self.live_workers = engine.live_workers
        self._blameless_until = -1.0  # losses before this monotonic time are the infrastructure's

    #: Seconds without any worker before (and between) the "waiting for workers" notices.
    NOTICE_S = 5.0
    #: An iteration of the serve loop that took this much longer than its poll [s] means this process was stopped or
    #: starved (SIGSTOP, a suspended VM) or busy (a long referee evaluation): its session may have been dropped by
    #: the router, and the losses that follow are not the workers' fault.
    FREEZE_S = 2.0
    #: Seconds after a freeze during which lost workers and expired leases charge nothing.
    AFTER_FREEZE_S = 15.0

    def serve(self, session, keys: Keys, stop, hold_s=1.0, poll_s=0.05, notice=None):
        """Serve leases and collect results over ``session`` until the job is done or ``stop`` (an Event) is set.

        ``notice(text)`` (if given) is told every :attr:`NOTICE_S` seconds while no worker is alive in the
        namespace. Returns "done" or "interrupted"; raises :class:`NamespaceBusy` when another coordinator serves
        ``keys``.
        """
        engine = self.engine
        others = self.live_coordinators(session, keys)
        if others:
            raise NamespaceBusy(f"another coordinator (Zenoh id {others[0]}) is serving namespace "
                                f"{keys.namespace!r}; choose another --namespace or wait for it to end")
        inbox = queue.Queue()
        lease_q = session.declare_queryable(keys.lease, lambda q: inbox.put(("lease", q)))
        result_q = session.declare_queryable(keys.results, lambda q: inbox.put(("results", q)))
        alive_sub = session.liveliness().declare_subscriber(keys.workers_alive, lambda s: inbox.put(("alive", s)),
                                                            history=True)
        token = session.liveliness().declare_token(keys.coordinator_alive(session.zid()))
        engine.job.set_notify(lambda: inbox.put(("engine", None)))  # wake the loop when new tasks are ready
        held = []  # (arrival time, query, request)
        alone_since = time.monotonic()  # since when no worker is alive (None: one is)
        try:
            now = time.monotonic()
            while not engine.done and not stop.is_set():
                before = now  # the previous iteration: a stop can hit the loop anywhere
                try:
                    kind, item = inbox.get(timeout=poll_s)
                except queue.Empty:
                    kind, item = None, None
                now = time.monotonic()
                if now - before > poll_s + self.FREEZE_S:
                    self._blameless_until = now + self.AFTER_FREEZE_S
                    self.counters["freezes"] += 1
                    log.warning("the coordinator did not run for %.1f s (stopped or starved); workers lost and "
                                "leases expired in the next %.0f s charge no attempt", now - before,
                                self.AFTER_FREEZE_S)
                try:
                    if kind == "lease":
                        self._on_lease(item, held, now)
                    elif kind == "results":
                        self._on_results(item)
                    elif kind == "alive":
                        self._on_alive(item, now, held)
                except DiskError:
                    raise  # not the message's fault: stop with a message that names the file
                except Exception as exc:  # no message ends the coordinator
                    self.counters["handler_errors"] += 1
                    engine.warn_once("handler", "dropped a %s message: %s: %s", kind, type(exc).__name__,
                                     str(exc)[:200])
                    if kind in ("lease", "results"):
                        self._reply_err(item, "internal error")
                engine.handle_lost(self.scheduler.expire(now, infrastructure=now < self._blameless_until))
                engine.pump()  # outside the handlers: a failed engine process ends the serve loop
                held = self._serve_held(held, now, hold_s)
                if self.live_workers:
                    alone_since = None
                elif alone_since is None:
                    alone_since = now
                elif notice is not None and now - alone_since >= self.NOTICE_S:
                    alone_since = now
                    notice(f"waiting for workers in namespace {keys.namespace}")
            status = "done" if engine.done else "interrupted"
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
            engine.job.set_notify(None)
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

    # -- replies --------------------------------------------------------------------------------------------------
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

    # -- handlers -------------------------------------------------------------------------------------------------
    def _on_lease(self, query, held, now):
        request = self._decode_query(query, WorkRequest, "lease request")
        if request is None:
            return
        self.live_workers.add(request.worker)
        held.append((now, query, request))

    def _serve_held(self, held, now, hold_s):
        """Answer the held lease requests that can be answered: a lease when there is work for the worker, a Wait
        after ``hold_s``; returns those still held.
        """
        engine, untrusted = self.engine, self.engine.untrusted
        remaining = []
        for arrived, q, req in held:
            if req.worker in untrusted:
                self._reply_err(q, "this worker is not trusted by the coordinator")
                continue
            if self.scheduler.queued and not self.scheduler.eligible(req.worker):
                if len(self.live_workers - untrusted - {req.worker}) == 0:
                    engine.verify_locally(req.worker)  # nobody else can give the second opinion
            granted = None if engine.done else self.scheduler.lease(req.worker, req.max_tasks, req.seconds_per_task,
                                                                    max(1, len(self.live_workers)), now)
            if granted is not None:
                self._reply(q, str(q.key_expr), Lease(*granted))
            elif now - arrived >= hold_s or engine.done:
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
                status = self.engine.handle_result(result, batch.lease_id, batch.token)
            except (KeyError, ValueError) as exc:  # a result naming a run or candidate that does not exist
                self.counters["malformed"] += 1
                self.engine.warn_once("bad-result", "result %s rejected: %s", result.key, exc)
                continue
            accepted += status == "accepted"
            duplicates += status in ("duplicate", "stale")
            rejected += status == "rejected"
        self._reply(query, str(query.key_expr), Ack(accepted, duplicates, rejected))

    def _on_alive(self, sample, now, held=None):
        import zenoh  # here, not at the top: commands that never serve (report, compare-ik) start faster

        worker = Keys.worker_of(sample.key_expr)
        if sample.kind == zenoh.SampleKind.PUT:
            self.live_workers.add(worker)
        else:
            self.live_workers.discard(worker)
            if held:
                # its waiting requests died with it: a lease granted to one would be lost (and, for a task it
                # would have evaluated alone, charged to that task when the lease expires)
                stale = [h for h in held if h[2].worker == worker]
                held[:] = [h for h in held if h[2].worker != worker]
                for _, q, _ in stale:
                    self._reply(q, str(q.key_expr), Wait(0.0))
            lost = self.scheduler.worker_gone(worker, now, infrastructure=now < self._blameless_until)
            if lost:
                log.warning("worker %s disappeared; %d leased tasks re-queued", worker, len(lost))
            self.engine.handle_lost(lost)
