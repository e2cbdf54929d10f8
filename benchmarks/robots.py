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
from approxik.robot import robot_label
from benchmarks._table import print_table


def measure(problem_name, robot, space, samples, seed=0):
    """The :func:`statistics` of ``samples`` episodes from the first generation's distribution."""
    p = make_problem(problem_name, space, **for_robot(problem_name, robot))
    rng = np.random.RandomState(seed)
    return statistics(p, [p.initial_weights + p.initial_sigma * rng.randn(p.n_weights) for _ in range(samples)])


def statistics(p, weights):
    """What the IK did in the episodes of ``weights``: the cells of one table row (see :data:`HEADERS`)."""
    dropped, early, errors, any_drop, stuck, near, rewards = [], [], [], [], [], [], []
    at_limit = np.zeros(p.robot.n_joints, dtype=int)
    span = p.robot.upper - p.robot.lower
    for w in weights:
        r = p.rollout(w)
        dropped.append(r.ik_failed.mean())
        early.append(r.ik_failed[:10].mean())
        any_drop.append(bool(r.ik_failed.any()))
        stuck.append(r.ik_failed.mean() > 0.5)
        errors.append(r.ik_position_error[~r.ik_failed].mean() if (~r.ik_failed).any() else 0.0)
        margin = np.minimum(r.joints - p.robot.lower, p.robot.upper - r.joints) / span
        near.append((margin < 0.05).mean())
        if r.ik_failed.any():  # which joints sit at a limit (within 2 % of the range) while commands are dropped
            at_limit += (margin[r.ik_failed] < 0.02).any(axis=0)
        rewards.append(r.reward)
    limits = ", ".join(f"{j + 1} ({k})" for j, k in enumerate(at_limit) if k) or "-"
    return [f"{100 * np.mean(dropped):.1f} %", f"{100 * np.mean(early):.0f} %", f"{1e3 * np.mean(errors):.1f}",
            f"{100 * np.mean(any_drop):.0f} %", f"{int(np.sum(stuck))} of {len(stuck)}", limits,
            f"{100 * np.mean(near):.1f} %", f"{np.mean(rewards):.4g}"]


def best_policies(folder):
    """Rows of the table for the best policy of every run in an output folder, one row per space."""
    from coordinator import Results

    results = Results(folder)
    options = results.summary["options"]
    robot = (options.get("overrides") or {}).get("robot", "iiwa14")
    label = robot_label(robot)
    rows = []
    for space in results.spaces:
        p = make_problem(options["problem"], space, **(options.get("overrides") or {}))
        weights = [w for (s, _), w in results.best_weights.items() if s == space]
        rows.append([label, space, *statistics(p, weights)])
    return options["problem"], len(weights), rows


#: The columns: dropped commands (all steps, the first 10), the IK's position error where it was followed, the
#: episodes with a dropped command and those with more than half dropped (stuck), the joints at a limit while
#: commands were dropped (joint number and in how many episodes), joint values within 5 % of a limit.
HEADERS = ["robot", "space", "steps dropped", "first 10 steps dropped", "IK position error [mm]",
           "episodes with a drop", "episodes stuck (> 50 % dropped)", "joints at a limit while dropping (episodes)",
           "joints near a limit", "mean reward"]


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
                rows.append([robot, space, *measure(name, robot, space, args.samples)])
        print_table(HEADERS, rows,
                    title=f"{name}: the first generation's distribution, {args.samples} episodes per row")
    return 0


if __name__ == "__main__":
    sys.exit(main())
