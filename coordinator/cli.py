"""``approxik``: experiments on this machine (``run``), reward surfaces (``surface``), reports (``report``), IK
comparisons (``compare-ik``); ``approxik coordinator`` and ``approxik router`` are ``approxik-coordinator`` and
``approxik-router``. Exit codes: see :mod:`coordinator.options`.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

import approxik
from approxik.analysis import plot_compare_ik, plot_surface, report, study_report
from approxik.ik_comparison import compare_ik
from approxik.trajectories import trajectory
from protocol.cli import add_log_argument, install_stop_handlers, setup_logging

from . import router
from .experiment import ExperimentConfig
from .folder import JOURNAL, OutputFolderError
from .launcher import run_embedded
from .main import main as coordinator_main
from .options import (
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_USAGE,
    add_cma_argument,
    add_experiment_arguments,
    fail,
    prepare,
    serve_and_finish,
)
from .recording import write_surface
from .service import Coordinator
from .sweep import Sweep, SweepConfig, parse_offsets

__all__ = ["main"]


def run_main(args, parser):
    """``approxik run``: an experiment on this machine (router and workers started for it)."""
    _, coord = prepare(parser, args)
    install_stop_handlers(coord.stop_requested)
    return serve_and_finish(parser, coord, lambda: run_embedded(coord, args.workers, args.log_level))


def main(argv=None):
    """approxik: experiments, recordings and analysis."""
    parser = argparse.ArgumentParser(prog="approxik", description=main.__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run an experiment on this machine (router and workers started for you)",
                         description="Run an experiment: a Zenoh router on a free loopback port, N worker "
                                     "processes and the coordinator; everything is shut down at the end.")
    add_experiment_arguments(run, embedded=True)
    run.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                     help="worker processes (default: one per core; 0 evaluates in this process)")
    rep = sub.add_parser("report", help="learning-curve figure (PNG + SVG) and Markdown table of an output folder, "
                                        "or the comparison of several (a study)")
    rep.add_argument("output_dir", nargs="+",
                     help="an output folder; several: one table and figure of all of them (study.md)")
    rep.add_argument("--out", help="figure path (default: OUTPUT_DIR/learning_curves.png, for several folders "
                                   "study_learning_curves.png in their common parent; an SVG is written too)")
    rep.add_argument("--threshold", type=float, action="append", dest="thresholds",
                     help="reward threshold for 'median episodes to reach' (repeatable; default per problem)")
    srf = sub.add_parser("surface", help="the paper's reward-surface figure (g): learn, then sweep one weight")
    srf.add_argument("--problem", required=True)
    srf.add_argument("--space", action="append", dest="spaces", metavar="SPACE",
                     help="policy space (repeatable; default: all three)")
    srf.add_argument("--weight-index", type=int, default=50, help="the swept weight (default: 50)")
    srf.add_argument("--offsets", default="-3000:3000:101", help="START:STOP:NUM (default: -3000:3000:101)")
    srf.add_argument("--episodes", type=int, default=1000, help="learning episodes before the sweep (default: 1000)")
    srf.add_argument("--run", type=int, default=0, help="the CMA-ES run (seed) that learns (default: 0)")
    add_cma_argument(srf)
    srf.add_argument("--out", default=None, help="output folder (default: out/surface-<problem>)")
    srf.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="worker processes (0: in-process)")
    srf.add_argument("--no-progress", action="store_true")
    add_log_argument(srf)
    cik = sub.add_parser("compare-ik", help="approximate vs exact IK along a built-in trajectory (a figure)")
    cik.add_argument("--trajectory", default="spiral", help="line, viapoint or spiral (default: spiral)")
    cik.add_argument("--steps", type=int, default=None, help="waypoints (default: the trajectory's own)")
    cik.add_argument("--out", default=None, help="figure path (default: out/compare-ik-<trajectory>.png)")
    sub.add_parser("coordinator", help="the coordinator alone (same as approxik-coordinator)", add_help=False)
    sub.add_parser("router", help="a Zenoh router (same as approxik-router)", add_help=False)
    argv = sys.argv[1:] if argv is None else list(argv)
    for i in range(len(argv) - 1):  # "--offsets -3000:3000:101": a value starting with "-" is not an option
        if argv[i] == "--offsets" and argv[i + 1].startswith("-"):
            argv[i:i + 2] = [f"--offsets={argv[i + 1]}"]
            break
    if argv and argv[0] == "coordinator":
        return coordinator_main(argv[1:])
    if argv and argv[0] == "router":
        return router.main(argv[1:])
    args = parser.parse_args(argv)
    if args.command == "run":
        if args.workers < 0:
            run.error(f"--workers must be >= 0, got {args.workers}")
        return run_main(args, run)
    if args.command == "report":
        return report_main(args, rep)
    if args.command == "surface":
        return surface_main(args, srf)
    if args.command == "compare-ik":
        return compare_ik_main(args, cik)
    return EXIT_USAGE  # pragma: no cover


def report_main(args, parser):
    """``approxik report``: the learning-curve figure and the Markdown table of an output folder (or of several)."""
    try:
        if len(args.output_dir) == 1:
            png, svg, md, text = report(args.output_dir[0], args.out, args.thresholds)
        else:
            png, svg, md, text = study_report(args.output_dir, args.out, args.thresholds)
    except (FileNotFoundError, ValueError, KeyError) as exc:
        return fail(parser, exc)
    print(text)
    print(f"wrote {png}, {svg}, {md}")
    return EXIT_OK


def _coordinator(cfg, out, job=None, progress=True, record=False):
    resume = os.path.exists(os.path.join(out, JOURNAL))
    return Coordinator(cfg, out, resume=resume, progress=progress, record=record, job=job)


def _run(coord, args):
    """Run a coordinator's job on this machine and write its outputs; True when it finished."""
    install_stop_handlers(coord.stop_requested)
    status = run_embedded(coord, args.workers, args.log_level)
    coord.finish(status)
    return status == "done"


