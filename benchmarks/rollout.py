"""Rollout benchmark: median milliseconds per episode for every (problem, space), single process, after warm-up.

Every space runs as one compiled episode kernel; ``cartesian-approx`` gets one row per approximate-IK method (the
reference's L-BFGS-B with analytic gradient, the default; the same with the reference's central differences; the
LM). The ratio baseline, measured in the same run, is the straightforward path: ``cartesian-approx`` with the
NumPy DMP, pinocchio kinematics and scipy's L-BFGS-B approximate IK of :mod:`approxik.oracle`
(``approx_method="oracle"``). The last column compares each row with the joint-space episode of the same problem.
Weights are drawn like the first CMA-ES generation (the space's sigma).

Run: ``python -m benchmarks.rollout [--episodes 50] [--baseline-episodes 5]``.
"""
import argparse
import time

import numpy as np

import approxik
from benchmarks._table import print_table


def timed(fn, w):
    t0 = time.perf_counter()
    fn(w)
    return time.perf_counter() - t0


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=100, help="episodes per (problem, space)")
    parser.add_argument("--baseline-episodes", type=int, default=5, help="episodes of the slow baseline")
    parser.add_argument("--problems", nargs="*", default=["viapoint", "obstacle", "pendulum"])
    parser.add_argument("--pouring-episodes", type=int, default=10, help="pouring episodes per space (0: skip)")
    parser.add_argument("--quick", action="store_true", help="3 episodes, 1 baseline and 1 pouring episode per row "
                                                             "(a smoke test)")
    args = parser.parse_args()
    if args.quick:
        args.episodes, args.baseline_episodes, args.pouring_episodes = 3, 1, 1

    rows = []
    for name in args.problems:
        baseline = approxik.make_problem(name, "cartesian-approx", approx_method="oracle")
        approx = approxik.make_problem(name, "cartesian-approx")
        rng = np.random.default_rng(0)
        Wb = rng.normal(0.0, approx.initial_sigma, (args.baseline_episodes, approx.n_weights))
        baseline.evaluate(Wb[0])
        slow = []
        for w in Wb:  # interleaved with the compiled path on the same weights
            slow.append(timed(baseline.evaluate, w))
            timed(approx.evaluate, w)
        slow_ms = 1e3 * np.median(slow)
        variants = [("joint", "", {}), ("cartesian-approx", "lbfgsb, analytic (default)", {}),
                    ("cartesian-approx", "lbfgsb, central", {"ik_gradient": "central"}),
                    ("cartesian-approx", "lm", {"approx_method": "lm"}), ("cartesian-exact", "", {})]
        problems = [approxik.make_problem(name, space, **kw) for space, _, kw in variants]
        for p in problems:
            p.evaluate(np.zeros(p.n_weights))  # warm-up (numba compilation, caches)
        W = {p.n_weights: rng.normal(0.0, 1.0, (args.episodes, p.n_weights)) for p in problems}
        times = [[] for _ in problems]
        for e in range(args.episodes):  # interleaved, so that machine noise hits every row alike
            for k, p in enumerate(problems):
                times[k].append(timed(p.evaluate, p.initial_sigma * W[p.n_weights][e]))
        joint_ms = 1e3 * np.median(times[0])
        for (space, ik, _), t in zip(variants, times):
            fast_ms = 1e3 * np.median(t)
            rows.append([name, space, ik, f"{fast_ms:.3f}", f"{slow_ms:.1f}", f"{slow_ms / fast_ms:.0f} x",
                         f"{fast_ms / joint_ms:.1f} x"])
    if rows:
        print_table(["problem", "space", "IK", "median ms / episode", "baseline ms / episode", "baseline / this",
                     "this / joint"], rows, title=f"Rollout benchmark ({args.episodes} episodes each, one process)")
    print("\nBaseline: the straightforward path, cartesian-approx through approxik.oracle (NumPy DMP, pinocchio "
          "kinematics, scipy's L-BFGS-B approximate IK; approx_method='scipy'), measured in the same run.")
    if args.pouring_episodes > 0:
        rows = []
        for space in approxik.SPACES:
            p = approxik.make_problem("pouring", space)
            rng = np.random.default_rng(0)
            W = p.initial_weights + rng.normal(0.0, p.initial_sigma, (args.pouring_episodes, p.n_weights))
            p.evaluate(W[0])  # warm-up: builds the PyBullet world once
            times = [timed(p.evaluate, w) for w in W]
            rows.append(["pouring", space, f"{np.median(times):.3f}", f"{np.min(times):.3f}"])
        print_table(["problem", "space", "median s / episode", "min s / episode"], rows,
                    title=f"Pouring (PyBullet, {args.pouring_episodes} episodes each around the demonstration)")


if __name__ == "__main__":
    main()
