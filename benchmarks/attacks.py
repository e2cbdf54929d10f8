"""Attacks on the service, each with and without a cluster key: lies kept, healthy episodes failed, wall time.

A router and honest worker processes on loopback, the coordinator and one hostile client (a compromised worker:
with a cluster key it holds a valid credential of it) as sessions of their own (``tests/attack_cluster.py``); the
experiment is viapoint in joint space, one run of 210 episodes, compared bit for bit with the same experiment
evaluated in one process. The scenarios: a liar asking under a new name for every lease (``--verify`` 1.0 and 0.1),
a liar replaying the old choice of checked episodes, errors for every task and a token dropped while holding every
lease (``--max-attempts 1``: any charge fails a healthy episode), a hoarder claiming 1 ns per task that never
answers, 50 liveliness tokens of no worker (``--verify 1.0`` with one honest worker), a fake coordinator token before
the coordinator starts.

The table: scenario, cluster key, lies delivered, rewards changed (episodes whose recorded reward differs from the
in-process run's: a lie kept, or an episode of a search that a kept lie or a failed episode sent elsewhere),
healthy episodes failed, the coordinator's outcome (distrusted identities, episodes it evaluated itself, result
batches the workers sent an impostor, the hoarder's largest lease), wall time (coordinator start to end) and its
ratio to the clean run of the same mode.

Run: ``python -m benchmarks.attacks [--only SUBSTRING ...] [--no-unkeyed]``.
"""
import argparse
import os
import sys
import tempfile

from benchmarks._table import print_table
from tests import attack_cluster as attacks


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", default=None, metavar="TEXT",
                        help="only the scenarios whose names contain one of these (and clean)")
    parser.add_argument("--no-unkeyed", action="store_true", help="only with a cluster key")
    parser.add_argument("--quick", action="store_true", help="clean and one liar, with a key (a smoke test)")
    args = parser.parse_args(argv)
    names = list(attacks.SCENARIOS)
    if args.quick:
        args.only, args.no_unkeyed = ["--verify 1.0"], True
    if args.only:
        names = ["clean"] + [n for n in names if n != "clean" and any(t in n for t in args.only)]
    modes = [True] if args.no_unkeyed else [True, False]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        expected = attacks.expected_rewards(os.path.join(tmp, "expected"))
        clean = {}
        for keyed in modes:
            for i, name in enumerate(names):
                folder = os.path.join(tmp, f"{'k' if keyed else 'u'}{i}")
                got = attacks.run_attack(name, folder, expected, keyed=keyed)
                if name == "clean":
                    clean[keyed] = got["wall"]
                outcome = got["status"]
                if got.get("untrusted"):
                    outcome += f", distrusted {len(got['untrusted'])}"
                if got.get("counters", {}).get("evaluated_here"):
                    outcome += f", {got['counters']['evaluated_here']} evaluated by the coordinator"
                if got.get("impostor_taken"):
                    outcome += f", {got['impostor_taken']} batches for the impostor"
                if name.startswith("hoarder") and got.get("largest"):
                    outcome += f", largest lease {got['largest']}"
                rows.append([name, "yes" if keyed else "no", got["lies"], got["kept"], got["failed"], outcome,
                             f"{got['wall']:.1f}", f"{got['wall'] / clean[keyed]:.2f}" if keyed in clean else ""])
                print(f"{name} ({'keyed' if keyed else 'no key'}): {got['wall']:.1f} s", file=sys.stderr, flush=True)
    print_table(["scenario", "cluster key", "lies delivered", "rewards changed", "healthy failed", "outcome",
                 "wall s", "vs clean"], rows)


if __name__ == "__main__":
    main()
