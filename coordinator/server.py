"""The Zenoh side of the coordinator: translates queries and liveliness samples into the core's events, and the
core's reply instructions into replies.

One thread runs the serve loop. Zenoh callbacks only put queries and liveliness samples into an inbox; the loop
decodes each into an event of :mod:`coordinator.core`, hands it to the :class:`coordinator.engine.Engine` (which
gives it to the core and carries out the journal, strategy and observer instructions) and hands the replies the
core says to a thread that sends them (:class:`Replier`). The server holds no state of the job: held lease
requests, workers alive, leases and counters are the core's. Evaluations the core asks of the coordinator itself (a
referee, a second opinion no worker can give) run on a thread of their own, so the loop keeps answering meanwhile.

With a :class:`protocol.auth.Keyring` (a cluster key), every request must be sealed by a worker credential: the
event carries the identity the seal proves, and the reply is sealed for that worker and request. Another
coordinator's token stops this one from starting only if that coordinator proves it holds the same cluster key.
"""
from __future__ import annotations

import logging
import queue
import secrets
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import protocol
from protocol import Keys, MalformedMessage, ProtocolError, ResultBatch, Sealed, WorkRequest
from protocol.auth import hello_proof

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
from .strategies import one_blas_thread

__all__ = ["NamespaceBusy", "ProblemUnsupported", "Replier", "Server"]

log = logging.getLogger("approxik.coordinator")


#: The field of each reply instruction that holds its message.
_MESSAGE = {ReplyLease: "lease", ReplyWait: "wait", ReplyAck: "ack"}


class ProblemUnsupported(RuntimeError):
    """A worker cannot run the job's problem (a plug-in or robot its installation lacks)."""


class NamespaceBusy(RuntimeError):
    """Another coordinator is alive in the namespace."""


class _Sealed:
    """A query whose request was sealed: what its reply must be sealed with."""

    __slots__ = ("query", "identity", "nonce")

    def __init__(self, query, identity, nonce):
        self.query, self.identity, self.nonce = query, identity, nonce


class Replier:
    """Sends replies from a thread of its own, in the order given: ``send(instruction)`` for each :meth:`put`.

    A Zenoh reply returns once its message is in the session's queue, which for a lease of a few hundred KB waits
    for the router to read when the cores are busy (about a millisecond per lease on 2 cores): the serve loop goes
    on with the next event meanwhile.
    """

    def __init__(self, send):
        self._send = send
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="approxik-replies", daemon=True)
        self._thread.start()

    def put(self, instruction):
        """Queue ``instruction`` to be sent."""
        self._queue.put(instruction)

    def close(self, timeout=30.0):
        """Send what is queued, then end the thread (waits at most ``timeout`` seconds)."""
        self._queue.put(None)
        self._thread.join(timeout)

    def _run(self):
        while True:
            instruction = self._queue.get()
            if instruction is None:
                return
            self._send(instruction)


