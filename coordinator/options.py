"""What ``approxik run`` and ``approxik-coordinator`` share: the experiment options, building the coordinator
from them, and how a run ends (the summary lines and the exit code).

Exit codes (:class:`protocol.cli.ExitCode`): 0 done, 2 bad input (nothing written), 3 done but some episodes failed
every attempt (they are listed in ``summary.json``), 130 stopped by SIGINT/SIGTERM/SIGHUP (checkpoint and partial
outputs written, resume with ``--resume``; stopped before the first episode: the output folder is left as it was),
1 other errors.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

from approxik import SPACES
from approxik.problems import PROBLEMS, definition, warm_up
from approxik.robot import ROBOTS, urdf_section
from protocol.cli import ExitCode, add_log_argument, fail, finite_float, setup_logging

from .cmaes import PRESETS
from .experiment import ExperimentConfig, problem_overrides
from .folder import JOURNAL, OutputFolderError
from .journal import DiskError
from .observers import silence
from .scheduler import Scheduler
from .server import NamespaceBusy, ProblemUnsupported
from .service import Coordinator
from .strategies import EngineFailed, default_engines

__all__ = [
    "EXIT_ERROR",
    "EXIT_FAILED_EPISODES",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "EXIT_USAGE",
    "EXPERIMENT_EXIT_CODES",
    "USAGE",
    "add_cma_argument",
    "add_experiment_arguments",
    "experiment_config",
    "fail",
    "finish",
    "make_coordinator",
    "prepare",
    "robot_option",
    "say",
    "serve_and_finish",
]

EXIT_OK, EXIT_ERROR, EXIT_USAGE = ExitCode.OK, ExitCode.ERROR, ExitCode.USAGE
EXIT_FAILED_EPISODES, EXIT_INTERRUPTED = ExitCode.FAILED_EPISODES, ExitCode.INTERRUPTED
#: The exit codes of a command that runs an experiment.
EXPERIMENT_EXIT_CODES = tuple(ExitCode)
#: The usage line of a command that runs an experiment (the options are listed by --help).
USAGE = "%(prog)s --problem NAME [--space SPACE ...] [--runs R] [--episodes E] [--out DIR] [options]"


def _budgets():
    """"name budget" of every problem that loads here (a broken plug-in is named when it is used)."""
    out = []
    for name in PROBLEMS:
        try:
            out.append(f"{name} {definition(name).budget}")
        except ValueError:
            pass
    return out


def _override(text):
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE (VALUE as JSON), got {text!r}")
    key, value = text.split("=", 1)
    try:
        return key.strip(), json.loads(value)
    except json.JSONDecodeError:
        return key.strip(), value  # a bare string


def add_cma_argument(group):
    """``--cma {reference,pycma}``: the CMA-ES update rules."""
    group.add_argument("--cma", choices=PRESETS, default="reference",
                       help="CMA-ES update rules: 'reference' (the paper's experiments, default) or 'pycma' "
                            "(pycma's own defaults)")


def add_experiment_arguments(parser, embedded=False):
    """The experiment options shared by ``approxik run`` (``embedded``: the workers run on this machine) and
    ``approxik-coordinator``.
    """
    g = parser.add_argument_group("experiment")
    g.add_argument("--problem", required=True, choices=PROBLEMS, metavar="NAME", help=", ".join(PROBLEMS))
    g.add_argument("--space", action="append", dest="spaces", metavar="SPACE", choices=SPACES,
                   help=f"policy space (repeatable; default: all of {', '.join(SPACES)})")
    g.add_argument("--runs", type=int, default=30, help="runs 0..R-1 per space, run r seeded with r (default: 30)")
    g.add_argument("--episodes", type=int, default=None,
                   help="episodes per run (default: the problem's budget: "
                        + ", ".join(_budgets()) + ")")
    g.add_argument("--popsize", type=int, default=21, help="CMA-ES population size (default: 21)")
    add_cma_argument(g)
    g.add_argument("--set", action="append", type=_override, default=[], metavar="KEY=VALUE",
                   help="override a problem setting, VALUE as JSON (e.g. --set penalty_vel=0)")
    g.add_argument("--robot", default=None, metavar="ROBOT",
                   help=f"the robot: a shipped one ({', '.join(ROBOTS)}; default: iiwa14) or FILE.urdf:BASE:TIP, "
                        "a URDF and the links its chain runs between (the URDF travels to the workers)")
    g.add_argument("--fit-task", action="store_true",
                   help="move the task's positions to the robot's reach (viapoint, obstacle: see "
                        "approxik.problems.for_robot); settings given with --set win")
    g.add_argument("--out", default=None, help="output folder (default: out/<problem>)")
    g.add_argument("--resume", action="store_true", help="continue the experiment in --out (its journal)")
    g.add_argument("--resume-if-present", action="store_true",
                   help="continue the experiment in --out if it has one, else start it (for restarting services)")
    g.add_argument("--repair-journal", action="store_true",
                   help="with --resume: if a record in the middle of the journal is damaged, keep a copy of the "
                        "file and continue from the records before the damage")
    g.add_argument("--failure-reward", type=finite_float, default=-1e6,
                   help="reward of an episode that failed --max-attempts times (default: -1e6)")
    g.add_argument("--max-attempts", type=int, default=3, help="attempts per episode (default: 3)")
    s = parser.add_argument_group("scheduling")
    s.add_argument("--lease-timeout", type=finite_float, default=60.0,
                   help="seconds before a silent worker's lease is re-queued (default: 60)")
    s.add_argument("--verify", type=finite_float, default=0.0, metavar="FRACTION",
                   help="share of episodes evaluated again by another worker before they count; a worker whose "
                        "reward differs is no longer trusted (default: 0)")
    s.add_argument("--batch", type=int, default=None,
                   help="tasks per lease (default: adaptive, about 0.3 s of work per lease)")
    engines = 0 if embedded else default_engines()
    default = ("0: the cores are the workers'" if embedded
               else f"one per core beside the serve loop's and the router's, at most 4, here {engines}; 0 with "
                    "--serve-processes")
    s.add_argument("--engines", type=int, default=None,
                   help="processes the CMA-ES runs are sharded over, 0: in the coordinator's process; results do "
                        f"not depend on it (default: {default})")
    s.add_argument("--serve-processes", type=int, default=1, metavar="N",
                   help="processes that serve the namespace, each the leases and the CMA-ES of its share of the "
                        "runs (for a coordinator machine with cores to spare: one serve loop handles about 10,000 "
                        "episodes per second); results do not depend on it (default: 1)")
    parser.set_defaults(_default_engines=engines)
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    r = parser.add_argument_group("recording")
    r.add_argument("--no-recording", action="store_true", help="do not write recording.rrd")
    r.add_argument("--viewer", action="store_true", help="also stream live to a newly spawned Rerun viewer")
    r.add_argument("--viewer-url", metavar="URL", type=_viewer_url,
                   help="also stream live to a running Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    add_log_argument(s)


def _viewer_url(text):
    """A Rerun viewer URL (argparse type): ``rerun+http(s)://HOST:PORT/PATH``."""
    from urllib.parse import urlparse

    try:
        url = urlparse(text)
        port = url.port
    except ValueError:
        url, port = None, None
    if url is None or url.scheme not in ("rerun+http", "rerun+https", "rerun") or not url.hostname or port is None:
        raise argparse.ArgumentTypeError(f"expected a Rerun viewer URL rerun+http://HOST:PORT/proxy, got {text!r}")
    return text


