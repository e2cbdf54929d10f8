"""Plug-in problems: found through the ``approxik.problems`` entry points of any installed distribution, named
``<distribution>:<name>``; a worker without one says so (status ``unsupported``) and the coordinator stops."""
import json
import re
import sys

import numpy as np
import pytest
from conftest import ROOT

import approxik
import protocol
from approxik import problems
from approxik.problems import ProblemNotInstalled, definition, make_problem, problem_from_spec
from coordinator.core import Core, LeaseRequested, ReplyAck, ResultsArrived, Unsupported
from coordinator.scheduler import Scheduler
from protocol import STATUS_UNSUPPORTED, Lease, Result, ResultBatch, Task, decode, encode

EXAMPLE = f"{ROOT}/examples/reach-plugin"


def _install_metadata(tmp_path, dist, entry_points, version="0.1.0"):
    """A distribution's metadata on sys.path (what pip writes), without installing anything else."""
    info = tmp_path / f"{dist.replace('-', '_')}-{version}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: {version}\n")
    (info / "entry_points.txt").write_text("[approxik.problems]\n" + "".join(f"{k} = {v}\n"
                                                                            for k, v in entry_points.items()))


@pytest.fixture
def plugins(tmp_path, monkeypatch):
    """The example plug-in (and a broken one) as installed distributions; the registry as it would find them."""
    _install_metadata(tmp_path, "approxik-reach", {"reach": "approxik_reach.reach"})
    _install_metadata(tmp_path, "Broken_Plugin", {"boom": "no_such_module_here:DEFINITION",
                                                  "notaproblem": "json:dumps"})
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.syspath_prepend(EXAMPLE)
    found = problems._discover_plugins()
    monkeypatch.setattr(problems, "_PLUGINS", found)
    monkeypatch.setattr(problems, "_REGISTRY", dict(problems._REGISTRY))
    monkeypatch.setattr(problems, "PROBLEMS", tuple(problems._REGISTRY) + tuple(found))
    yield found
    for name in [m for m in sys.modules if m.startswith("approxik_reach")]:
        del sys.modules[name]


def test_plugins_are_found_by_distribution_and_entry_point_name(plugins):
    assert list(plugins) == ["approxik-reach:reach", "broken-plugin:boom", "broken-plugin:notaproblem"]
    assert "approxik_reach" not in sys.modules  # found, not imported
    d = definition("approxik-reach:reach")
    assert d.name == "approxik-reach:reach" and d.budget == 500
    for space in approxik.SPACES:
        p = make_problem("approxik-reach:reach", space)
        r = p.rollout(p.initial_weights)
        assert p.spec["problem"] == "approxik-reach:reach" and np.isfinite(r.reward)
        assert problem_from_spec(json.dumps(p.spec)).evaluate(p.initial_weights) == r.reward
        assert {item["name"] for item in p.scene()} == {"target", "board"}
    # a plug-in's task moves to another robot like a shipped one
    p = make_problem("approxik-reach:reach", "cartesian-exact", **problems.for_robot("approxik-reach:reach", "xarm6"))
    assert p.robot.n_joints == 6 and np.isfinite(p.evaluate(p.initial_weights))


def test_a_broken_or_missing_plugin_is_named(plugins):
    with pytest.raises(ProblemNotInstalled, match=r"'broken-plugin:boom' of distribution 'broken-plugin' does not "
                                                  r"load here \(ModuleNotFoundError"):
        definition("broken-plugin:boom")
    with pytest.raises(ProblemNotInstalled, match="names 'json:dumps', which is not a ProblemDefinition"):
        definition("broken-plugin:notaproblem")
    with pytest.raises(ProblemNotInstalled, match=r"Problem 'mypkg:reach' is not installed here: install the "
                                                  r"distribution 'mypkg'"):
        make_problem("mypkg:reach", "joint")
    with pytest.raises(ValueError, match="Unknown problem 'reach'; expected one of viapoint"):
        definition("reach")


def _lease_for_a_missing_plugin():
    spec = dict(make_problem("viapoint", "joint").spec, problem="mypkg:reach")
    tasks = [Task("job", "joint", 0, 0, i, 0, spec, "k", np.zeros(350)) for i in range(2)]
    return Lease(1, 30.0, tasks, protocol.new_token())


def test_a_worker_without_the_plugin_answers_unsupported():
    from worker.main import Worker

    message, bad = protocol.decode_lease_tolerant(encode(_lease_for_a_missing_plugin()))
    assert message.tasks == [] and len(bad) == 2
    assert all(exc.unsupported and "install the distribution 'mypkg'" in str(exc) for exc in bad)
    worker = Worker.__new__(Worker)  # only its result-building half
    worker.worker_id, worker._unsupported = "w0", set()
    results = [worker._error_result(exc) for exc in bad]
    assert [r.status for r in results] == [STATUS_UNSUPPORTED] * 2
    back = decode(encode(ResultBatch("w0", 1, results, protocol.new_token())))
    assert [r.status for r in back.results] == ["unsupported"] * 2 and "mypkg" in back.results[0].error
    # a spec that is wrong everywhere is an ordinary error
    spec = dict(make_problem("viapoint", "joint").spec, robot="ur5")
    _, bad = protocol.decode_lease_tolerant(encode(Lease(1, 30.0, [Task("job", "joint", 0, 0, 0, 0, spec, "k",
                                                                        np.zeros(350))], protocol.new_token())))
    assert not bad[0].unsupported


