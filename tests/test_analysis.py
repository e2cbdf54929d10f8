"""Recordings, reports, reward surfaces and IK comparisons on tiny experiments."""
import glob
import json
import os
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import ROOT

from coordinator.experiment import ExperimentConfig
from coordinator.outputs import sem
from coordinator.service import Coordinator


def _chunks(path):
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    entities = {}
    for chunk in reader.stream().collect().stream():
        entities.setdefault(chunk.entity_path, []).append(chunk)
    return reader, entities


def _scalar_series(chunks, timeline):
    """{time: value} of a scalar entity on ``timeline``."""
    out = {}
    for ch in chunks:
        rb = ch.to_record_batch()
        names = rb.schema.names
        if timeline not in names:
            continue
        col = [n for n in names if n.endswith("Scalars:scalars")]
        if not col:
            continue
        for t, v in zip(rb.column(timeline).to_pylist(), rb.column(col[0]).to_pylist()):
            out[t] = v[0]
    return out


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp")
    cfg = ExperimentConfig(problem="obstacle", spaces=["joint", "cartesian-approx"], runs=3, episodes=42)
    coord = Coordinator(cfg, str(out), progress=False, record=True)
    coord.finish(coord.run_in_process())
    return out, cfg


def test_recording_holds_curves_scene_and_robot(experiment):
    out, cfg = experiment
    reader, ents = _chunks(str(out / "recording.rrd"))
    assert len(reader.blueprints()) == 1  # opens with the default layout
    t = pq.read_table(str(out / "episodes.parquet")).to_pydict()
    for space in cfg.spaces:
        mean = _scalar_series(ents[f"/learning/{space}/mean"], "episode")
        upper = _scalar_series(ents[f"/learning/{space}/upper"], "episode")
        assert sorted(mean) == list(range(1, 43))
        best42 = [b for s, e, b in zip(t["space"], t["episode"], t["best_so_far"]) if s == space and e == 42]
        assert mean[42] == pytest.approx(np.mean(best42), rel=1e-12)
        assert upper[42] - mean[42] == pytest.approx(sem(best42), rel=1e-9)
        for run in range(cfg.runs):
            curve = _scalar_series(ents[f"/learning/{space}/runs/{run}"], "episode")
            expected = [b for s, r, e, b in zip(t["space"], t["run"], t["episode"], t["best_so_far"])
                        if s == space and r == run]
            assert [curve[e] for e in range(1, 43)] == expected
        assert f"/scene/paths/{space}" in ents
        steps = {ch.entity_path: ch.timeline_names for ch in ents[f"/robot-{space}/joint_transforms"]}
        assert all("step" in names for names in steps.values())
        assert any(p.startswith(f"/robot-{space}/") and "visual_geometries" in p for p in ents)
    assert "/scene/obstacles" in ents and "/scene/start" in ents and "/scene/goal" in ents
    assert "/service/episodes_per_second" in ents and "/service/live_workers" in ents


