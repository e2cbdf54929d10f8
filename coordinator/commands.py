"""The analysis commands of ``approxik``: ``report``, ``surface`` and ``compare-ik``."""
from __future__ import annotations

import os
import sys

import numpy as np

import approxik
from protocol.cli import setup_logging

from .cli import EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE, run_embedded
from .service import JOURNAL, Coordinator, OutputFolderError
from protocol.cli import install_stop_handlers as install_signal_handlers

__all__ = ["report_main", "surface_main", "compare_ik_main"]


def _fail(parser, message):
    print(f"{parser.prog}: error: {message}", file=sys.stderr)
    return EXIT_USAGE


def report_main(args, parser):
    from .analysis import report

    try:
        png, svg, md, text = report(args.output_dir, args.out, args.thresholds)
    except (FileNotFoundError, ValueError, KeyError) as exc:
        return _fail(parser, exc)
    print(text)
    print(f"wrote {png}, {svg}, {md}")
    return EXIT_OK


def _coordinator(cfg, out, job=None, progress=True, record=False):
    resume = os.path.exists(os.path.join(out, JOURNAL))
    return Coordinator(cfg, out, resume=resume, progress=progress, record=record, job=job)


def _run(coord, args):
    """Run a coordinator's job on this machine and write its outputs; True when it finished."""
    install_signal_handlers(coord.stop_requested)
    status = run_embedded(coord, args.workers, args.log_level)
    coord.finish(status)
    return status == "done"


def surface_main(args, parser):
    """Learn ``--episodes`` episodes (run ``--run``), keep the best policy of every space, sweep one weight."""
    from .analysis import plot_surface
    from .experiment import ExperimentConfig
    from .sweep import Sweep, SweepConfig, parse_offsets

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
        return _fail(parser, exc)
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
        return _fail(parser, exc)
    if not _run(coord, args):
        return EXIT_INTERRUPTED
    rewards = {s: np.array(sweep.runs[(s, 0)].rewards) for s in spaces}
    png, svg = plot_surface(args.problem, args.weight_index, offsets, rewards, os.path.join(out, "surface.png"))
    _surface_recording(os.path.join(out, "surface.rrd"), args.problem, args.weight_index, offsets, rewards)
    np.savez(os.path.join(out, "surface.npz"), offsets=offsets, **{s: r for s, r in rewards.items()})
    for s in spaces:
        r = rewards[s]
        rough = np.abs(np.diff(r, 2)).mean()
        print(f"{s:17s} reward at offset 0: {r[np.argmin(np.abs(offsets))]:.4g}, range {r.min():.4g} .. "
              f"{r.max():.4g}, mean |second difference| {rough:.3g}")
    print(f"wrote {png}, {svg}, {os.path.join(out, 'surface.rrd')}")
    return EXIT_OK


def _surface_recording(path, problem, weight_index, offsets, rewards):
    import rerun as rr
    import rerun.blueprint as rrb

    from .recording import APP_ID, SPACE_COLORS

    rec = rr.RecordingStream(APP_ID, recording_id=f"surface-{problem}-{weight_index}")
    rec.save(path, default_blueprint=rrb.Blueprint(rrb.TimeSeriesView(origin="/surface", name="Reward surface")))
    idx = [rr.TimeColumn("offset_index", sequence=np.arange(len(offsets)))]
    rec.send_columns("/surface/offset", indexes=idx, columns=rr.Scalars.columns(scalars=offsets))
    for s, r in rewards.items():
        rec.log(f"/surface/reward/{s}", rr.SeriesLines(colors=[SPACE_COLORS.get(s, (128, 128, 128))], names=s),
                static=True)
        rec.send_columns(f"/surface/reward/{s}", indexes=idx, columns=rr.Scalars.columns(scalars=r))
    rec.flush()
    rec.disconnect()


def compare_ik(poses):
    """Approximate (LM, w_pos 1, w_rot 0.001) and exact IK (eps 1e-5, 150 iterations) warm-started along
    ``poses``; the exact IK keeps its last successful joints when it fails. Returns {label: arrays}."""
    import approxik

    robot = approxik.iiwa14()
    out = {}
    solvers = {"approximate IK": approxik.ApproximateIK(robot), "exact IK": approxik.ExactIK(robot)}
    cold = approxik.ApproximateIK(robot, restarts=10)
    q0 = cold.solve(poses[0], np.zeros(robot.n_joints)).q  # the same start for both
    for label, ik in solvers.items():
        q = q0.copy()
        Q, err_p, err_r, failed = [], [], [], []
        for pose in poses:
            res = ik.solve(pose, q)
            if res.success or label == "approximate IK":
                q = res.q
            failed.append(not res.success)
            Q.append(q)
            achieved = robot.forward(q)
            err_p.append(np.linalg.norm(achieved[:3] - pose[:3]))
            err_r.append(2 * np.arccos(min(1.0, abs(float(achieved[3:] @ pose[3:])))))
        Q = np.array(Q)
        out[label] = {"joints": Q, "poses": robot.forward_batch(Q), "position_error": np.array(err_p),
                      "rotation_error": np.array(err_r), "failed": np.array(failed)}
    return out


def compare_ik_main(args, parser):
    from approxik.trajectories import trajectory

    from .analysis import plot_compare_ik

    try:
        poses = trajectory(args.trajectory, args.steps)
    except ValueError as exc:
        return _fail(parser, exc)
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