class _Job:
    id = "job"

    class config:
        failure_reward = -1e6

    def __init__(self):
        self.tasks = [protocol.Task("job", "joint", 0, 0, i, 0, {}, "k", [0.0]) for i in range(2)]
        self.runs = {}
        self.recorded = []

    done = False

    def pending_tasks(self):
        return list(self.tasks)

    def record(self, *args):
        self.recorded.append(args)

    def episodes_done(self):
        return 0


def test_the_core_stops_on_an_unsupported_result_of_the_lease_holder_only():
    job = _Job()
    core = Core(job, Scheduler(batch_size=2, max_attempts=1))
    (granted,) = core.handle(LeaseRequested("q", protocol.WorkRequest("w1", 2, 0.0)), 0.0)
    lease = granted.lease
    bad = [Result("job", "joint", 0, 0, t.index, 0, STATUS_UNSUPPORTED, 0.0, "not installed: 'mypkg'", "w1", 0.0)
           for t in lease.tasks]
    # without the lease's token: rejected, nothing stops
    out = core.handle(ResultsArrived("q1", ResultBatch("w1", lease.lease_id, bad, protocol.new_token())), 0.1)
    assert [type(i) for i in out] == [ReplyAck] and out[0].ack.rejected == 2
    out = core.handle(ResultsArrived("q2", ResultBatch("w1", lease.lease_id, bad, lease.token)), 0.2)
    assert [type(i).__name__ for i in out] == ["Unsupported", "Unsupported", "ReplyAck"]
    assert out[0] == Unsupported("w1", "not installed: 'mypkg'")
    # nothing was charged or recorded (with --max-attempts 1 an error result would have failed the task)
    assert job.recorded == [] and core.counters["failed"] == 0 and core.counters["unsupported"] == 2


# -- the example plug-in as users install it -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def plugin_env(tmp_path_factory, project_wheel):
    """A fresh virtual environment with the wheels of approxik and of the example plug-in."""
    from conftest import build_wheel, fresh_venv

    tmp = tmp_path_factory.mktemp("plugin")
    return fresh_venv(tmp, [project_wheel, build_wheel(EXAMPLE, tmp / "dist")])


@pytest.mark.slow
def test_the_example_plugin_runs_through_the_service_and_is_recorded(plugin_env):
    import subprocess

    from rerun.chunk import RrdReader

    out = plugin_env["cwd"] / "out"
    res = subprocess.run([str(plugin_env["bin"] / "approxik"), "run", "--problem", "approxik-reach:reach",
                          "--space", "joint", "--space", "cartesian-approx", "--runs", "2", "--episodes", "42",
                          "--workers", "2", "--no-progress", "--out", str(out)],
                         capture_output=True, text=True, env=plugin_env["env"], cwd=plugin_env["cwd"], timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["options"]["problem"] == "approxik-reach:reach" and summary["episodes"] == 2 * 2 * 42
    workers = {w for w in __import__("pyarrow.parquet").parquet.read_table(out / "episodes.parquet")
               .column("worker").to_pylist()}
    # the episodes were evaluated by the run's worker processes (both, or one that was done before the other
    # had started on a loaded machine), none in the coordinator's process
    assert workers and all(re.fullmatch(r"run-[0-9a-f]+-w[01]", w) for w in workers), workers
    entities = {ch.entity_path for ch in RrdReader(str(out / "recording.rrd")).stream().collect().stream()}
    for e in ("/scene/target", "/scene/board", "/scene/reached/joint", "/scene/reached/cartesian-approx",
              "/learning/joint/mean"):
        assert e in entities, e


@pytest.mark.slow
def test_a_worker_without_the_plugin_stops_the_coordinator_with_one_line(plugin_env, router, processes, tmp_path):
    import subprocess

    from conftest import start_worker

    start_worker(router, "plug", "w-bare", processes)  # this environment: no plug-in installed
    out = tmp_path / "out"
    res = subprocess.run([str(plugin_env["bin"] / "approxik-coordinator"), "--problem", "approxik-reach:reach",
                          "--space", "joint", "--runs", "1", "--episodes", "21", "--no-progress", "--no-recording",
                          "--connect", router, "--namespace", "plug", "--out", str(out)],
                         capture_output=True, text=True, env=plugin_env["env"], cwd=plugin_env["cwd"], timeout=600)
    assert res.returncode == 2, res.stderr[-3000:]
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith("approxik-coordinator: error: worker 'w-bare' cannot run this experiment's problem"), last
    assert "install the distribution 'approxik-reach'" in last and "is as it was" in last
    assert not out.exists() or not any(out.iterdir())  # nothing written: the same command works once installed
