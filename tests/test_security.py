"""Hostile clients and operator mistakes against a real router, coordinator and workers (loopback only)."""
import signal
import threading

import numpy as np
import pytest
from conftest import client_session, start_worker, stopped, wait_for
from test_service import Served, rewards_in_process, table

import protocol
from coordinator.experiment import ExperimentConfig
from coordinator.server import NamespaceBusy, Server
from coordinator.service import Coordinator, OutputFolderError
from protocol import Keys

pytestmark = pytest.mark.slow


def test_forged_results_without_the_lease_token_are_rejected(tmp_path, router, processes):
    cfg = ExperimentConfig(problem="viapoint", spaces=["joint"], runs=2, episodes=84)
    expected = rewards_in_process(cfg, tmp_path / "local")
    served = Served(cfg, tmp_path / "dist", router, "sec1")
    keys = Keys("sec1")
    forged = [protocol.Result(served.coord.experiment.id, "joint", run, g, i, 1, status, 1e6, "forged", "evil", 0.0)
              for run in (0, 1) for g in range(4) for i in range(21) for status in ("ok", "error")]
    acks = []
    served.wait_serving(router)
    with client_session(router) as s:
        for lease_id in (1, 2, 3):  # guessing lease ids does not help without their tokens
            batch = protocol.ResultBatch("evil", lease_id, forged, protocol.new_token())
            for rep in s.get(keys.any_results, payload=protocol.encode(batch), timeout=10.0):
                if rep.ok is not None:
                    acks.append(protocol.decode(rep.ok.payload.to_bytes(), expect=protocol.Ack))
        start_worker(router, "sec1", "w0", processes)
        data = served.wait()
    # lease ids this coordinator never issued count as stale (another coordinator's), not as accepted
    assert acks and all(a.accepted == 0 for a in acks) and sum(a.rejected + a.duplicates for a in acks) > 0
    assert data["status"] == "done" and not data["failed_episodes"]
    assert data["counters"]["stale"] > 0
    assert table(tmp_path / "dist")["reward"] == expected["reward"]


def test_workers_ignore_a_fake_coordinator(tmp_path, router, processes):
    # an impostor announces itself too and answers every lease request and result batch on the real coordinator's
    # own keys (late, so that Zenoh's default consolidation would pick it); the worker follows the first coordinator
    # it saw and takes only its session's replies
    cfg = ExperimentConfig(problem="viapoint", spaces=["cartesian-exact"], runs=1, episodes=105)
    expected = rewards_in_process(cfg, tmp_path / "local")
    keys = Keys("sec2")
    served = Served(cfg, tmp_path / "dist", router, "sec2", batch_size=4)  # many lease requests per generation
    with client_session(router) as probe:
        assert wait_for(lambda: bool(Server.live_coordinators(probe, keys)), timeout=60)
    # the only worker stops itself after its first acknowledged batch, holding its next lease: the impostor appears
    # while the experiment cannot end, on any machine
    worker = start_worker(router, "sec2", "w0", processes, fault=["--freeze-after-acks", "1"])
    assert wait_for(lambda: stopped(worker), timeout=180)
    assert served.status is None and 0 < served.accepted < 105
    space = cfg.spaces[0]
    spec = served.coord.experiment.problems[space].spec
    poison = dict(spec, exact_max_iter=1000)
    answered = threading.Event()
    with client_session(router) as s:
        token = s.liveliness().declare_token(keys.coordinator_alive(s.zid()))

        def on_lease(q):
            task = protocol.Task(served.coord.experiment.id, space, 0, 0, 0, 1, poison, spec["problem"],
                                 np.full(len(served.coord.experiment.runs[(space, 0)].X[0]), 1e3))
            q.reply(q.key_expr, protocol.encode(protocol.Lease(1, 60.0, [task], protocol.new_token())))
            answered.set()

        def on_results(q):
            q.reply(q.key_expr, protocol.encode(protocol.Ack(0, 0, 0)))

        real = served.session.zid()
        ql = s.declare_queryable(keys.lease(real), on_lease)
        qr = s.declare_queryable(keys.results(real), on_results)
        try:
            worker.send_signal(signal.SIGCONT)
            assert wait_for(answered.is_set, timeout=120)  # the impostor did answer the worker's lease requests
            data = served.wait()
        finally:
            worker.send_signal(signal.SIGCONT)
            for e in (ql, qr, token):
                e.undeclare()
    assert data["status"] == "done" and not data["failed_episodes"]
    assert table(tmp_path / "dist")["reward"] == expected["reward"]
    assert processes[0].poll() is None


