"""Rollout benchmark: median milliseconds per episode for every (problem, space), single process, after warm-up.

Each compiled episode is timed side by side with the straightforward path for the same weights: the Cartesian DMP
stepped from Python with scipy's L-BFGS-B approximate IK (``approx_method="lbfgsb"``) on pinocchio-free
compiled FK. Weights are drawn like the first CMA-ES generation (sigma of the space); episodes alternate between
the two paths so machine drift affects both alike.

Run: ``python benchmarks/rollout.py [--episodes 50] [--baseline-episodes 5]``.
"""
import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _table import print_table  # noqa: E402

import approxik  # noqa: E402


def timed(fn, w):
    t0 = time.perf_counter()
    fn(w)
    return time.perf_counter() - t0


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=50, help="episodes per (problem, space)")
    parser.add_argument("--baseline-episodes", type=int, default=5, help="episodes of the slow baseline")
    parser.add_argument("--problems", nargs="*", default=list(approxik.PROBLEMS))
    args = parser.parse_args()

    rows = []
    for name in args.problems:
        baseline = approxik.make_problem(name, "cartesian-approx", approx_method="lbfgsb")
        for space in approxik.SPACES:
            p = approxik.make_problem(name, space)
            rng = np.random.default_rng(0)
            W = rng.normal(0.0, p.initial_sigma, (args.episodes, p.n_weights))
            p.evaluate(W[0])  # warm-up (numba compilation, caches)
            fast = []
            slow = []
            for i, w in enumerate(W):
                fast.append(timed(p.evaluate, w))
                if p.n_weights == baseline.n_weights and i < args.baseline_episodes:
                    slow.append(timed(baseline.evaluate, w))
            fast_ms = 1e3 * np.median(fast)
            if slow:
                slow_ms = 1e3 * np.median(slow)
                rows.append([name, space, f"{fast_ms:.3f}", f"{slow_ms:.1f}", f"{slow_ms / fast_ms:.0f} x"])
            else:
                rows.append([name, space, f"{fast_ms:.3f}", "-", "-"])
    print_table(["problem", "space", "median ms / episode", "baseline ms (lbfgsb, Python loop)", "speed-up"],
                rows, title=f"Rollout benchmark ({args.episodes} episodes each, one process)")
    print("\nBaseline: Cartesian DMP stepped from Python + scipy L-BFGS-B approximate IK, same weights.")


if __name__ == "__main__":
    main()
