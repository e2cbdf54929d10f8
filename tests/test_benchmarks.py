"""Every benchmark runs end to end at its ``--quick`` size and prints its tables, and the capacity benchmark the
figures it documents (smoke tests, not measurements: a broken benchmark fails the slow tier)."""
import json
import os
import subprocess
import sys

import pytest
from conftest import ROOT

pytestmark = pytest.mark.slow  # starts routers, synthetic and real workers


def _benchmark(name, *args, timeout=900, cwd=ROOT):
    cmd = [sys.executable, "-m", f"benchmarks.{name}", *args]
    env = dict(os.environ, PYTHONPATH=ROOT, OPENBLAS_NUM_THREADS="1")
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=cwd, env=env)


@pytest.mark.parametrize("name", ["ik", "ik_fidelity", "rollout", "pouring_sigma", "service", "faults", "multihost",
                                  "api", "robots", "attacks"])
def test_every_benchmark_runs_quick_and_prints_its_tables(name):
    done = _benchmark(name, "--quick")
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.splitlines()
    rules = [i for i, line in enumerate(lines) if line.startswith("|--")]  # under each table's header
    assert rules and all(lines[i + 1].startswith("| ") for i in rules), done.stdout  # every table has rows
    assert "nan" not in done.stdout.lower(), done.stdout


def test_capacity_benchmark_prints_its_json_figures(tmp_path):
    done = _benchmark("service", "--capacity", "--json", "--quick")
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout)
    assert set(out["capacity"]) == {"0", "1"} and set(out["scaling"]) == {"1", "3"}
    assert set(out["engine_tier"]) == {"0", "1"}
    for n, floor in out["cmaes_floor"].items():  # the reference CMA-ES's parts at viapoint's sizes
        assert n in ("350", "300") and floor["gflop_per_s"] > 0 and floor["eigen_gap"] >= 1
        assert set(floor["part_us"]) == {"randn", "sampling", "tell", "eigh"} and min(floor["part_us"].values()) > 0
        assert 0 < floor["bound_us_per_episode"] and 0 < floor["us_per_episode"]
    assert all(v > 0 for v in list(out["capacity"].values()) + list(out["scaling"].values()))
    assert set(out["cpu_us_per_episode"]["1"]) == {"serve", "engines", "router", "synthetic workers"}
    assert out["cpu_us_per_episode"]["0"]["engines"] == 0  # no engine processes (CPU is read in clock ticks)
    for key in ("real", "real_joint"):
        for n in ("1", "2"):
            # (42 episodes: the share outside rollouts is near 1, it is the worker's start that is measured)
            assert out[key][n]["episodes_per_s"] > 0 and 0.0 <= out[key][n]["messaging_share"] <= 1.0
    assert out["setup"]["episodes_per_measurement"] == 2 * 1 * 42
    # the tables print from the saved figures
    saved = tmp_path / "capacity.json"
    saved.write_text(done.stdout)
    shown = _benchmark("service", "--from-json", str(saved), timeout=120, cwd=str(tmp_path))
    assert shown.returncode == 0 and "Strategy pool alone" in shown.stdout and "Coordinator capacity" in shown.stdout
    assert "Reference CMA-ES" in shown.stdout
