"""End to end: a real Zenoh router, one coordinator and (at most) two worker processes on loopback."""
import json
import os
import signal
import subprocess
import sys
import threading

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import ROOT, client_session, spawn, start_worker, stop, stopped, wait_for, wait_for_workers

import protocol
from coordinator.experiment import ExperimentConfig
from coordinator.scheduler import Scheduler
from coordinator.server import Server
from coordinator.service import Coordinator
from protocol import Keys

pytestmark = pytest.mark.slow  # every test starts a router, workers or a coordinator

FIXTURE = os.path.join(os.path.dirname(__file__), "fixtures", "reference_first_generation.json")


def rewards_in_process(cfg, out):
    coord = Coordinator(cfg, str(out), progress=False)
    coord.finish(coord.run_in_process())
    return table(out)


def table(out):
    return pq.read_table(os.path.join(str(out), "episodes.parquet")).to_pydict()


class Served:
    """A coordinator serving in a background thread."""

    def __init__(self, cfg, out, endpoint, namespace, engines=0, keyring=None, verify=0.0, **sched):
        self.coord = Coordinator(cfg, str(out), progress=False, engines=engines, verify=verify,
                                 scheduler=Scheduler(max_attempts=cfg.max_attempts, **sched))
        self.session = client_session(endpoint)
        self.keys = Keys(namespace)
        self.keyring = keyring
        self.status = None
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        self.status = self.coord.serve(self.session, self.keys, keyring=self.keyring)

    def wait_serving(self, endpoint, timeout=60):
        """Block until the coordinator's liveliness token is visible (its queryables are declared just before)."""
        with client_session(endpoint) as probe:
            assert wait_for(lambda: bool(Server.live_coordinators(probe, self.keys, self.keyring, timeout=1.0)),
                            timeout=timeout)

    def wait(self, timeout=240):
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "the experiment did not finish"
        self.session.close()
        return self.coord.finish(self.status)

    @property
    def accepted(self):
        return self.coord.counters["accepted"]

    def workers_with_results(self):
        """Workers whose results are in the experiment's completed generations or the current ones."""
        exp = self.coord.experiment
        infos = [i for rec in list(exp.generation_records) for i in rec["info"]]
        infos += [i for st in list(exp.runs.values()) for i in (st.records or [])]
        return {i["worker"] for i in infos if isinstance(i, dict)}


def test_two_workers_equal_in_process_and_the_reference(tmp_path, router, processes):
    cfg = ExperimentConfig(problem="viapoint", spaces=["joint", "cartesian-exact"], runs=2, episodes=42)
    expected = rewards_in_process(cfg, tmp_path / "local")
    for i in range(2):
        start_worker(router, "t1", f"w{i}", processes)
    wait_for_workers(router, "t1", ["w0", "w1"])  # both are there before the first lease
    served = Served(cfg, tmp_path / "dist", router, "t1", batch_size=2)  # 84 leases: both get work
    data = served.wait()
    assert data["status"] == "done"
    got = table(tmp_path / "dist")
    assert got["reward"] == expected["reward"]  # bit for bit
    assert set(got["worker"]) == {"w0", "w1"}
    # the reference's first generation, through the whole service
    ref = json.load(open(FIXTURE))["cases"]["viapoint/joint"]["rewards"]
    first = [r for r, s, run, g in zip(got["reward"], got["space"], got["run"], got["generation"])
             if s == "joint" and run == 0 and g == 0]
    np.testing.assert_allclose(first, ref, rtol=1e-4)
    stop(processes)
    assert all(p.returncode == 0 for p in processes)  # SIGTERM: clean exit