def surface_main(args, parser):
    """``approxik surface``: learn ``--episodes`` episodes (run ``--run``), keep the best policy of every space,
    sweep one weight.
    """
    setup_logging(parser, args.log_level)
    spaces = args.spaces or ["joint", "cartesian-approx", "cartesian-exact"]
    out = args.out or os.path.join("out", f"surface-{args.problem}")
    try:
        offsets = parse_offsets(args.offsets)
        if args.workers < 0:
            raise ValueError(f"--workers must be >= 0, got {args.workers}")
        if args.run < 0:
            raise ValueError(f"--run must be >= 0, got {args.run}")
        learn_cfg = ExperimentConfig(problem=args.problem, spaces=spaces, runs=args.run + 1,
                                     episodes=args.episodes, cma=args.cma).validate()
        for s in spaces:  # checked before the learning phase, not after it
            n = approxik.make_problem(args.problem, s).n_weights
            if not 0 <= args.weight_index < n:
                raise ValueError(f"Expected --weight-index in [0, {n - 1}] for {s}, got {args.weight_index}")
        os.makedirs(out, exist_ok=True)
        learn = _coordinator(learn_cfg, os.path.join(out, "learn"), progress=not args.no_progress)
    except (ValueError, OutputFolderError) as exc:
        return fail(parser, exc)
    if not _run(learn, args):
        return EXIT_INTERRUPTED
    base = {s: learn.experiment.runs[(s, args.run)].best_weights.tolist() for s in spaces}
    try:
        sweep_cfg = SweepConfig(problem=args.problem, spaces=spaces, weight_index=args.weight_index,
                                offsets=offsets.tolist(), base_weights=base)
        sweep = Sweep(sweep_cfg)
        # one folder per sweep, so that other weights or offsets can be swept after the same learning phase
        sweep_dir = os.path.join(out, f"sweep-w{args.weight_index}-{sweep.id[:8]}")
        coord = _coordinator(sweep_cfg, sweep_dir, job=sweep, progress=not args.no_progress)
    except (ValueError, OutputFolderError) as exc:
        return fail(parser, exc)
    if not _run(coord, args):
        return EXIT_INTERRUPTED
    rewards = {s: np.array(sweep.runs[(s, 0)].rewards) for s in spaces}
    png, svg = plot_surface(args.problem, args.weight_index, offsets, rewards, os.path.join(out, "surface.png"))
    write_surface(os.path.join(out, "surface.rrd"), args.problem, args.weight_index, offsets, rewards)
    np.savez(os.path.join(out, "surface.npz"), offsets=offsets, **{s: r for s, r in rewards.items()})
    for s in spaces:
        r = rewards[s]
        rough = np.abs(np.diff(r, 2)).mean()
        print(f"{s:17s} reward at offset 0: {r[np.argmin(np.abs(offsets))]:.4g}, range {r.min():.4g} .. "
              f"{r.max():.4g}, mean |second difference| {rough:.3g}")
    print(f"wrote {png}, {svg}, {os.path.join(out, 'surface.rrd')}")
    return EXIT_OK


def compare_ik_main(args, parser):
    """``approxik compare-ik``: approximate vs exact IK along a built-in trajectory (a figure and a table)."""
    try:
        poses = trajectory(args.trajectory, args.steps)
    except ValueError as exc:
        return fail(parser, exc)
    results = compare_ik(poses)
    path = args.out or os.path.join("out", f"compare-ik-{args.trajectory}.png")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    png, svg = plot_compare_ik(args.trajectory, poses, results, path)
    print(f"| {args.trajectory} ({len(poses)} waypoints) | mean position error (m) | max (m) | mean rotation error "
          "(rad) | not reached | largest joint step (rad) |")
    print("|---|---|---|---|---|---|")
    for label, r in results.items():
        step = np.abs(np.diff(r["joints"], axis=0)).max()
        print(f"| {label} | {r['position_error'].mean():.4f} | {r['position_error'].max():.4f} | "
              f"{r['rotation_error'].mean():.4f} | {100 * r['failed'].mean():.0f} % | {step:.3f} |")
    print(f"wrote {png}, {svg}")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
