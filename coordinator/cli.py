"""``approxik``: experiments on this machine (``run``), reward surfaces (``surface``), reports (``report``), IK
comparisons (``compare-ik``); ``approxik coordinator`` and ``approxik router`` are ``approxik-coordinator`` and
``approxik-router``. Exit codes: :class:`protocol.cli.ExitCode`.

Only the options of the command given are built (and only its modules imported), so that ``approxik --help`` and
every command's ``--help`` answer at once.
"""
from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from typing import Callable

from protocol.cli import (
    CommandParser,
    ExitCode,
    add_log_argument,
    exit_codes_epilog,
    fail,
    finite_float,
    setup_logging,
)

__all__ = ["Command", "build_parser", "main"]


def _run_options(run):
    from .options import add_experiment_arguments

    add_experiment_arguments(run, embedded=True)
    run.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                     help=f"worker processes (default: one per core, here {os.cpu_count() or 1}; 0 evaluates in "
                          "this process)")


def _report_options(rep):
    rep.add_argument("output_dir", nargs="+",
                     help="an output folder; several: one table and figure of all of them (study.md)")
    rep.add_argument("--out", help="figure path (default: OUTPUT_DIR/learning_curves.png, for several folders "
                                   "study_learning_curves.png in their common parent; an SVG is written too)")
    rep.add_argument("--threshold", type=finite_float, action="append", dest="thresholds", metavar="REWARD",
                     help="reward threshold for 'median episodes to reach' (repeatable; default per problem)")


def _surface_options(srf):
    from approxik import PROBLEMS, SPACES

    from .options import add_cma_argument

    srf.add_argument("--problem", required=True, choices=PROBLEMS, metavar="NAME", help=", ".join(PROBLEMS))
    srf.add_argument("--space", action="append", dest="spaces", metavar="SPACE", choices=SPACES,
                     help=f"policy space (repeatable; default: all of {', '.join(SPACES)})")
    srf.add_argument("--weight-index", type=int, default=50, help="the swept weight (default: 50)")
    srf.add_argument("--offsets", default="-3000:3000:101", dash_value=True,
                     help="START:STOP:NUM (default: -3000:3000:101)")
    srf.add_argument("--episodes", type=int, default=1000, help="learning episodes before the sweep (default: 1000)")
    srf.add_argument("--run", type=int, default=0, help="the CMA-ES run (seed) that learns (default: 0)")
    add_cma_argument(srf)
    srf.add_argument("--out", default=None, help="output folder (default: out/surface-<problem>)")
    srf.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                     help=f"worker processes (default: one per core, here {os.cpu_count() or 1}; 0: in-process)")
    srf.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_log_argument(srf)


def _compare_ik_options(cik):
    from approxik.trajectories import TRAJECTORIES

    cik.add_argument("--trajectory", default="spiral", choices=TRAJECTORIES,
                     help=f"{', '.join(TRAJECTORIES)} (default: spiral)")
    cik.add_argument("--steps", type=int, default=None, help="waypoints (default: the trajectory's own)")
    cik.add_argument("--out", default=None, help="figure path (default: out/compare-ik-<trajectory>.png)")


def _robot_options(p):
    p.add_argument("robot", metavar="ROBOT",
                   help="a shipped robot (iiwa14, panda, xarm6) or FILE.urdf:BASE_LINK:TIP_LINK")
    p.add_argument("--problem", action="append", dest="problems", metavar="NAME",
                   help="a problem to move to the robot's reach and check (repeatable; default: every problem "
                        "that moves)")


def _credential_options(p):
    p.add_argument("--cluster-key", metavar="FILE", required=True,
                   help="the cluster key file (with --new: written, readable by its owner only)")
    p.add_argument("--new", action="store_true", help="write a new cluster key to the --cluster-key file")
    p.add_argument("identities", nargs="*", metavar="IDENTITY",
                   help="worker identities to issue credentials for (letters, digits, '_', '.', '-')")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="write each credential to DIR/IDENTITY.credential (mode 0600) instead of printing it")


def _coordinator_options(p):
    from .main import add_arguments

    add_arguments(p)


def _router_options(p):
    from .router import add_arguments

    add_arguments(p)


def _coordinator_main(args, parser):
    from .main import run

    return run(args, parser)


def _router_main(args, parser):
    from .router import run

    return run(args, parser)


@dataclass(frozen=True)
class Command:
    """One ``approxik`` command: its help line, description, options, exit codes and what runs it."""

    help: str
    options: Callable
    main: Callable
    codes: tuple  # empty: those of ``meanings``
    description: str | None = None
    usage: str | None = None
    meanings: dict | None = None  # the command's own words for some exit codes


