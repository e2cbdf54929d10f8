"""A coordinator serving one namespace from several processes (coordinator.shards): the same results for any number
of serve processes, resumed with any number, workers that follow all its sessions.
"""
import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT, client_session, spawn, start_worker, wait_for
from test_service import rewards_in_process, table

from coordinator.experiment import ExperimentConfig, ExperimentJob
from coordinator.journal import read_journal
from coordinator.server import Server
from coordinator.service import Coordinator
from coordinator.shards import partition
from protocol import Keys

ARGS = ["--problem", "viapoint", "--space", "joint", "--space", "cartesian-approx", "--runs", "3", "--episodes", "210",
        "--no-progress"]
SLOW = ["--slow-after", "0", "--slow-s", "0.005"]  # (tests/fault_worker.py: the same rewards, later)
CONFIG = ExperimentConfig(problem="viapoint", spaces=["joint", "cartesian-approx"], runs=3, episodes=210)


def test_partition_gives_every_run_to_one_process_and_balances_the_spaces():
    keys = [(s, r) for s in ("joint", "cartesian-approx") for r in range(3)]
    shares = partition(keys, 2)
    assert shares == [[("joint", 0), ("joint", 2), ("cartesian-approx", 1)],
                      [("joint", 1), ("cartesian-approx", 0), ("cartesian-approx", 2)]]
    assert partition(keys[:1], 4) == [[("joint", 0)]]  # never a process without runs
    assert sorted(k for share in partition(keys, 5) for k in share) == sorted(keys)


