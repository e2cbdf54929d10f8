"""What the IKs do on each robot in the paper's tasks: for the first generation's sampling distribution (the
initial weights plus sigma times standard normal noise, the same draws for every robot) the share of steps whose
command the IK dropped (the exact IK found no solution: the robot holds), the mean IK position error of the
executed steps, and the share of episodes with at least one dropped step; plus the share of executed joint values
within 5 % of a joint limit (of the range). The tasks are moved to each robot's reach with
``approxik.problems.for_robot``.

With ``--best FOLDER ...`` the same columns for the best policy of every run of an experiment's output folder
(``best.npz``): what the IKs do along the episodes the search ended with.

Run: ``python -m benchmarks.robots [--samples 200] [--robots iiwa14 panda xarm6] [--best out/viapoint ...]``.
"""
import argparse
import sys

import numpy as np

from approxik import SPACES
from approxik.problems import for_robot, make_problem
from benchmarks._table import print_table


def measure(problem_name, robot, space, samples, seed=0):
    """(dropped step share, mean IK position error [mm], episodes with a drop, near-limit share, mean reward) of
    ``samples`` episodes from the first generation's distribution.
    """
    p = make_problem(problem_name, space, **for_robot(problem_name, robot))
    rng = np.random.RandomState(seed)
    return _statistics(p, [p.initial_weights + p.initial_sigma * rng.randn(p.n_weights) for _ in range(samples)])


def _statistics(p, weights):
    dropped, errors, any_drop, near, rewards = [], [], [], [], []
    span = p.robot.upper - p.robot.lower
    for w in weights:
        r = p.rollout(w)
        dropped.append(r.ik_failed.mean())
        any_drop.append(bool(r.ik_failed.any()))
        errors.append(r.ik_position_error[~r.ik_failed].mean() if (~r.ik_failed).any() else 0.0)
        margin = np.minimum(r.joints - p.robot.lower, p.robot.upper - r.joints) / span
        near.append((margin < 0.05).mean())
        rewards.append(r.reward)
    return (float(np.mean(dropped)), 1e3 * float(np.mean(errors)), float(np.mean(any_drop)), float(np.mean(near)),
            float(np.mean(rewards)))


def best_policies(folder):
    """Rows of the table for the best policy of every run in an output folder, one row per space."""
    from coordinator import Results

    results = Results(folder)
    options = results.summary["options"]
    robot = (options.get("overrides") or {}).get("robot", "iiwa14")
    rows = []
    for space in results.spaces:
        p = make_problem(options["problem"], space, **(options.get("overrides") or {}))
        weights = [w for (s, _), w in results.best_weights.items() if s == space]
        drop, err, any_drop, near, reward = _statistics(p, weights)
        label = robot if isinstance(robot, str) else robot.get("name") or robot.get("file")
        rows.append([label, space, f"{100 * drop:.1f} %", f"{err:.1f}", f"{100 * any_drop:.0f} %",
                     f"{100 * near:.1f} %", f"{reward:.4g}"])
    return options["problem"], len(weights), rows


HEADERS = ["robot", "space", "steps dropped", "IK position error [mm]", "episodes with a drop", "joints near a limit",
           "mean reward"]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=200)
    parser.add_argument("--robots", nargs="+", default=["iiwa14", "panda", "xarm6"])
    parser.add_argument("--problems", nargs="+", default=["viapoint", "obstacle"])
    parser.add_argument("--best", nargs="+", metavar="FOLDER", help="the best policies of these output folders")
    parser.add_argument("--quick", action="store_true", help="10 samples (a smoke test)")
    args = parser.parse_args(argv)
    if args.best:
        for folder in args.best:
            problem, runs, rows = best_policies(folder)
            print_table(HEADERS, rows, title=f"{problem} ({folder}): the best policy of each of {runs} runs")
        return 0
    if args.quick:
        args.samples = 10
    for name in args.problems:
        rows = []
        for robot in args.robots:
            for space in SPACES:
                drop, err, any_drop, near, reward = measure(name, robot, space, args.samples)
                rows.append([robot, space, f"{100 * drop:.1f} %", f"{err:.1f}", f"{100 * any_drop:.0f} %",
                             f"{100 * near:.1f} %", f"{reward:.4g}"])
        print_table(HEADERS, rows,
                    title=f"{name}: the first generation's distribution, {args.samples} episodes per row")
    return 0


if __name__ == "__main__":
    sys.exit(main())