def _commands():
    # the router's module is light (protocol only); the coordinator's description is repeated here because its
    # module loads the science
    from .router import DESCRIPTION as ROUTER
    from .router import EXIT_CODES as ROUTER_CODES

    usage = "%(prog)s --problem NAME [options]"
    return {
        "run": Command("run an experiment on this machine (router and workers started for you)", _run_options,
                       run_main, tuple(ExitCode), "Run an experiment: a Zenoh router on a free loopback port, N "
                       "worker processes and the coordinator; everything is shut down at the end.", usage),
        "report": Command("learning-curve figure (PNG + SVG) and Markdown table of an output folder, or the "
                          "comparison of several (a study)", _report_options, report_main,
                          (ExitCode.OK, ExitCode.USAGE)),
        "surface": Command("the paper's reward-surface figure (g): learn, then sweep one weight", _surface_options,
                           surface_main, (ExitCode.OK, ExitCode.USAGE, ExitCode.INTERRUPTED)),
        "compare-ik": Command("approximate vs exact IK along a built-in trajectory (a figure)", _compare_ik_options,
                              compare_ik_main, (ExitCode.OK, ExitCode.USAGE)),
        "robot": Command("check a robot: its chain, its reach, and the paper's tasks moved to it (--fit-task)",
                         _robot_options, robot_main, (ExitCode.OK, ExitCode.USAGE),
                         "Read a robot (a shipped one or a URDF chain), print its joints, limits, shoulder and "
                         "reach, and for each task that moves to another robot whether the moved start and goal are "
                         "reached and what the search's first episode returns in every policy space. Exit 2 when "
                         "the robot cannot be read or a moved start or goal is out of reach."),
        "credential": Command("a cluster key (--new) and worker credentials of it", _credential_options,
                              credential_main, (ExitCode.OK, ExitCode.USAGE),
                              "Write a new cluster key (--new) and issue worker credentials of it. The coordinator "
                              "gets the key (approxik-coordinator --cluster-key FILE), each worker its own "
                              "credential (approxik-worker --credential FILE): the worker's identity then cannot be "
                              "made up and its replies cannot be forged. A credential is printed as "
                              "IDENTITY:KEY, one per line, unless --out is given."),
        "coordinator": Command("the coordinator alone (same as approxik-coordinator)", _coordinator_options,
                               _coordinator_main, tuple(ExitCode), "Run an experiment whose rollouts are done by "
                               "approxik-worker processes connected to a router.", usage),
        "router": Command("a Zenoh router (same as approxik-router)", _router_options, _router_main, (), ROUTER,
                          meanings=ROUTER_CODES),
    }


def build_parser(command=None):
    """The command line of ``approxik``; only ``command``'s options are added (all of them with "all")."""
    parser = CommandParser(prog="approxik", description="approxik: experiments, recordings and analysis.",
                           epilog=exit_codes_epilog(*ExitCode))
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, c in _commands().items():
        p = sub.add_parser(name, help=c.help, description=c.description or c.help[0].upper() + c.help[1:],
                           epilog=exit_codes_epilog(*c.codes, meanings=c.meanings), usage=c.usage)
        p.set_defaults(_parser=p, _main=c.main)  # the subcommand's errors name it: "approxik run: error: ..."
        if command in (name, "all"):
            c.options(p)
    return parser


