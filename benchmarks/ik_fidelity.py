"""Fidelity of the approximate-IK methods on learned policies: the same weights executed with each method.

For the 60 learned cartesian-approx policies of ``tests/fixtures/learned_policies.npz`` (30 viapoint, 30 obstacle)
the episode return and the joint path length (sum over steps of |q_t - q_(t-1)|, [rad]) of every method are compared
with scipy's L-BFGS-B with the reference's stopping rules (``approx_method="oracle"``), another implementation of
the reference's optimiser. Prints one table (medians over the policies of the relative differences) and, with
``--json``, the figures.

Run: ``python -m benchmarks.ik_fidelity [--json]``.
"""
import argparse
import json
import os
import time

import numpy as np

import approxik
from benchmarks import ROOT
from benchmarks._table import print_table

FIXTURE = os.path.join(ROOT, "tests", "fixtures", "learned_policies.npz")
METHODS = [("lbfgsb, analytic (default)", {}), ("lbfgsb, central", {"ik_gradient": "central"}),
           ("lm", {"approx_method": "lm"})]


def path_length(joints):
    return float(np.sum(np.linalg.norm(np.diff(joints, axis=0), axis=1)))


def measure(problem, weights, kw):
    p = approxik.make_problem(problem, "cartesian-approx", **kw)
    rewards, lengths, times = [], [], []
    for w in weights:
        t0 = time.perf_counter()
        r = p.rollout(w)
        times.append(time.perf_counter() - t0)
        rewards.append(r.reward)
        lengths.append(path_length(r.joints))
    return np.array(rewards), np.array(lengths), np.array(times)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", action="store_true", help="also print the figures as JSON")
    parser.add_argument("--quick", action="store_true", help="3 policies per problem (a smoke test)")
    args = parser.parse_args()
    data = np.load(FIXTURE)
    rows, figures = [], {}
    for problem in ("viapoint", "obstacle"):
        W = data[f"{problem}/weights"][:3 if args.quick else None]
        ref_r, ref_l, ref_t = measure(problem, W, {"approx_method": "oracle"})
        for name, kw in METHODS:
            r, length, t = measure(problem, W, kw)
            dr = np.abs(r - ref_r) / np.abs(ref_r)
            dl = np.abs(length - ref_l) / ref_l
            figures[f"{problem}/{name}"] = {"reward_rel_median": float(np.median(dr)),
                                            "reward_rel_max": float(dr.max()),
                                            "path_rel_median": float(np.median(dl)), "path_rel_max": float(dl.max()),
                                            "mean_reward": float(r.mean()), "mean_path_rad": float(length.mean())}
            rows.append([problem, name, f"{100 * np.median(dr):.3f} %", f"{100 * dr.max():.2f} %",
                         f"{100 * np.median(dl):.2f} %", f"{100 * dl.max():.1f} %", f"{r.mean():.3f}",
                         f"{length.mean():.2f}", f"{1e3 * np.median(t):.2f}"])
        rows.append([problem, "scipy (the oracle)", "0", "0", "0", "0", f"{ref_r.mean():.3f}", f"{ref_l.mean():.2f}",
                     f"{1e3 * np.median(ref_t):.1f}"])
    print_table(["problem", "IK", "reward diff. median", "max", "joint path diff. median", "max", "mean reward",
                 "mean joint path rad", "ms / episode"], rows,
                title="Approximate-IK methods vs scipy's L-BFGS-B with the reference's stopping rules, "
                      f"{len(W)} learned policies per problem")
    if args.json:
        print(json.dumps(figures, indent=2))


if __name__ == "__main__":
    main()