@pytest.mark.slow
def test_report_figure_and_table_match_the_episodes(experiment, tmp_path):
    out, cfg = experiment
    fig = str(tmp_path / "fig.png")
    proc = subprocess.run([sys.executable, "-m", "coordinator", "report", str(out), "--out", fig, "--threshold",
                           "-150"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    for path in (fig, str(tmp_path / "fig.svg")):
        assert os.path.getsize(path) > 1000
    assert "| space | episode 42 |" in open(out / "report.md").read()
    with open(fig, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    t = pq.read_table(str(out / "episodes.parquet")).to_pydict()
    md = open(out / "report.md").read()
    for space in cfg.spaces:
        best = np.array([[b for s, r, e, b in zip(t["space"], t["run"], t["episode"], t["best_so_far"])
                          if s == space and r == run] for run in range(cfg.runs)])
        v = best[:, 41]
        assert f"{np.mean(v):.4g} +- {sem(v):.2g}" in md
        reach = [np.nonzero(c >= -150)[0] for c in best]
        med = np.median([x[0] + 1 if len(x) else np.inf for x in reach])
        row = next(line for line in md.splitlines() if line.startswith(f"| {space} |"))
        assert row.rstrip(" |").endswith(f"{med:.0f}" if np.isfinite(med) else "> 42")
    bad = subprocess.run([sys.executable, "-m", "coordinator", "report", str(tmp_path / "nothing")], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "episodes.parquet" in bad.stderr


@pytest.mark.slow
def test_surface_through_the_service(tmp_path):
    out = str(tmp_path / "s")
    cmd = [sys.executable, "-m", "coordinator", "surface", "--problem", "viapoint", "--space", "joint", "--space",
           "cartesian-exact", "--episodes", "21", "--workers", "1", "--no-progress", "--out", out]
    proc = subprocess.run(cmd + ["--offsets", "-3000:3000:7"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert os.path.getsize(os.path.join(out, "surface.png")) > 1000
    data = np.load(os.path.join(out, "surface.npz"))
    np.testing.assert_allclose(data["offsets"], np.linspace(-3000, 3000, 7))
    import approxik

    best = np.load(os.path.join(out, "learn", "best.npz"))
    for space in ("joint", "cartesian-exact"):
        base = best[f"{space}/0/weights"]
        assert data[space][3] == best[f"{space}/0/reward"]  # offset 0 is the best policy itself
        w = base.copy()
        w[50] += 3000
        assert data[space][6] == approxik.make_problem("viapoint", space).evaluate(w)
    (sweep_dir,) = glob.glob(os.path.join(out, "sweep-w50-*"))
    import re

    assert re.fullmatch(r"sweep-w50-[0-9a-f]{8}", os.path.basename(sweep_dir)), sweep_dir  # 8 hex digits of its id
    sweep = pq.read_table(os.path.join(sweep_dir, "episodes.parquet")).to_pydict()
    assert set(sweep["worker"]) == {next(iter(set(sweep["worker"])))} and sweep["worker"][0] != "in-process"
    _, ents = _chunks(os.path.join(out, "surface.rrd"))
    assert "/surface/reward/joint" in ents and "/surface/offset" in ents
    # the same folder again with another weight: the learning phase is reused, the new sweep has its own folder
    again = subprocess.run(cmd + ["--weight-index", "7", "--offsets", "-100:100:3"], cwd=ROOT, capture_output=True,
                           text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert len(glob.glob(os.path.join(out, "sweep-w*"))) == 2
    data = np.load(os.path.join(out, "surface.npz"))
    assert data["joint"][1] == best["joint/0/reward"]
    # a bad weight index is refused before anything is learned
    bad = subprocess.run(cmd[:-2] + ["--out", str(tmp_path / "bad"), "--weight-index", "300"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--weight-index" in bad.stderr and not os.path.exists(tmp_path / "bad" / "learn")


@pytest.mark.slow
def test_compare_ik_shows_why_the_approximate_ik_helps(tmp_path):
    from approxik.ik_comparison import compare_ik
    from approxik.trajectories import trajectory

    for name in ("line", "viapoint", "spiral"):
        poses = trajectory(name)
        results = compare_ik(poses)
        a, e = results["approximate IK"], results["exact IK"]
        assert a["joints"].shape == (len(poses), 7)
        assert a["position_error"].mean() < e["position_error"].mean()  # closer where targets are out of reach
    fig = str(tmp_path / "c.png")
    proc = subprocess.run([sys.executable, "-m", "coordinator", "compare-ik", "--trajectory", "viapoint", "--out",
                           fig], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert os.path.getsize(fig) > 1000 and "approximate IK" in proc.stdout
    with pytest.raises(ValueError, match="Unknown trajectory"):
        trajectory("circle")


@pytest.mark.slow
def test_viewer_url_streams_live(tmp_path):
    """``--viewer-url``: the coordinator streams to a running viewer (here a headless collector on loopback)."""
    import shutil
    import signal

    from conftest import free_port, wait_for

    rerun_cli = shutil.which("rerun") or os.path.join(os.path.dirname(sys.executable), "rerun")
    port = free_port()
    collected = str(tmp_path / "live.rrd")
    collector = subprocess.Popen([rerun_cli, "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port), "--save",
                                  collected], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                 start_new_session=True)
    try:
        assert wait_for(lambda: _port_open(port), timeout=30)
        proc = subprocess.run([sys.executable, "-m", "coordinator", "run", "--problem", "viapoint", "--space", "joint",
                               "--runs", "1", "--episodes", "42", "--workers", "0", "--no-progress", "--out",
                               str(tmp_path / "o"), "--viewer-url", f"rerun+http://127.0.0.1:{port}/proxy"],
                              cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        sizes = []  # let the collector write what it received: until the file stops growing

        def settled():
            sizes.append(os.path.getsize(collected) if os.path.exists(collected) else -1)
            return len(sizes) >= 3 and sizes[-1] == sizes[-2] == sizes[-3]

        wait_for(settled, timeout=30, interval=0.5)
    finally:
        os.killpg(collector.pid, signal.SIGINT)  # the wrapper and the viewer binary both stop on SIGINT
        try:
            collector.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(collector.pid, signal.SIGKILL)
            collector.wait()
    _, ents = _chunks(collected)
    assert "/learning/joint/mean" in ents and "/scene/viapoints" in ents
    assert os.path.getsize(tmp_path / "o" / "recording.rrd") > 0  # the file is written as well


def _port_open(port):
    import socket

    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def _tiny(out, problem, **overrides):
    cfg = ExperimentConfig(problem=problem, spaces=["joint"], runs=2, episodes=21, overrides=overrides)
    coord = Coordinator(cfg, str(out), progress=False)
    coord.finish(coord.run_in_process())
    return pq.read_table(str(out / "episodes.parquet")).to_pydict()


def test_a_study_report_compares_experiments_of_one_problem(tmp_path):
    from approxik.analysis import study_report
    from coordinator.cli import main as approxik_main

    study = tmp_path / "study"
    tables = {name: _tiny(study / name, "obstacle", penalty_vel=value)
              for name, value in (("slow", 0.0), ("fast", 1.0))}
    png, svg, md, text = study_report([str(study / "slow"), str(study / "fast")])
    assert os.path.isfile(png) and os.path.isfile(svg) and md == str(study / "study.md")
    rows = [line.split(" | ") for line in text.splitlines() if line.startswith("| slow") or line.startswith("| fast")]
    assert [r[0].lstrip("| ") for r in rows] == ["slow", "fast"]
    for r in rows:  # the options in which they differ, and the mean best-so-far reward at the last episode
        t = tables[r[0].lstrip("| ")]
        assert r[1] == f"set penalty_vel={'0.0' if r[0].endswith('slow') else '1.0'}"
        assert (r[2], r[3]) == ("joint", "2")
        best = [b for e, b in zip(t["episode"], t["best_so_far"]) if e == 21]
        assert r[4].startswith(f"{np.mean(best):.4g} +- ")
    assert open(md).read().endswith(text)
    # experiments of different problems are refused, naming them; the command line says so in one line
    _tiny(tmp_path / "other", "viapoint")
    with pytest.raises(ValueError, match="one problem.*slow: obstacle.*other: viapoint"):
        study_report([str(study / "slow"), str(tmp_path / "other")])
    assert approxik_main(["report", str(study / "slow"), str(tmp_path / "other")]) == 2


@pytest.mark.parametrize("damage,message", [
    ("no episodes", "No episodes.parquet in"),
    ("parquet garbage", "episodes.parquet is not a readable Parquet file"),
    ("empty table", "holds no episodes"),
    ("summary garbage", "summary.json is not valid JSON"),
    ("no summary", "No summary.json in"),
    ("summary of wrong types", "expected options with a problem name and a list of policy spaces"),
    ("overrides not a map", "expected the options' overrides as a map"),
])
def test_report_of_a_damaged_folder_names_the_file(experiment, tmp_path, damage, message):
    import shutil

    from approxik.analysis import report

    out, _ = experiment
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    if damage == "no episodes":
        (bad / "episodes.parquet").unlink()
    elif damage == "parquet garbage":
        (bad / "episodes.parquet").write_bytes(b"not parquet")
    elif damage == "empty table":
        table = pq.read_table(str(bad / "episodes.parquet"))
        pq.write_table(table.slice(0, 0), str(bad / "episodes.parquet"))
    elif damage == "summary garbage":
        (bad / "summary.json").write_text("{bad")
    elif damage in ("summary of wrong types", "overrides not a map"):
        summary = json.loads((bad / "summary.json").read_text())
        if damage == "summary of wrong types":
            summary["options"].update(problem=5, spaces="joint")
        else:
            summary["options"]["overrides"] = [1, 2]
        (bad / "summary.json").write_text(json.dumps(summary))
    else:
        (bad / "summary.json").unlink()
    with pytest.raises((ValueError, FileNotFoundError), match=message):
        report(str(bad))
    from coordinator.cli import main as approxik_main

    assert approxik_main(["report", str(bad)]) == 2  # one line, no traceback


def test_symlog_reward_axes_have_enough_labelled_ticks():
    # viapoint's axis spans -100 .. -5: matplotlib's symlog labels only -100 and -10 there
    from approxik import analysis

    plt = analysis._plt()
    fig, ax = plt.subplots()
    ax.plot([1, 2], [-90.0, -6.0])
    analysis._symlog(ax)
    ax.set_ylim(-100, -5)
    fig.canvas.draw()
    low, high = ax.get_ylim()
    shown = [t.get_text() for t in ax.get_yticklabels() if low <= t.get_position()[1] <= high and t.get_text()]
    plt.close(fig)
    assert sorted(shown, key=float) == ["-100", "-50", "-20", "-10", "-5"], shown