def test_a_job_of_some_runs_and_bad_options(tmp_path):
    job = ExperimentJob(CONFIG, runs=[("joint", 1), ["cartesian-approx", 2]])
    assert list(job.runs) == [("joint", 1), ("cartesian-approx", 2)]
    assert {t.run for t in job.pending_tasks()} == {1, 2}
    job.close()
    with pytest.raises(ValueError, match=r"\('joint', 7\)"):
        ExperimentJob(CONFIG, runs=[("joint", 7)])
    for kw, match in (({"serve_processes": 0}, "serve_processes >= 1"),
                      ({"serve_processes": 2, "engines": 2}, "no engines")):
        with pytest.raises(ValueError, match=match):
            Coordinator(CONFIG, str(tmp_path / "o"), progress=False, **kw)
    assert not os.path.exists(tmp_path / "o")
    for extra, match in ((["--serve-processes", "2", "--engines", "1"], "no --engines"),
                         (["--serve-processes", "0"], "--serve-processes in")):
        proc = subprocess.run([sys.executable, "-m", "coordinator", "coordinator", "--out", str(tmp_path / "c"),
                               *ARGS, *extra], cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and match in proc.stderr, proc.stderr
    assert not os.path.exists(tmp_path / "c")
    proc = subprocess.run([sys.executable, "-m", "coordinator", "run", "--workers", "0", "--serve-processes", "2",
                           "--out", str(tmp_path / "r"), *ARGS], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--workers > 0" in proc.stderr, proc.stderr
    assert not os.path.exists(tmp_path / "r")


@pytest.mark.slow
def test_two_serve_processes_equal_one_and_resume_with_any_number(tmp_path, router, processes):
    expected = rewards_in_process(CONFIG, tmp_path / "local")
    # w1 dies holding a lease after its first acknowledged batch (whichever serve process granted it); 5 ms more
    # per episode leave the experiment running for seconds after the first generations on any machine
    workers = [start_worker(router, "sp", "w0", processes, fault=SLOW),
               start_worker(router, "sp", "w1", processes, fault=["--die-after-acks", "1", *SLOW])]
    out = str(tmp_path / "dist")
    cmd = ["-m", "coordinator", "coordinator", "--connect", router, "--namespace", "sp", "--out", out, *ARGS]
    coord = spawn(cmd + ["--serve-processes", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    processes.append(coord)
    keys = Keys("sp")
    with client_session(router) as probe:
        def sessions():
            return {Keys.coordinator_of(r.ok.key_expr) for r in probe.liveliness().get(keys.coordinators_alive,
                                                                                      timeout=2.0)
                    if r.ok is not None}

        # two sessions of one coordinator group, which a second coordinator sees as one busy namespace
        assert wait_for(lambda: len(sessions()) == 2, timeout=180)
        assert len({g for g, _ in sessions()}) == 1
        assert Server.live_coordinators(probe, keys, timeout=2.0)
    journal = os.path.join(out, "checkpoint.journal")
    assert wait_for(lambda: len(read_journal(journal)[0]) >= 8, timeout=180)
    for w in workers:  # work is left however fast the machine: the stop interrupts the experiment
        w.send_signal(signal.SIGSTOP)
    coord.send_signal(signal.SIGTERM)
    _, err = coord.communicate(timeout=120)
    assert coord.returncode == 130, err
    for w in workers:
        w.send_signal(signal.SIGCONT)
    records = [r for r in read_journal(journal)[0][1:] if "process" not in r]
    summary = json.load(open(os.path.join(out, "summary.json")))
    assert summary["status"] == "interrupted" and summary["episodes"] == sum(len(r["rewards"]) for r in records)
    assert summary["counters"]["accepted"] >= summary["episodes"]  # the serve processes' counters, summed
    assert len(records) < 60  # (60 generations in all)
    # resumed by one serve process: the same rewards as in this process
    resumed = spawn(cmd + ["--resume", "--serve-processes", "1", "--engines", "0"])
    processes.append(resumed)
    assert resumed.wait(300) == 0
    got = table(out)
    assert got["reward"] == expected["reward"] and set(got["worker"]) <= {"w0", "w1"}
    # and one started by one process, stopped, resumed by three (more than the runs of a space)
    out2 = str(tmp_path / "dist2")
    cmd2 = ["-m", "coordinator", "coordinator", "--connect", router, "--namespace", "sp", "--out", out2, *ARGS]
    first = spawn(cmd2 + ["--engines", "0"])
    processes.append(first)
    journal2 = os.path.join(out2, "checkpoint.journal")
    assert wait_for(lambda: os.path.exists(journal2) and len(read_journal(journal2)[0]) >= 4, timeout=180)
    for w in workers:
        w.send_signal(signal.SIGSTOP)
    first.send_signal(signal.SIGTERM)
    assert first.wait(120) == 130
    for w in workers:
        w.send_signal(signal.SIGCONT)
    again = spawn(cmd2 + ["--resume", "--serve-processes", "3"])
    processes.append(again)
    assert again.wait(300) == 0
    assert table(out2)["reward"] == expected["reward"]
    assert json.load(open(os.path.join(out2, "summary.json")))["status"] == "done"


def _serve_children(pid):
    """PIDs of the serve processes of the coordinator process ``pid`` (its spawn children, not the resource
    tracker)."""
    found = []
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/children") as f:
            for child in f.read().split():
                with open(f"/proc/{child}/cmdline", "rb") as c:
                    if b"multiprocessing.spawn" in c.read():
                        found.append(int(child))
    return found


@pytest.mark.slow
def test_a_serve_process_that_dies_ends_the_run_for_a_resume(tmp_path, router, processes):
    expected = rewards_in_process(CONFIG, tmp_path / "local")
    workers = [start_worker(router, "sp2", f"w{i}", processes, fault=SLOW) for i in range(2)]
    out = str(tmp_path / "dist")
    cmd = ["-m", "coordinator", "coordinator", "--connect", router, "--namespace", "sp2", "--out", out, *ARGS]
    coord = spawn(cmd + ["--serve-processes", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    processes.append(coord)
    journal = os.path.join(out, "checkpoint.journal")
    assert wait_for(lambda: os.path.exists(journal) and len(read_journal(journal)[0]) >= 4, timeout=180)
    for w in workers:
        w.send_signal(signal.SIGSTOP)
    children = _serve_children(coord.pid)
    assert len(children) == 2
    os.kill(children[0], signal.SIGKILL)
    _, err = coord.communicate(timeout=120)
    for w in workers:
        w.send_signal(signal.SIGCONT)
    assert coord.returncode == 1 and "serve process" in err and "--resume" in err, err
    assert wait_for(lambda: not any(os.path.exists(f"/proc/{c}") for c in children), timeout=60)  # none left over
    resumed = spawn(cmd + ["--resume", "--serve-processes", "2"])
    processes.append(resumed)
    assert resumed.wait(300) == 0
    assert table(out)["reward"] == expected["reward"]


@pytest.mark.slow
def test_the_python_api_runs_with_serve_processes(tmp_path):
    from coordinator import Experiment

    def small(out):
        return Experiment("obstacle", spaces=["joint", "cartesian-exact"], runs=2, episodes=24, popsize=6, out=str(out))

    here = small(tmp_path / "here").run(workers=0, progress=False, record=True)
    served = small(tmp_path / "served").run(workers=2, serve_processes=2, progress=False, record=True)
    assert served.status == "done"
    assert served.table().column("reward").to_pylist() == here.table().column("reward").to_pylist()
    assert served.best_rewards == here.best_rewards  # the leader booked every run's best as its process found it
    assert all(np.array_equal(served.best_weights[k], here.best_weights[k]) for k in here.best_weights)
    # the leader's recording: the same learning curves, and each space's best path as its worker evaluated it
    mine, theirs = _recorded(tmp_path / "here"), _recorded(tmp_path / "served")
    assert set(mine) == set(theirs) and any(k.startswith("/scene/paths/") for k in mine)
    for entity, values in mine.items():
        assert theirs[entity] == values, entity
    with pytest.raises(ValueError, match="workers > 0"):
        small(tmp_path / "x").run(workers=0, serve_processes=2)


def _recorded(out):
    """{entity: what it shows at the end} of a recording: each run's learning curve {episode: best so far}, each
    space's last best path (its points)."""
    from rerun.chunk import RrdReader

    shown = {}
    for chunk in RrdReader(str(out / "recording.rrd")).stream().collect().stream():
        path, batch = chunk.entity_path, chunk.to_record_batch()
        names = batch.schema.names
        if path.startswith("/learning/") and "/runs/" in path and "episode" in names:
            values = next(n for n in names if n.endswith("Scalars:scalars"))
            curve = shown.setdefault(path, {})
            for t, v in zip(batch.column("episode").to_pylist(), batch.column(values).to_pylist()):
                curve[t] = v[0]
        elif path.startswith("/scene/paths/"):
            shown[path] = batch.column("LineStrips3D:strips").to_pylist()[-1]
    return shown


def test_the_leader_tells_the_other_serve_processes_whom_one_stopped_trusting():
    from types import SimpleNamespace

    from coordinator.shards import ServeProcesses

    class Down:
        def __init__(self):
            self.sent = []

        def send(self, message):
            self.sent.append(message)

    coord = SimpleNamespace(engine=SimpleNamespace(core=SimpleNamespace(live_workers=set(), untrusted=set())))
    leader = ServeProcesses(coord, 3)
    downs = leader._links = {i: Down() for i in range(3)}
    report = {"counters": {"accepted": 5}, "workers": ["w0", "liar"], "untrusted": ["liar"], "cpu_s": 1.0}
    leader._report(0, report)
    leader._report(1, dict(report, workers=["w1"]))  # caught there too: nobody is told twice
    assert downs[0].sent == [] and downs[1].sent == downs[2].sent == [("distrust", ["liar"])]
    assert coord.engine.core.live_workers == {"w0", "w1", "liar"} and leader.counters() == {"accepted": 10}
    assert coord.engine.core.untrusted == {"liar"}  # (for the summary and the progress bar)