def main(argv=None):
    """approxik: experiments, recordings and analysis."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv[0] if argv else None)
    args = parser.parse_args(argv)
    return args._main(args, args._parser)


def run_main(args, parser):
    """``approxik run``: an experiment on this machine (router and workers started for it)."""
    from protocol.cli import install_stop_handlers

    if args.workers < 0:
        parser.error(f"--workers must be >= 0, got {args.workers}")
    if args.workers == 0 and args.serve_processes > 1:
        parser.error("--serve-processes serves workers: give --workers > 0 with it (--workers 0 evaluates in this "
                     "process)")

    from .launcher import run_embedded
    from .options import prepare, serve_and_finish

    _, coord = prepare(parser, args)
    install_stop_handlers(coord.stop_requested)
    return serve_and_finish(parser, coord, lambda: run_embedded(coord, args.workers, args.log_level))


def credential_main(args, parser):
    """``approxik credential``: a cluster key and worker credentials."""
    from protocol.auth import Credential, read_cluster_key, write_cluster_key, write_credential

    try:
        if args.new:
            try:
                key = write_cluster_key(args.cluster_key)
            except FileExistsError:
                raise ValueError(f"{args.cluster_key} exists: a new cluster key goes to a new file") from None
            print(f"wrote a new cluster key to {args.cluster_key}", file=sys.stderr)
        else:
            key = read_cluster_key(args.cluster_key)
        credentials = [Credential.issue(key, identity) for identity in args.identities]
        if args.out is not None:
            os.makedirs(args.out, mode=0o700, exist_ok=True)
    except (OSError, ValueError) as exc:
        return fail(parser, exc)
    for c in credentials:
        if args.out is None:
            print(c.text())
            continue
        path = os.path.join(args.out, f"{c.identity}.credential")
        write_credential(path, c)
        print(f"wrote {path}", file=sys.stderr)
    return ExitCode.OK


def report_main(args, parser):
    """``approxik report``: the learning-curve figure and the Markdown table of an output folder (or of several)."""
    from approxik.analysis import report, study_report


    try:
        if len(args.output_dir) == 1:
            png, svg, md, text = report(args.output_dir[0], args.out, args.thresholds)
        else:
            png, svg, md, text = study_report(args.output_dir, args.out, args.thresholds)
    except (OSError, ValueError, KeyError, TypeError, IndexError) as exc:  # whatever a damaged folder holds
        return fail(parser, f"cannot report {', '.join(args.output_dir)}: {type(exc).__name__}: {exc}"
                    if not isinstance(exc, (OSError, ValueError)) else exc)
    print(text)
    print(f"wrote {png}, {svg}, {md}")
    return ExitCode.OK


def _coordinator(cfg, out, job=None, progress=True, record=False):
    from .folder import JOURNAL
    from .service import Coordinator

    resume = os.path.exists(os.path.join(out, JOURNAL))
    return Coordinator(cfg, out, resume=resume, progress=progress, record=record, job=job)


def _run(coord, args):
    """Run a coordinator's job on this machine and write its outputs; True when it finished."""
    from protocol.cli import install_stop_handlers

    from .launcher import run_embedded

    install_stop_handlers(coord.stop_requested)
    status = run_embedded(coord, args.workers, args.log_level)
    coord.finish(status)
    return status == "done"


def surface_main(args, parser):
    """``approxik surface``: learn ``--episodes`` episodes (run ``--run``), keep the best policy of every space,
    sweep one weight.
    """
    import numpy as np

    import approxik
    from approxik.analysis import plot_surface
    from approxik.problems import warm_up

    from .experiment import ExperimentConfig
    from .folder import OutputFolderError
    from .journal import atomic_write
    from .recording import write_surface
    from .sweep import Sweep, SweepConfig, parse_offsets

    setup_logging(parser, args.log_level)
    spaces = args.spaces or list(approxik.SPACES)
    out = args.out or os.path.join("out", f"surface-{args.problem}")
    try:
        offsets = parse_offsets(args.offsets)
        if args.workers < 0:
            raise ValueError(f"--workers must be >= 0, got {args.workers}")
        if args.run < 0:
            raise ValueError(f"--run must be >= 0, got {args.run}")
        learn_cfg = ExperimentConfig(problem=args.problem, spaces=spaces, runs=args.run + 1,
                                     episodes=args.episodes, cma=args.cma).validate()
        warm_up(spaces=spaces)  # before the workers start: they load the compiled kernels
        for s in spaces:  # checked before the learning phase, not after it
            n = approxik.make_problem(args.problem, s).n_weights
            if not 0 <= args.weight_index < n:
                raise ValueError(f"Expected --weight-index in [0, {n - 1}] for {s}, got {args.weight_index}")
        learn = _coordinator(learn_cfg, os.path.join(out, "learn"), progress=not args.no_progress)
    except (ValueError, OutputFolderError, OSError) as exc:
        return fail(parser, exc)
    if not _run(learn, args):
        return ExitCode.INTERRUPTED
    base = {s: learn.experiment.runs[(s, args.run)].best_weights.tolist() for s in spaces}
    try:
        sweep_cfg = SweepConfig(problem=args.problem, spaces=spaces, weight_index=args.weight_index,
                                offsets=offsets.tolist(), base_weights=base)
        sweep = Sweep(sweep_cfg)
        # one folder per sweep, so that other weights or offsets can be swept after the same learning phase
        sweep_dir = os.path.join(out, f"sweep-w{args.weight_index}-{sweep.id.removeprefix('sweep-')[:8]}")
        coord = _coordinator(sweep_cfg, sweep_dir, job=sweep, progress=not args.no_progress)
    except (ValueError, OutputFolderError, OSError) as exc:
        return fail(parser, exc)
    if not _run(coord, args):
        return ExitCode.INTERRUPTED
    rewards = {s: np.array(sweep.runs[(s, 0)].rewards) for s in spaces}
    # the numbers first: a figure that cannot be drawn loses nothing
    import io

    buf = io.BytesIO()
    np.savez(buf, offsets=offsets, **{s: r for s, r in rewards.items()})
    atomic_write(os.path.join(out, "surface.npz"), buf.getvalue())
    write_surface(os.path.join(out, "surface.rrd"), args.problem, args.weight_index, offsets, rewards)
    png, svg = plot_surface(args.problem, args.weight_index, offsets, rewards, os.path.join(out, "surface.png"))
    for s in spaces:
        r = rewards[s]
        rough = np.abs(np.diff(r, 2)).mean()
        print(f"{s:17s} reward at offset 0: {r[np.argmin(np.abs(offsets))]:.4g}, range {r.min():.4g} .. "
              f"{r.max():.4g}, mean |second difference| {rough:.3g}")
    print(f"wrote {os.path.join(out, 'surface.npz')}, {png}, {svg}, {os.path.join(out, 'surface.rrd')}")
    return ExitCode.OK