def robot_option(text, what="--robot"):
    """The ``robot`` section of a ``--robot`` value (``what`` names the option in errors): a shipped robot's name or
    ``FILE.urdf:BASE_LINK:TIP_LINK`` (the file is read here; its text travels in the spec). Raises ValueError
    naming what is wrong.
    """
    if text in ROBOTS:
        return text
    path, sep, links = text.partition(":")
    base, sep2, tip = links.partition(":")
    if not (sep and sep2 and path and base and tip) or ":" in tip:
        raise ValueError(f"Expected {what} as one of {', '.join(ROBOTS)} or FILE.urdf:BASE_LINK:TIP_LINK, got "
                         f"{text!r}")
    try:
        return urdf_section(path, base, tip)
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{what}: cannot read the URDF {path}: {exc}") from None


def experiment_config(args):
    """ExperimentConfig from parsed arguments; raises ValueError on bad input."""
    for key, flag in (("problem", "--problem"), ("space", "--space"), ("spaces", "--space")):
        if key in dict(args.set):
            raise ValueError(f"--set {key}=... is not a problem setting; use {flag}")
    if args.out is not None and os.path.exists(args.out) and not os.path.isdir(args.out):
        raise ValueError(f"--out {args.out} is a file; expected a folder (it is created when missing)")
    episodes = args.episodes if args.episodes is not None else definition(args.problem).budget
    overrides = problem_overrides(args.problem, dict(args.set), args.robot, args.fit_task, parse=robot_option,
                                  names=("--robot", "--set robot=..."))
    cfg = ExperimentConfig(problem=args.problem, spaces=args.spaces or list(SPACES),
                           runs=args.runs, episodes=episodes, popsize=args.popsize, overrides=overrides,
                           failure_reward=args.failure_reward, max_attempts=args.max_attempts, cma=args.cma)
    cfg.validate()
    if not (0 < args.lease_timeout <= 7 * 24 * 3600):
        raise ValueError(f"Expected --lease-timeout in (0, 604800] seconds, got {args.lease_timeout}")
    if not (0.0 <= args.verify <= 1.0):
        raise ValueError(f"Expected --verify in [0, 1], got {args.verify}")
    if args.batch is not None and args.batch < 1:
        raise ValueError(f"Expected --batch >= 1, got {args.batch}")
    if not 1 <= args.serve_processes <= 256:
        raise ValueError(f"Expected --serve-processes in [1, 256], got {args.serve_processes}")
    if args.engines is None:  # the serve processes run their runs' CMA-ES themselves
        args.engines = 0 if args.serve_processes > 1 else args._default_engines
    if not 0 <= args.engines <= 256:
        raise ValueError(f"Expected --engines in [0, 256], got {args.engines}")
    if args.engines and args.serve_processes > 1:
        raise ValueError("--serve-processes runs the CMA-ES of each process's runs in that process: give no "
                         "--engines with it")
    return cfg