class Server:
    """Serves an engine's tasks to the workers of a namespace.

    Parameters
    ----------
    engine : coordinator.engine.Engine
    keyring : protocol.auth.Keyring, optional
        The cluster key: accept only requests sealed by a worker credential of it (default: plain requests, whose
        identity is the name they give).
    """

    def __init__(self, engine, keyring=None):
        self.engine = engine
        self.keyring = keyring
        self._inbox: queue.Queue = queue.Queue()

    def serve(self, session, keys: Keys, stop, hold_s=1.0, poll_s=0.05, notice=None, group=None):
        """Serve leases and collect results over ``session`` until the job is done or ``stop`` (an Event) is set.

        ``notice(text)`` (if given) is told while no worker is alive in the namespace (every
        :attr:`coordinator.core.Core.NOTICE_S` seconds). ``group``: the coordinator this session is one serve
        process of (see :mod:`protocol.keys`; default: a coordinator of its own, named by its Zenoh id). Returns
        "done" or "interrupted"; raises :class:`NamespaceBusy` when another coordinator serves ``keys``.
        """
        engine, core = self.engine, self.engine.core
        zid = str(session.zid())
        inbox = self._inbox  # (events posted before the loop starts wait in it)
        group = zid if group is None else str(group)
        others = self.live_coordinators(session, keys, self.keyring, group=group)
        if others:
            raise NamespaceBusy(f"another coordinator (Zenoh id {others[0]}) is serving namespace "
                                f"{keys.namespace!r}; choose another --namespace or wait for it to end")
        core.hold_s, core.poll_s, core.namespace = float(hold_s), float(poll_s), keys.namespace
        replier = Replier(self._reply)
        engine.reply, engine.notice = replier.put, notice
        # one thread evaluates what the core asks of the coordinator, in order, while the loop goes on answering
        aside = ThreadPoolExecutor(max_workers=1, thread_name_prefix="approxik-referee")

        def evaluate(task):
            try:
                inbox.put(("evaluated", engine.evaluate_here(task)))
            except Exception:  # pragma: no cover - the workers' own code: a bug, not a bad message
                log.exception("the coordinator's own evaluation of %s failed", task.key)

        engine.evaluate = lambda task: aside.submit(evaluate, task)
        lease_q = session.declare_queryable(keys.lease(zid), lambda q: inbox.put(("lease", q)))
        result_q = session.declare_queryable(keys.results(zid), lambda q: inbox.put(("results", q)))
        alive_sub = session.liveliness().declare_subscriber(keys.workers_alive, lambda s: inbox.put(("alive", s)),
                                                            history=True)
        hello_q = None
        if self.keyring is not None:
            key = self.keyring.cluster_key
            hello_q = session.declare_queryable(keys.hello, lambda q: self._hello(q, key, zid))
        token = session.liveliness().declare_token(keys.coordinator_alive(zid, group))
        engine.job.set_notify(lambda: inbox.put(("engine", None)))  # wake the loop when new tasks are ready
        try:
            # the serve loop allocates a few short-lived objects per episode; CMA-ES in this process needs one thread
            with few_collections(), one_blas_thread():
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
            replier.close()  # after the replies of the loop's last events
            aside.shutdown(wait=False, cancel_futures=True)
            engine.job.set_notify(None)
            engine.reply = engine.notice = engine.evaluate = None
            for entity in (lease_q, result_q, alive_sub, token, hello_q):
                if entity is None:
                    continue
                try:
                    entity.undeclare()
                except Exception:  # already gone with the session
                    pass

    def post(self, event):
        """Hand the serve loop a core event from another thread (e.g. :class:`coordinator.core.Distrusted`)."""
        self._inbox.put(("event", event))

    @staticmethod
    def _hello(query, key, zid):
        try:
            nonce = query.payload.to_bytes() if query.payload is not None else b""
            if 8 <= len(nonce) <= 64:
                query.reply(str(query.key_expr), hello_proof(key, nonce, zid))
        except Exception as exc:  # a querier that has gone
            log.debug("hello reply failed: %s", exc)
        finally:
            Server._drop(query)

    @staticmethod
    def live_coordinators(session, keys, keyring=None, timeout=2.0, group=None):
        """Zenoh ids of the sessions of other coordinators alive in the namespace (not of ``group``, default: this
        session's own): those with a liveliness token, and, given a ``keyring``, only those that prove they hold its
        cluster key (an impostor's token is named and ignored).
        """
        own = str(session.zid())
        group = own if group is None else str(group)
        found = []
        try:
            for reply in session.liveliness().get(keys.coordinators_alive, timeout=timeout):
                if reply.ok is not None:
                    theirs, zid = Keys.coordinator_of(reply.ok.key_expr)
                    if theirs != group and zid != own:
                        found.append(zid)
        except Exception as exc:  # pragma: no cover - a session without a router answers nothing
            log.debug("liveliness query failed: %s", exc)
        if keyring is None or not found:
            return found
        import zenoh

        nonce = secrets.token_bytes(16)
        proven = set()
        try:
            for reply in session.get(keys.hello, payload=nonce, timeout=timeout, target=zenoh.QueryTarget.ALL,
                                     consolidation=zenoh.ConsolidationMode.NONE):
                if reply.ok is None or reply.replier_id is None:
                    continue
                source = str(reply.replier_id.zid)
                if reply.ok.payload.to_bytes() == hello_proof(keyring.cluster_key, nonce, source):
                    proven.add(source)
        except Exception as exc:  # pragma: no cover
            log.debug("hello query failed: %s", exc)
        ignored = [z for z in found if z not in proven]
        if ignored:
            log.warning("ignoring coordinator token(s) of %s in namespace %s: they do not prove this cluster's key",
                        ", ".join(ignored[:5]), keys.namespace)
        return [z for z in found if z in proven]

    # -- translation ----------------------------------------------------------------------------------------------
    def _event(self, kind, item):
        """The core's event for an inbox item."""
        if kind == "lease":
            return self._decoded(item, WorkRequest, "lease request", LeaseRequested)
        if kind == "results":
            return self._decoded(item, ResultBatch, "result batch", ResultsArrived)
        if kind == "alive":
            import zenoh  # here, not at the top: commands that never serve (report, compare-ik) start faster

            worker = Keys.worker_of(item.key_expr)
            return WorkerAppeared(worker) if item.kind == zenoh.SampleKind.PUT else WorkerGone(worker)
        if kind == "evaluated":
            return Evaluated(item)
        if kind == "event":
            return item
        return Tick()

    def _decoded(self, query, expect, what, event):
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            message = protocol.decode(payload, expect=(expect, Sealed))
            if type(message) is not Sealed:
                if self.keyring is not None:
                    raise MalformedMessage("this coordinator takes only sealed requests: start the worker with a "
                                           "credential of its cluster key (approxik-worker --credential)")
                return event(query, message)
            if self.keyring is None:
                raise MalformedMessage("a sealed request, but this coordinator has no cluster key "
                                       "(approxik-coordinator --cluster-key)")
            identity, body = self.keyring.open_request(message)
            return event(_Sealed(query, identity, message.nonce), protocol.decode(body, expect=expect), identity)
        except ProtocolError as exc:
            return MessageMalformed(query, what, str(exc))

    # -- replies --------------------------------------------------------------------------------------------------
    def _reply(self, instruction):
        query, kind = instruction.query, type(instruction)
        if query is None:
            return
        sealed = None
        if type(query) is _Sealed:
            sealed, query = query, query.query
        try:
            if kind is ReplyError:
                query.reply_err(instruction.text.encode())
            else:
                message = getattr(instruction, _MESSAGE[kind])
                data = (protocol.encode(message) if sealed is None
                        else self.keyring.seal_reply(sealed.identity, sealed.nonce, message))
                query.reply(str(query.key_expr), data)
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
