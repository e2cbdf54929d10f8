"""The fault suite's scenarios, each run several times, with wall times against clean runs of the same experiment.

Router, coordinator and workers are separate processes on loopback (``tests/fault_cluster.py`` starts them; the
scenarios are those of ``tests/test_faults.py``): viapoint, ``joint`` and ``cartesian-approx``, 1 run x 630 episodes
each, two workers (one for the freezes and the partition, so that the fault cannot be dodged). Every run is compared bit
for bit with the same experiment evaluated in one process. ``--max-attempts 1`` everywhere but in the poison
scenarios (3), so that any charge to a healthy episode fails it.

The table: fault, runs, healthy episodes failed (summed over the runs), runs whose rewards are identical, and the
median wall time (coordinator start to exit) against the clean runs' median. Freezes and the partition last 13 s
by design (longer than the router's 10 s lease): their wall times include them.

Run: ``python -m benchmarks.faults [--repeats 3] [--only NAME ...]``.
"""
import argparse
import os
import statistics
import sys
import tempfile

from benchmarks._table import print_table
from tests import fault_cluster as faults

SCENARIOS = ["clean", "router restart", "worker frozen", "coordinator frozen", "partition", "graceful stop",
             "young kills", "poison batch 8", "poison adaptive", "straggler", "two namespaces"]


def _measure(name, folder, expected):
    poison = faults.POISON if name.startswith("poison") else None
    got = faults.run_scenario(name, folder, max_attempts=3 if poison else 1)
    outs = got["out"] if isinstance(got["out"], list) else [got["out"]]
    failed_healthy, identical = 0, True
    for out in outs:
        table, _ = faults.results(out)
        failed_healthy += len(faults.failed_episodes(table) - {poison})
        identical &= table["reward"] == expected["poison" if poison else "plain"]["reward"]
    return got["wall"], failed_healthy, identical


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="runs per scenario (default: 3)")
    parser.add_argument("--only", nargs="+", choices=SCENARIOS, default=None, help="these scenarios (and clean)")
    parser.add_argument("--quick", action="store_true", help="clean and graceful stop, once each (a smoke test)")
    args = parser.parse_args(argv)
    if args.quick:
        args.repeats, args.only = 1, ["graceful stop"]
    names = SCENARIOS if args.only is None else ["clean"] + [n for n in args.only if n != "clean"]
    with tempfile.TemporaryDirectory() as tmp:
        expected = {"plain": faults.expected_rewards(faults.config(1), os.path.join(tmp, "plain")),
                    "poison": faults.expected_rewards(faults.config(3), os.path.join(tmp, "poison"),
                                                      poison=faults.POISON)}
        measured = {n: [] for n in names}
        for i in range(args.repeats):  # interleaved: a slow spell of the machine spreads over every scenario
            for name in names:
                measured[name].append(_measure(name, os.path.join(tmp, f"{name}-{i}".replace(" ", "-")), expected))
                print(f"{name} #{i + 1}: {measured[name][-1][0]:.1f} s", file=sys.stderr, flush=True)
    clean = statistics.median(w for w, _, _ in measured["clean"])
    rows = []
    for name in names:
        walls = [w for w, _, _ in measured[name]]
        rows.append([name, str(len(walls)), str(sum(f for _, f, _ in measured[name])),
                     f"{sum(ok for _, _, ok in measured[name])}/{len(walls)}", f"{statistics.median(walls):.1f} s",
                     f"{statistics.median(walls) / clean:.2f}x"])
    print_table(["fault", "runs", "healthy episodes failed", "rewards identical", "wall (median)", "vs clean"],
                rows, title="Faults (viapoint, joint + cartesian-approx, 1 x 630 episodes)")


if __name__ == "__main__":
    main()