def make_coordinator(args, cfg):
    """The Coordinator of parsed experiment arguments (resuming with --resume or --resume-if-present)."""
    out = args.out or os.path.join("out", cfg.problem)
    scheduler = Scheduler(max_attempts=cfg.max_attempts, lease_timeout=args.lease_timeout, batch_size=args.batch)
    resume = args.resume or (args.resume_if_present and os.path.exists(os.path.join(out, JOURNAL)))
    return Coordinator(cfg, out, resume=resume, scheduler=scheduler, progress=not args.no_progress,
                       repair_journal=args.repair_journal, verify=args.verify,
                       engines=args.engines, serve_processes=args.serve_processes,
                       record=not args.no_recording, viewer=args.viewer,
                       viewer_url=args.viewer_url)


def finish(coord, status, out=sys.stdout):
    """Write the outputs, print the summary lines; returns the exit code."""
    data = coord.finish(status)
    this = data["this_process"]
    lines = [f"{status}: {data['episodes']} episodes in {data['wall_seconds']:.1f} s "
             f"({data['episodes_per_second']:.0f} episodes/s) -> {coord.out_dir}"]
    if data["processes"] > 1:
        lines[0] += (f" (this process: {this['episodes']} episodes in {this['wall_seconds']:.1f} s, "
                     f"{this['episodes_per_second']:.0f} episodes/s)")
    for space, s in data["spaces"].items():
        last = s["best_so_far"].get(str(coord.config.episodes)) or (list(s["best_so_far"].values()) or [None])[-1]
        if last and s["runs"] > 1:
            lines.append(f"  {space:17s} best-so-far {last['mean']:.4g} +- {last['sem']:.2g} (mean +- s.e.m. over "
                         f"{s['runs']} runs)")
        elif last:
            lines.append(f"  {space:17s} best-so-far {last['mean']:.4g} (one run)")
    failed = data["failed_episodes"]
    if failed:
        lines.append(f"  {len(failed)} episode(s) failed every attempt and got --failure-reward "
                     f"{coord.config.failure_reward if hasattr(coord.config, 'failure_reward') else ''} "
                     f"(listed in summary.json)")
    say("\n".join(lines), out)
    if status != "done":
        return EXIT_INTERRUPTED
    return EXIT_FAILED_EPISODES if failed else EXIT_OK


def say(text, out=None):
    """Print a line to ``out`` (stdout); a closed pipe (``| head``, a killed ``| tee``) is not an error."""
    out = sys.stdout if out is None else out
    try:
        print(text, file=out, flush=True)
    except OSError:
        silence(out)


def prepare(parser, args):
    """Logging, the ExperimentConfig and the Coordinator from parsed arguments; bad input ends the process with exit
    code 2 and one line naming it.
    """
    setup_logging(parser, args.log_level)
    try:
        cfg = experiment_config(args)
        # compiled (or loaded) here, once, before the workers start: they then load them from the cache
        warm_up(spaces=cfg.spaces, notice=lambda text: say(f"{parser.prog}: {text}", sys.stderr))
        return cfg, make_coordinator(args, cfg)
    except (ValueError, OutputFolderError, OSError) as exc:  # OSError: e.g. --out not writable
        raise SystemExit(fail(parser, exc)) from None


def serve_and_finish(parser, coord, serve):
    """Run ``serve()`` and write the outputs; the service's own failures end with one clear line. A coordinator
    stopped before the first episode (or refused because another one serves the namespace) leaves the output folder
    as it was, so that the same command starts afresh later.
    """
    try:
        status = serve()
    except NamespaceBusy as exc:
        coord.abandon()
        return fail(parser, exc)
    except ProblemUnsupported as exc:
        if coord.give_up():
            return fail(parser, f"{exc}; {coord.out_dir} is as it was")
        return fail(parser, f"{exc}, then run the same command with --resume (every completed generation is in "
                            f"{coord.journal_path})")
    except DiskError as exc:
        coord.release()
        print(f"{parser.prog}: error: {exc}. Every completed generation is in {coord.journal_path}: fix the disk "
              "and run the same command with --resume to continue.", file=sys.stderr)
        return EXIT_ERROR
    except EngineFailed as exc:
        coord.release()
        print(f"{parser.prog}: error: {exc}. Every completed generation is in {coord.journal_path}: run the same "
              "command with --resume to continue (with any --engines).", file=sys.stderr)
        return EXIT_ERROR
    if status != "done" and coord.engine.episodes_this_process == 0:
        coord.abandon()
        say(f"{parser.prog}: stopped before the first episode; {coord.out_dir} is as it was", sys.stderr)
        return EXIT_INTERRUPTED
    return finish(coord, status)