def test_killed_worker_frozen_worker_and_late_joiner(tmp_path, router, processes):
    # each fault happens where the worker code says: after its first acknowledged batch w0 dies and after its second
    # w1 freezes, both while evaluating a task of a lease they hold, so both leases are lost on any machine
    cfg = ExperimentConfig(problem="viapoint", spaces=["cartesian-exact"], runs=3, episodes=105)
    expected = rewards_in_process(cfg, tmp_path / "local")
    w0 = start_worker(router, "t2", "w0", processes, fault=["--die-after-acks", "1"])
    w1 = start_worker(router, "t2", "w1", processes, fault=["--freeze-after-acks", "2"])
    wait_for_workers(router, "t2", ["w0", "w1"])
    # the strategies in 2 engine processes: the faults and the sharding change nothing
    served = Served(cfg, tmp_path / "dist", router, "t2", engines=2, lease_timeout=1.5, batch_size=4)
    assert w0.wait(180) == -signal.SIGKILL  # died holding a lease: re-queued through liveliness
    assert wait_for(lambda: stopped(w1), timeout=180)  # frozen holding a lease: it expires after 1.5 s
    assert wait_for(lambda: served.coord.counters["lost_leases"] >= 2, timeout=120)
    frozen_at = served.accepted
    start_worker(router, "t2", "late", processes)  # joins mid-run: the only one left
    data = served.wait()
    w1.send_signal(signal.SIGCONT)
    assert data["status"] == "done"
    got = table(tmp_path / "dist")
    assert got["reward"] == expected["reward"]
    assert {"w0", "w1", "late"} <= set(got["worker"])
    assert served.coord.counters["lost_leases"] >= 2
    assert served.accepted == 3 * 105 and frozen_at < served.accepted


def test_a_stopped_worker_leaves_without_failing_an_episode(tmp_path, router, processes):
    # SIGTERM: the worker finishes what it holds and delivers it; with one attempt per episode nothing fails
    cfg = ExperimentConfig(problem="viapoint", spaces=["cartesian-exact"], runs=3, episodes=105, max_attempts=1)
    expected = rewards_in_process(cfg, tmp_path / "local")
    leaving = start_worker(router, "t-leave", "w0", processes)
    start_worker(router, "t-leave", "w1", processes)
    served = Served(cfg, tmp_path / "dist", router, "t-leave", batch_size=4)
    assert wait_for(lambda: {"w0", "w1"} <= served.workers_with_results(), timeout=180)
    leaving.send_signal(signal.SIGTERM)
    assert leaving.wait(120) == 0
    data = served.wait()
    assert data["status"] == "done" and not data["failed_episodes"]
    assert table(tmp_path / "dist")["reward"] == expected["reward"]


def test_one_worker_serves_the_experiments_of_several_namespaces(tmp_path, router, processes):
    # a study: two experiments, one coordinator each in its own namespace, one worker serving both
    cfg_a = ExperimentConfig(problem="viapoint", spaces=["joint"], runs=2, episodes=42)
    cfg_b = ExperimentConfig(problem="obstacle", spaces=["joint"], runs=2, episodes=42)
    expected_a = rewards_in_process(cfg_a, tmp_path / "local-a")
    expected_b = rewards_in_process(cfg_b, tmp_path / "local-b")
    worker = start_worker(router, "study-a,study-b", "w0", processes)
    served_a = Served(cfg_a, tmp_path / "a", router, "study-a")
    served_b = Served(cfg_b, tmp_path / "b", router, "study-b")
    assert served_a.wait()["status"] == "done" and served_b.wait()["status"] == "done"
    got_a, got_b = table(tmp_path / "a"), table(tmp_path / "b")
    assert got_a["reward"] == expected_a["reward"] and got_b["reward"] == expected_b["reward"]
    assert set(got_a["worker"]) == set(got_b["worker"]) == {"w0"}
    worker.send_signal(signal.SIGTERM)
    assert worker.wait(60) == 0


