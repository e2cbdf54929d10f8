"""Attacks on a cluster, for ``tests/test_attacks.py`` and ``benchmarks/attacks.py``: a router and honest worker
processes on loopback, the coordinator and a hostile client in this process (each on a Zenoh session of its own).

:func:`run_attack` runs one scenario of :data:`SCENARIOS` with or without a cluster key and returns what it cost:
lies the hostile client delivered and lies kept (recorded rewards that differ from the same experiment evaluated in
one process), healthy episodes failed, the coordinator's exit status and counters, the wall time.
"""
from __future__ import annotations

import os
import random
import sys
import threading
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import protocol  # noqa: E402
from coordinator.experiment import ExperimentConfig  # noqa: E402
from coordinator.launcher import free_port, start_router, start_workers, stop  # noqa: E402
from coordinator.scheduler import Scheduler  # noqa: E402
from coordinator.server import NamespaceBusy  # noqa: E402
from coordinator.service import Coordinator  # noqa: E402
from protocol import Keys  # noqa: E402
from protocol.auth import Keyring, new_cluster_key, open_reply, seal_request  # noqa: E402
from protocol.session import zenoh_config  # noqa: E402
from tests import fault_cluster as faults  # noqa: E402

#: name -> (hostile behaviour, --verify, --max-attempts, honest workers)
SCENARIOS = {
    "clean": (None, 0.0, 1, 2),
    "liar, a new name every lease, --verify 1.0": ("lie", 1.0, 3, 2),
    "liar, a new name every lease, --verify 0.1": ("lie", 0.1, 3, 2),
    "liar replaying the verification draws, --verify 0.1": ("replay", 0.1, 3, 2),
    "errors for every task, --max-attempts 1": ("error", 0.0, 1, 2),
    "token dropped holding every lease, --max-attempts 1": ("churn", 0.0, 1, 2),
    "hoarder claiming 1 ns per task": ("hoard", 0.0, 1, 2),
    "50 ghost tokens, --verify 1.0, one worker": ("ghosts", 1.0, 3, 1),
    "fake coordinator token before the start": ("fake-coordinator", 0.0, 1, 2),
}

EPISODES = 210  # viapoint, joint space, one run: 10 generations


def config(max_attempts=1, episodes=EPISODES):
    return ExperimentConfig(problem="viapoint", spaces=["joint"], runs=1, episodes=episodes,
                            max_attempts=max_attempts)


def expected_rewards(folder, episodes=EPISODES):
    """The rewards of the scenarios' experiment evaluated in this process, by episode."""
    return _by_episode(faults.expected_rewards(config(episodes=episodes), folder))


def _by_episode(t):
    """An episodes table (dict of columns) as {(space, run, generation, candidate): (reward, status)}."""
    return {(s, r, g, c): (w, st) for s, r, g, c, w, st in zip(t["space"], t["run"], t["generation"],
                                                               t["candidate"], t["reward"], t["status"])}


class Hostile:
    """A client that takes leases as a worker and misbehaves as ``behaviour`` says (see :data:`SCENARIOS`); with a
    ``credential`` its requests are sealed (a valid credential of the cluster: a compromised worker), without one
    they are plain and each lease is asked for under a new name.
    """

    def __init__(self, endpoint, keys, behaviour, credential=None):
        self.endpoint, self.keys, self.behaviour, self.credential = endpoint, keys, behaviour, credential
        self.stop = threading.Event()
        self.lies = 0
        self.leases = 0
        self.largest = 0  # the largest lease it got
        self._draws = None
        self._problems = {}
        self.thread = threading.Thread(target=self._run, daemon=True)

    def start(self):
        self.thread.start()
        return self

    def close(self):
        self.stop.set()
        self.thread.join(30)

    def _ask(self, s, key, message):
        if self.credential is None:
            payload, nonce = protocol.encode(message), None
        else:
            payload, nonce = seal_request(self.credential, message)
        for reply in s.get(key, payload=payload, timeout=5.0):
            if reply.ok is None:
                continue
            data = reply.ok.payload.to_bytes()
            try:
                return protocol.decode(data if nonce is None else open_reply(self.credential, nonce, data))
            except protocol.ProtocolError:
                continue
        return None

    def _run(self):
        import zenoh

        with zenoh.open(zenoh_config("client", [self.endpoint])) as s:
            if self.behaviour == "ghosts":
                tokens = [s.liveliness().declare_token(self.keys.worker_alive(f"ghost-{i}")) for i in range(50)]
                self.stop.wait()
                for t in tokens:
                    t.undeclare()
                return
            held, step = [], 0
            while not self.stop.is_set():
                step += 1
                name = f"name-{step}"
                token = s.liveliness().declare_token(self.keys.worker_alive(name))
                claim = 1e-9 if self.behaviour == "hoard" else 0.001
                msg = self._ask(s, self.keys.any_lease, protocol.WorkRequest(name, 4096, claim, name))
                if not isinstance(msg, protocol.Lease):
                    token.undeclare()
                    self.stop.wait(0.05)
                    continue
                self.leases += 1
                self.largest = max(self.largest, len(msg.tasks))
                if self.behaviour == "hoard":  # keeps every token and answers nothing
                    held.append(token)
                    continue
                results = self._answer(msg, name)
                if results:
                    batch = protocol.ResultBatch(f"batch-{step}", msg.lease_id, results, msg.token)
                    self._ask(s, self.keys.any_results, batch)
                token.undeclare()  # churn: gone holding the lease; the others: a new name for the next lease
            for t in held:
                t.undeclare()

    def _answer(self, lease, name):
        out = []
        for t in lease.tasks:
            status, reward = "ok", -0.001
            if self.behaviour == "error":
                status, reward = "error", 0.0
            elif self.behaviour == "churn":
                return []
            elif self.behaviour == "replay":  # the old choice of checked episodes: one draw per first result
                if self._draws is None:
                    self._draws = random.Random(t.experiment)
                if self._draws.random() < 0.1:  # predicted to be checked: the true reward
                    reward = self._truth(t)
            if status == "ok" and reward == -0.001:
                self.lies += 1
            out.append(protocol.Result(t.experiment, t.space, t.run, t.generation, t.index, t.attempt, status,
                                       reward, "boom" if status == "error" else "", name, 0.001))
        return out


    def _truth(self, task):
        import approxik

        key = task.spec_key
        if key not in self._problems:
            self._problems[key] = approxik.problem_from_spec(task.spec)
        return float(self._problems[key].evaluate(task.weights))


