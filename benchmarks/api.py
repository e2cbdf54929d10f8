"""The Python API against the command line on the same experiment: ``coordinator.Experiment(...).run(workers=N)``
in a fresh interpreter beside ``approxik run ... --workers N``, alternating, each from the start of its interpreter
to its exit (router, workers, compilation cache loads and outputs included), and whether both give the same
rewards bit for bit.

Run: ``python -m benchmarks.api [--repeats 3] [--workers 2]``.
"""
import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

import pyarrow.parquet as pq

from benchmarks._table import print_table

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _cli(out, spaces, runs, episodes, workers):
    cmd = [sys.executable, "-m", "coordinator", "run", "--problem", "viapoint", "--runs", str(runs), "--episodes",
           str(episodes), "--workers", str(workers), "--no-progress", "--out", out]
    for space in spaces:
        cmd += ["--space", space]
    return cmd


def _api(out, spaces, runs, episodes, workers):
    code = (f"from coordinator import Experiment; Experiment('viapoint', spaces={spaces!r}, runs={runs}, "
            f"episodes={episodes}, out={out!r}).run(workers={workers}, progress=False)")
    return [sys.executable, "-c", code]


def _timed(cmd):
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""), OPENBLAS_NUM_THREADS="1")
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=3600)
    if done.returncode != 0:
        raise SystemExit(f"{cmd[:4]} failed: {done.stderr[-2000:]}")
    return time.perf_counter() - t0


def _rewards(out):
    t = pq.read_table(os.path.join(out, "episodes.parquet")).to_pydict()
    return sorted(zip(t["space"], t["run"], t["episode"], t["reward"]))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="one repeat of a small experiment (a smoke test)")
    args = parser.parse_args(argv)
    spaces, runs, episodes = ["joint", "cartesian-approx"], 4, 1000
    if args.quick:
        args.repeats, runs, episodes = 1, 2, 42
    walls = {"command line": [], "Python API": []}
    identical = True
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            outs = {}
            for mode, build in (("command line", _cli), ("Python API", _api)):
                outs[mode] = os.path.join(tmp, f"{mode.replace(' ', '-')}-{i}")
                walls[mode].append(_timed(build(outs[mode], spaces, runs, episodes, args.workers)))
            identical &= _rewards(outs["command line"]) == _rewards(outs["Python API"])
    base = statistics.median(walls["command line"])
    rows = [[mode, str(len(w)), f"{statistics.median(w):.2f}", f"{min(w):.2f}", f"{statistics.median(w) / base:.3f}"]
            for mode, w in walls.items()]
    print_table(["entry point", "runs", "median wall [s]", "best [s]", "ratio to the command line"], rows,
                title=f"viapoint, {' + '.join(spaces)}, {runs} runs x {episodes} episodes, {args.workers} workers "
                      f"(rewards identical: {'yes' if identical else 'NO'})")
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