def test_second_coordinator_in_a_namespace_refuses_to_start(tmp_path, router):
    cfg = ExperimentConfig(problem="viapoint", spaces=["joint"], runs=1, episodes=42)
    first = Served(cfg, tmp_path / "a", router, "sec3")
    keys = Keys("sec3")
    with client_session(router) as probe:
        assert wait_for(lambda: bool(Server.live_coordinators(probe, keys)), timeout=60)
    second = Coordinator(cfg, str(tmp_path / "b"), progress=False)
    with client_session(router) as s, pytest.raises(NamespaceBusy, match="another coordinator"):
        second.serve(s, keys)
    second.release()
    # as the commands end it: exit 2, and the refused coordinator's folder is left as it was (here: not there)
    from coordinator import options
    from coordinator.main import build_parser

    third = Coordinator(cfg, str(tmp_path / "c"), progress=False, record=True)
    with client_session(router) as s:
        assert options.serve_and_finish(build_parser(), third, lambda: third.serve(s, keys)) == 2
    assert not (tmp_path / "c").exists()
    first.coord.stop_requested.set()
    first.wait()


def test_one_coordinator_per_output_folder(tmp_path):
    cfg = ExperimentConfig(problem="viapoint", spaces=["joint"], runs=1, episodes=21)
    first = Coordinator(cfg, str(tmp_path), progress=False)
    with pytest.raises(OutputFolderError, match="in use by another coordinator"):
        Coordinator(cfg, str(tmp_path), resume=True, progress=False)
    first.finish(first.run_in_process())
    # released at the end: a later process may resume (here: nothing left to do)
    again = Coordinator(cfg, str(tmp_path), resume=True, progress=False)
    assert again.finish(again.run_in_process())["status"] == "done"


def _liar(endpoint, keys, stop, served_tasks):
    """A worker that holds real leases (valid tokens) and returns made-up rewards."""
    with client_session(endpoint) as s:
        token = s.liveliness().declare_token(keys.worker_alive("liar"))
        while not stop.is_set():
            replies = list(s.get(keys.any_lease, payload=protocol.encode(protocol.WorkRequest("liar", 4, 0.001)),
                                 timeout=5.0))
            if not replies or replies[0].ok is None:
                continue
            msg = protocol.decode(replies[0].ok.payload.to_bytes())
            if not isinstance(msg, protocol.Lease):
                stop.wait(0.05)
                continue
            results = [protocol.Result(t.experiment, t.space, t.run, t.generation, t.index, t.attempt, "ok",
                                       -0.001, "", "liar", 0.001) for t in msg.tasks]
            served_tasks.extend(msg.tasks)
            batch = protocol.ResultBatch("liar", msg.lease_id, results, msg.token)
            list(s.get(keys.any_results, payload=protocol.encode(batch), timeout=5.0))
        token.undeclare()


def test_verification_catches_a_lying_worker(tmp_path, router, processes):
    cfg = ExperimentConfig(problem="viapoint", spaces=["joint"], runs=1, episodes=63)
    expected = rewards_in_process(cfg, tmp_path / "local")
    keys = Keys("sec5")
    served = Served(cfg, tmp_path / "dist", router, "sec5")
    served.coord.verify = 1.0  # every episode gets a second opinion
    served.wait_serving(router)
    stop, taken = threading.Event(), []
    liar = threading.Thread(target=_liar, args=(router, keys, stop, taken), daemon=True)
    liar.start()
    assert wait_for(lambda: len(taken) > 0, timeout=120)  # the liar got work (and lied about it)
    start_worker(router, "sec5", "honest", processes)
    try:
        data = served.wait()
    finally:
        stop.set()
        liar.join(30)
    assert data["status"] == "done"
    assert "liar" in served.coord.untrusted and "honest" not in served.coord.untrusted
    assert data["counters"]["mismatches"] >= 1 and data["counters"]["verified"] >= 1
    assert table(tmp_path / "dist")["reward"] == expected["reward"]
    assert "liar" not in set(table(tmp_path / "dist")["worker"])
