"""The Python API (coordinator.Experiment, coordinator.Results): the same outputs, resume and determinism as the
command line."""
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import ROOT, _env, wait_for

from coordinator import Experiment, Results
from coordinator.folder import OutputFolderError


def _small(out, **kw):
    args = dict(spaces=["joint", "cartesian-exact"], runs=2, episodes=24, popsize=6, out=str(out))
    args.update(kw)
    return Experiment("obstacle", **args)


def test_run_returns_the_results_of_its_output_folder(tmp_path):
    results = _small(tmp_path / "o").run(workers=0, progress=False, record=False)
    assert results.status == "done" and results.out == str(tmp_path / "o")
    table = results.table()
    assert table.num_rows == 2 * 2 * 24 and set(table.column("space").to_pylist()) == {"joint", "cartesian-exact"}
    curves = results.curves
    assert set(curves) == {"joint", "cartesian-exact"} and curves["joint"].shape == (2, 24)
    assert np.all(np.diff(curves["joint"], axis=1) >= 0)  # best so far
    report = results.report()
    assert "| joint |" in report and "median episodes to" in report
    fig = results.plot(str(tmp_path / "curves.png"))
    assert len(fig.axes) == 1 and len(fig.axes[0].get_lines()) == 2
    assert (tmp_path / "curves.png").exists() and (tmp_path / "curves.svg").exists()
    best, rewards = results.best_weights, results.best_rewards
    assert set(best) == {("joint", 0), ("joint", 1), ("cartesian-exact", 0), ("cartesian-exact", 1)}
    assert best["joint", 0].shape == (350,) and best["cartesian-exact", 1].shape == (300,)
    for (space, run), (reward, episode) in rewards.items():
        assert reward == pytest.approx(curves[space][run, -1]) and 1 <= episode <= 24
    assert "obstacle" in repr(results)
    # the folder's results read back the same, without running anything
    again = Results(str(tmp_path / "o"))
    assert again.status == "done" and again.report() == report


def test_a_finished_experiment_is_resumed_not_repeated(tmp_path):
    first = _small(tmp_path / "o").run(workers=0, progress=False, record=False)
    second = _small(tmp_path / "o").run(workers=0, progress=False, record=False)  # resume="auto"
    assert second.table().column("reward").to_pylist() == first.table().column("reward").to_pylist()
    with pytest.raises(OutputFolderError):  # another experiment in the same folder
        _small(tmp_path / "o", runs=3).run(workers=0, progress=False, record=False, resume=False)


def test_robot_task_and_settings_reach_the_spec(tmp_path):
    exp = _small(tmp_path / "o", robot="xarm6", fit_task=True, settings={"penalty_vel": 0.0})
    cfg = exp.config()
    assert cfg.overrides["robot"] == "xarm6" and cfg.overrides["penalty_vel"] == 0.0
    assert cfg.overrides["obstacle_dist"] < 0.17  # moved to the xArm's reach
    results = exp.run(workers=0, progress=False, record=False)
    assert results.best_weights["joint", 0].shape == (300,)  # 6 joints x 50


@pytest.mark.parametrize("kw, match", [
    ({"problem": "nope"}, "Unknown problem 'nope'"),
    ({"problem": "viapoint", "robot": "ur5"}, "Unknown robot 'ur5'"),
    ({"problem": "viapoint", "spaces": ["polar"]}, "Unknown policy space 'polar'"),
    ({"problem": "viapoint", "runs": 0}, "runs"),
    ({"problem": "viapoint", "settings": {"viapoint": 1}}, r"Unknown viapoint setting\(s\) \['viapoint'\]"),
    ({"problem": "viapoint", "robot": "panda", "settings": {"robot": "xarm6"}}, "Expected the robot once"),
])
def test_bad_options_are_named_before_anything_is_written(tmp_path, kw, match):
    exp = Experiment(out=str(tmp_path / "o"), **kw)
    with pytest.raises(ValueError, match=match):
        exp.run(workers=0, progress=False)
    assert not (tmp_path / "o").exists()


def test_bad_run_arguments(tmp_path):
    with pytest.raises(ValueError, match="workers >= 0"):
        _small(tmp_path / "o").run(workers=-1)
    with pytest.raises(ValueError, match="resume True, False or 'auto'"):
        _small(tmp_path / "o").run(resume="yes")


_SCRIPT = """
import sys
from coordinator import Experiment
results = Experiment("viapoint", spaces=["joint", "cartesian-approx"], runs=2, episodes=420,
                     out=sys.argv[1]).run(workers=int(sys.argv[2]), progress=False)
print(results.status, flush=True)
"""


@pytest.mark.slow
def test_a_script_stopped_with_ctrl_c_continues_and_agrees_with_the_command_line(tmp_path):
    # what a notebook's stop button does: SIGINT while run() serves; the outputs so far are written, running the
    # same cell again continues, and the rewards are the command line's, bit for bit
    script = tmp_path / "exp.py"
    script.write_text(textwrap.dedent(_SCRIPT))
    out = tmp_path / "api"
    proc = subprocess.Popen([sys.executable, str(script), str(out), "2"], cwd=str(tmp_path), env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    journal = out / "checkpoint.journal"
    assert wait_for(lambda: journal.exists() and journal.stat().st_size > 2000, timeout=600), proc.stderr.read()
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr[-2000:]
    assert stdout.split() == ["interrupted"]
    partial = pq.read_table(out / "episodes.parquet").num_rows
    assert 0 < partial < 2 * 2 * 420
    res = subprocess.run([sys.executable, str(script), str(out), "1"], cwd=str(tmp_path), env=_env(),
                         capture_output=True, text=True, timeout=900)
    assert res.returncode == 0 and res.stdout.split() == ["done"], res.stderr[-2000:]
    cli = tmp_path / "cli"
    res = subprocess.run([sys.executable, "-m", "coordinator", "run", "--problem", "viapoint", "--space", "joint",
                          "--space", "cartesian-approx", "--runs", "2", "--episodes", "420", "--workers", "0",
                          "--no-progress", "--no-recording", "--out", str(cli)],
                         cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-2000:]

    def rewards(folder):
        t = pq.read_table(folder / "episodes.parquet").to_pydict()
        return sorted(zip(t["space"], t["run"], t["episode"], t["reward"]))

    assert rewards(out) == rewards(cli)
    assert os.path.exists(out / "recording.2.rrd")  # the resumed process continued the recording


def test_the_readme_quick_start_runs(tmp_path, monkeypatch):
    with open(os.path.join(ROOT, "README.md")) as f:
        readme = f.read()
    block = readme.split("From Python", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    assert len(block.strip().splitlines()) <= 10
    small = block.replace("runs=10, episodes=1000", "runs=2, episodes=21").replace("workers=2", "workers=0")
    assert small != block
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(small, "README.md", "exec"), scope)
    assert scope["results"].status == "done" and (tmp_path / "out" / "viapoint-panda" / "summary.json").exists()