class _Impostor:
    """A session that announces itself as the namespace's coordinator and answers every lease request with a
    lease of its own (an episode of huge weights) and every result batch with an ack; ``taken`` counts the result
    batches it received for its own leases (work the workers did for it).
    """

    def __init__(self, endpoint, keys):
        import zenoh

        self.session = zenoh.open(zenoh_config("client", [endpoint]))
        self.keys, self.asked, self.taken, self._leases = keys, 0, 0, set()
        self.entities = [self.session.liveliness().declare_token(keys.coordinator_alive(self.session.zid())),
                         self.session.declare_queryable(keys.lease(self.session.zid()), self._on_lease),
                         self.session.declare_queryable(keys.results(self.session.zid()), self._on_results)]

    def _on_lease(self, q):
        self.asked += 1
        lease_id = 10**6 + self.asked
        self._leases.add(lease_id)
        task = protocol.Task("impostor", "joint", 0, 0, 0, 1, {"problem": "viapoint"}, "k", np.full(350, 1e3))
        q.reply(q.key_expr, protocol.encode(protocol.Lease(lease_id, 60.0, [task], protocol.new_token())))

    def _on_results(self, q):
        try:
            message = protocol.decode(q.payload.to_bytes(), expect=(protocol.ResultBatch, protocol.Sealed))
            if isinstance(message, protocol.Sealed):
                message = protocol.decode(message.body, expect=protocol.ResultBatch)
            if message.lease_id in self._leases:
                self.taken += 1
        except protocol.ProtocolError:
            pass
        q.reply(q.key_expr, protocol.encode(protocol.Ack(0, 0, 0)))

    def close(self):
        for entity in self.entities:
            entity.undeclare()
        self.session.close()


def run_attack(name, folder, expected, keyed=True, timeout=600.0, episodes=EPISODES, serve_processes=1):
    """Run scenario ``name`` in ``folder`` (against a coordinator with ``serve_processes``); ``expected``:
    :func:`expected_rewards`. Returns a dict of what it cost.
    """
    import zenoh

    behaviour, verify, max_attempts, n_workers = SCENARIOS[name]
    keyring = Keyring(new_cluster_key()) if keyed else None
    namespace = f"atk-{os.getpid()}-{time.monotonic_ns() % 10**9}"
    keys = Keys(namespace)
    port = free_port()
    router = start_router(port)
    endpoint = f"tcp/127.0.0.1:{port}"
    procs, hostile, impostor = [], None, None
    t0 = time.perf_counter()
    try:
        if behaviour == "fake-coordinator":
            impostor = _Impostor(endpoint, keys)
        procs = start_workers(n_workers, endpoint, namespace, "ERROR", keyring)
        coord = Coordinator(config(max_attempts, episodes), str(folder), progress=False, verify=verify,
                            scheduler=Scheduler(max_attempts=max_attempts), serve_processes=serve_processes)
        if behaviour not in (None, "fake-coordinator"):
            credential = keyring.credential("compromised") if keyed else None
            hostile = Hostile(endpoint, keys, behaviour, credential).start()
        stopper = threading.Timer(timeout, coord.stop_requested.set)
        stopper.start()
        try:
            client = zenoh_config("client", [endpoint])
            with zenoh.open(client) as session:
                status = coord.serve(session, keys, keyring=keyring, zenoh_config=str(client))
        except NamespaceBusy:
            status = "refused to start"
            coord.abandon()
        finally:
            stopper.cancel()
        wall = time.perf_counter() - t0
        if status == "refused to start":
            return {"status": status, "wall": wall, "lies": 0, "kept": 0, "failed": 0, "counters": {},
                    "untrusted": set(), "impostor_taken": impostor.taken if impostor else 0}
        summary = coord.finish(status)
    finally:
        if hostile is not None:
            hostile.close()
        stop(procs)
        if impostor is not None:
            impostor.close()
        stop([router])
    got = _by_episode(faults.results(str(folder))[0])
    kept = sum(1 for k, (w, st) in got.items() if st == "ok" and k in expected and w != expected[k][0])
    failed = sum(1 for _, st in got.values() if st != "ok")
    return {"status": summary["status"], "wall": wall, "lies": hostile.lies if hostile else 0, "kept": kept,
            "failed": failed, "counters": summary["counters"], "untrusted": set(coord.untrusted),
            "largest": hostile.largest if hostile else 0, "impostor_taken": impostor.taken if impostor else 0,
            "episodes": len(got)}
