"""The capacity benchmark runs end to end and prints the figures it documents (tiny sizes: a smoke test, not a
measurement)."""
import json
import os
import subprocess
import sys

import pytest
from conftest import ROOT

pytestmark = pytest.mark.slow  # starts a router, synthetic and real workers


def test_capacity_benchmark_prints_its_json_figures(tmp_path):
    cmd = [sys.executable, os.path.join(ROOT, "benchmarks", "service.py"), "--capacity", "--json", "--runs", "1",
           "--episodes", "42", "--repeats", "1", "--max-engines", "1", "--capacity-workers", "2", "--workers", "1", "3",
           "--real-runs", "1", "--real-episodes", "42"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=str(tmp_path))
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout)
    assert set(out["capacity"]) == {"0", "1"} and set(out["scaling"]) == {"1", "3"}
    assert set(out["engine_tier"]) == {"0", "1"}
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
    shown = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "service.py"), "--from-json", str(saved)],
                           capture_output=True, text=True, timeout=120)
    assert shown.returncode == 0 and "Strategy pool alone" in shown.stdout and "Coordinator capacity" in shown.stdout