def test_malformed_messages_do_not_crash_anything(tmp_path, router, processes):
    cfg = ExperimentConfig(problem="viapoint", spaces=["joint"], runs=2, episodes=63)
    expected = rewards_in_process(cfg, tmp_path / "local")
    start_worker(router, "t3", "w0", processes)
    served = Served(cfg, tmp_path / "dist", router, "t3")
    served.wait_serving(router)
    keys = Keys("t3")
    junk = [b"", b"\xc1\xc1", protocol.encode(protocol.Wait(1.0)),
            protocol.encode(protocol.WorkRequest("intruder", 1, 0.0))[:-3]]
    # a well-formed result batch for an episode that does not exist, and one from another experiment
    bogus = protocol.Result(served.coord.experiment.id, "joint", 7, 0, 0, 1, "ok", 1.0, "", "intruder", 0.0)
    stale = protocol.Result("another-experiment", "joint", 0, 0, 0, 1, "ok", 1e9, "", "intruder", 0.0)
    with client_session(router) as s:
        errors = 0
        for key in (keys.any_lease, keys.any_results):
            for payload in junk:
                for rep in s.get(key, payload=payload, timeout=5.0):
                    errors += rep.err is not None
        for res in (bogus, stale):
            batch = protocol.ResultBatch("intruder", 1, [res], protocol.new_token())
            for rep in s.get(keys.any_results, payload=protocol.encode(batch), timeout=5.0):
                ack = protocol.decode(rep.ok.payload.to_bytes(), expect=protocol.Ack)
                assert ack.accepted == 0
        s.put(keys.lease("nobody"), b"\x00garbage")  # a put on a queryable's key is simply ignored
    assert errors == 2 * len(junk)
    data = served.wait()
    assert data["status"] == "done"
    assert table(tmp_path / "dist")["reward"] == expected["reward"]
    assert served.coord.counters["malformed"] >= 2 * len(junk)
    assert processes[0].poll() is None  # the worker kept serving


def test_worker_answers_invalid_tasks_with_errors_and_keeps_serving(router, processes):
    import approxik

    keys = Keys("t4")
    spec = approxik.make_problem("viapoint", "joint").spec
    good = protocol.Task("e", "joint", 0, 0, 0, 0, spec, "s", np.zeros(350))
    short = protocol.Task("e", "joint", 0, 0, 1, 0, spec, "s", np.zeros(349))
    unknown = protocol.Task("e", "joint", 0, 0, 2, 0, dict(spec, problem="juggling"), "u", np.zeros(350))
    leases = [protocol.Lease(1, 30.0, [good, short, unknown], protocol.new_token()),
              protocol.Lease(2, 30.0, [good], protocol.new_token())]
    batches = []
    with client_session(router) as s:
        # this test plays the coordinator: workers follow the session that announces itself as one
        announce = s.liveliness().declare_token(keys.coordinator_alive(s.zid()))
        def on_lease(q):
            msg = leases.pop(0) if leases else protocol.Wait(0.2)
            q.reply(q.key_expr, protocol.encode(msg))

        def on_results(q):
            batches.append(protocol.decode(q.payload.to_bytes(), expect=protocol.ResultBatch))
            q.reply(q.key_expr, protocol.encode(protocol.Ack(1, 0)))

        ql = s.declare_queryable(keys.lease(s.zid()), on_lease)
        qr = s.declare_queryable(keys.results(s.zid()), on_results)
        try:
            start_worker(router, "t4", "w0", processes)
            assert wait_for(lambda: len(batches) >= 2, timeout=60)
        finally:
            ql.undeclare()
            qr.undeclare()
            announce.undeclare()
    first = {r.index: r for r in batches[0].results}
    assert first[0].status == "ok" and np.isfinite(first[0].reward)
    assert first[1].status == "error" and "does not match the problem" in first[1].error
    assert first[2].status == "error" and "Unknown problem" in first[2].error
    assert batches[1].results[0].status == "ok" and batches[1].results[0].reward == first[0].reward