def robot_main(args, parser):
    """``approxik robot``: a robot's chain and reach, and the paper's tasks moved to it."""
    import numpy as np

    from approxik import SPACES
    from approxik.problems import PROBLEMS, for_robot, make_problem, shoulder_and_reach
    from approxik.robot import iiwa14, robot_from_section

    from .options import robot_option

    try:
        section = robot_option(args.robot, "ROBOT")
        robot = robot_from_section(section)
        names = args.problems or [n for n in PROBLEMS if _moves(n)]
        for name in names:
            if not _moves(name):
                raise ValueError(f"Problem {name!r} does not define how its task moves to another robot")
    except ValueError as exc:
        return fail(parser, exc)
    shoulder, reach = shoulder_and_reach(robot)
    _, reach_iiwa = shoulder_and_reach(iiwa14())
    print(f"{args.robot}: {robot.n_joints} revolute joints, {robot.base_link} -> {robot.tip_link}; shoulder at "
          f"{np.round(shoulder, 3).tolist()} m, reach {reach:.3f} m ({reach / reach_iiwa:.3f} x the iiwa 14's)")
    print("\n| joint | lower [rad] | upper [rad] |\n|---|---|---|")
    for joint, lo, hi in zip(robot.joint_names, robot.lower, robot.upper):
        print(f"| {joint} | {lo:.3f} | {hi:.3f} |")
    print("\n| problem | start reached (error m) | goal reached (error m) | "
          + " | ".join(f"first episode, {s}" for s in SPACES) + " |")
    print("|---|---|---|" + "---|" * len(SPACES))
    unreached = False
    for name in names:
        overrides = for_robot(name, section)
        cells = []
        for space in SPACES:
            p = make_problem(name, space, **overrides)
            cells.append(f"{p.evaluate(p.initial_weights):.4g}")
        start = p.start
        errors = [float(np.linalg.norm(robot.forward(q)[:3] - x[:3]))
                  for q, x in ((start.joint_start, start.x0), (start.joint_goal, start.goal))]
        unreached |= max(errors) > 1e-3
        print(f"| {name} | " + " | ".join(f"{'yes' if e <= 1e-3 else 'NO'} ({e:.1e})" for e in errors) + " | "
              + " | ".join(cells) + " |")
    if unreached:
        return fail(parser, "a moved start or goal is out of the robot's reach (the exact IK did not reach it)")
    return ExitCode.OK


def _moves(name):
    """Whether problem ``name`` loads here and declares how its task moves to another robot."""
    from approxik.problems import definition

    try:
        return definition(name).rescale is not None
    except ValueError:
        return False


def compare_ik_main(args, parser):
    """``approxik compare-ik``: approximate vs exact IK along a built-in trajectory (a figure and a table)."""
    import numpy as np

    from approxik.analysis import plot_compare_ik
    from approxik.ik_comparison import compare_ik
    from approxik.trajectories import trajectory


    path = args.out or os.path.join("out", f"compare-ik-{args.trajectory}.png")
    try:
        poses = trajectory(args.trajectory, args.steps)
        folder = os.path.dirname(os.path.abspath(path))
        os.makedirs(folder, exist_ok=True)
        if not os.access(folder, os.W_OK):
            raise PermissionError(f"--out {path}: cannot write in {folder}")
    except (ValueError, OSError) as exc:
        return fail(parser, exc)
    results = compare_ik(poses)
    try:
        png, svg = plot_compare_ik(args.trajectory, poses, results, path)
    except OSError as exc:
        return fail(parser, f"--out {path}: {exc}")
    print(f"| {args.trajectory} ({len(poses)} waypoints) | mean position error (m) | max (m) | mean rotation error "
          "(rad) | not reached | largest joint step (rad) |")
    print("|---|---|---|---|---|---|")
    for label, r in results.items():
        step = np.abs(np.diff(r["joints"], axis=0)).max()
        print(f"| {label} | {r['position_error'].mean():.4f} | {r['position_error'].max():.4f} | "
              f"{r['rotation_error'].mean():.4f} | {100 * r['failed'].mean():.0f} % | {step:.3f} |")
    print(f"wrote {png}, {svg}")
    return ExitCode.OK


if __name__ == "__main__":
    sys.exit(main())