def test_resume_after_killing_the_coordinator(tmp_path, router, processes):
    # the only worker is stopped before the coordinator is killed (or stopped), so work is left whatever the speed
    args = ["--problem", "obstacle", "--space", "joint", "--space", "cartesian-approx", "--runs", "2",
            "--episodes", "315", "--no-progress"]
    cfg = ExperimentConfig(problem="obstacle", spaces=["joint", "cartesian-approx"], runs=2, episodes=315)
    expected = rewards_in_process(cfg, tmp_path / "local")
    worker = start_worker(router, "t5", "w0", processes)
    out = str(tmp_path / "dist")
    cmd = ["-m", "coordinator", "coordinator", "--connect", router, "--namespace", "t5", "--out", out, *args]
    coord = spawn(cmd + ["--engines", "2"])  # killed with 2 engine processes, resumed with none
    processes.append(coord)
    journal = os.path.join(out, "checkpoint.journal")
    from coordinator.journal import read_journal

    assert wait_for(lambda: os.path.exists(journal) and len(read_journal(journal)[0]) >= 6, timeout=120)
    worker.send_signal(signal.SIGSTOP)  # the coordinator cannot finish now, however fast the machine
    coord.send_signal(signal.SIGKILL)
    coord.wait()
    worker.send_signal(signal.SIGCONT)
    assert len(read_journal(journal)[0]) < 60 and not os.path.exists(os.path.join(out, "summary.json"))
    resumed = spawn(cmd + ["--resume", "--engines", "0"])
    processes.append(resumed)
    assert resumed.wait(240) == 0
    assert table(out)["reward"] == expected["reward"]
    # SIGTERM stops cleanly with a checkpoint and exit code 130; --resume finishes the job
    out2 = str(tmp_path / "dist2")
    cmd2 = ["-m", "coordinator", "coordinator", "--connect", router, "--namespace", "t5", "--out", out2, *args]
    c2 = spawn(cmd2)
    processes.append(c2)
    journal2 = os.path.join(out2, "checkpoint.journal")
    assert wait_for(lambda: os.path.exists(journal2) and len(read_journal(journal2)[0]) >= 3, timeout=120)
    worker.send_signal(signal.SIGSTOP)
    c2.send_signal(signal.SIGTERM)
    assert c2.wait(60) == 130
    worker.send_signal(signal.SIGCONT)
    summary = json.load(open(os.path.join(out2, "summary.json")))
    assert summary["status"] == "interrupted"
    c3 = spawn(cmd2 + ["--resume"])
    processes.append(c3)
    assert c3.wait(240) == 0
    assert table(out2)["reward"] == expected["reward"]


def test_embedded_run_command(tmp_path):
    out = str(tmp_path / "o")
    proc = subprocess.run([sys.executable, "-m", "coordinator", "run", "--problem", "pendulum", "--runs", "1",
                           "--episodes", "42", "--workers", "2", "--no-progress", "--out", out], cwd=ROOT,
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    assert "done: 126 episodes" in proc.stdout
    t = table(out)
    assert len(t["reward"]) == 126 and len(set(t["worker"])) >= 1
    summary = json.load(open(os.path.join(out, "summary.json")))
    assert summary["status"] == "done" and set(summary["spaces"]) == {"joint", "cartesian-approx",
                                                                        "cartesian-exact"}


def test_a_router_mesh_serves_workers_of_another_router(tmp_path, processes):
    # two routers (as on two machines): the coordinator on the first, the workers on the second
    from coordinator.launcher import free_port, start_router

    first, second = free_port(), free_port()
    a = start_router(first)
    processes.append(a)
    b = start_router(second, peers=[f"tcp/127.0.0.1:{first}"])
    processes.append(b)
    cfg = ExperimentConfig(problem="viapoint", spaces=["joint"], runs=2, episodes=42)
    expected = rewards_in_process(cfg, tmp_path / "local")
    for i in range(2):
        start_worker(f"tcp/127.0.0.1:{second}", "mesh", f"w{i}", processes)
    served = Served(cfg, tmp_path / "dist", f"tcp/127.0.0.1:{first}", "mesh")
    data = served.wait()
    assert data["status"] == "done"
    got = table(tmp_path / "dist")
    assert got["reward"] == expected["reward"] and set(got["worker"]) <= {"w0", "w1"}
