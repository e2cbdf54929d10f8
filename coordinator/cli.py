"""Command line: ``approxik run`` (embedded router + workers + coordinator), ``approxik-coordinator``,
``approxik-router``.

Exit codes: 0 done, 2 bad input (nothing written), 3 done but some episodes failed every attempt (they are listed
in ``summary.json``), 130 interrupted by SIGINT/SIGTERM (checkpoint and partial outputs written, resume with
``--resume``), 1 other errors.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import socket
import subprocess
import sys
import threading
import time
import uuid

from protocol import Keys, check_namespace
from protocol.cli import add_log_argument, setup_logging
from protocol.session import (
    SessionInterrupted,
    SessionRefused,
    add_zenoh_arguments,
    open_session_waiting,
    zenoh_config,
)

from .cmaes import PRESETS
from .experiment import DEFAULT_EPISODES, ExperimentConfig
from .scheduler import Scheduler
from .journal import DiskError
from .observers import silence
from .service import JOURNAL, Coordinator, NamespaceBusy, OutputFolderError
from protocol.cli import install_stop_handlers as install_signal_handlers

__all__ = ["main", "coordinator_main", "router_main"]

log = logging.getLogger("approxik")

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_FAILED_EPISODES, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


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


def add_experiment_arguments(parser):
    """The experiment options shared by ``approxik run`` and ``approxik-coordinator``."""
    g = parser.add_argument_group("experiment")
    g.add_argument("--problem", required=True, choices=("viapoint", "obstacle", "pendulum", "pouring"),
                   help="viapoint, obstacle, pendulum or pouring")
    g.add_argument("--space", action="append", dest="spaces", metavar="SPACE",
                   help="policy space (repeatable; default: joint, cartesian-approx, cartesian-exact)")
    g.add_argument("--runs", type=int, default=30, help="runs 0..R-1 per space, run r seeded with r (default: 30)")
    g.add_argument("--episodes", type=int, default=None,
                   help="episodes per run (default: the problem's budget: viapoint 2000, obstacle 2000, pendulum "
                        "600, pouring 300)")
    g.add_argument("--popsize", type=int, default=21, help="CMA-ES population size (default: 21)")
    add_cma_argument(g)
    g.add_argument("--set", action="append", type=_override, default=[], metavar="KEY=VALUE",
                   help="override a problem setting, VALUE as JSON (e.g. --set penalty_vel=0)")
    g.add_argument("--out", default=None, help="output folder (default: out/<problem>)")
    g.add_argument("--resume", action="store_true", help="continue the experiment in --out")
    g.add_argument("--resume-if-present", action="store_true",
                   help="continue the experiment in --out if it has one, else start it (for restarting services)")
    g.add_argument("--repair-journal", action="store_true",
                   help="with --resume: if a record in the middle of the journal is damaged, keep a copy of the "
                        "file and continue from the records before the damage")
    g.add_argument("--failure-reward", type=float, default=-1e6,
                   help="reward of an episode that failed --max-attempts times (default: -1e6)")
    g.add_argument("--max-attempts", type=int, default=3, help="attempts per episode (default: 3)")
    s = parser.add_argument_group("scheduling")
    s.add_argument("--lease-timeout", type=float, default=60.0,
                   help="seconds before a silent worker's lease is re-queued (default: 60)")
    s.add_argument("--verify", type=float, default=0.0, metavar="FRACTION",
                   help="share of episodes evaluated again by another worker before they count; a worker whose "
                        "reward differs is no longer trusted (default: 0)")
    s.add_argument("--batch", type=int, default=None,
                   help="tasks per lease (default: adaptive, about 0.1 s of work per lease)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    r = parser.add_argument_group("recording")
    r.add_argument("--no-recording", action="store_true", help="do not write recording.rrd")
    r.add_argument("--viewer", action="store_true", help="also stream live to a newly spawned Rerun viewer")
    r.add_argument("--viewer-url", metavar="URL",
                   help="also stream live to a running Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    add_log_argument(s)


def experiment_config(args):
    """ExperimentConfig from parsed arguments; raises ValueError on bad input."""
    for key, flag in (("problem", "--problem"), ("space", "--space"), ("spaces", "--space")):
        if key in dict(args.set):
            raise ValueError(f"--set {key}=... is not a problem setting; use {flag}")
    if args.out is not None and os.path.exists(args.out) and not os.path.isdir(args.out):
        raise ValueError(f"--out {args.out} is a file; expected a folder (it is created when missing)")
    episodes = args.episodes if args.episodes is not None else DEFAULT_EPISODES.get(args.problem, 2000)
    cfg = ExperimentConfig(problem=args.problem, spaces=args.spaces or ["joint", "cartesian-approx", "cartesian-exact"],
                           runs=args.runs, episodes=episodes, popsize=args.popsize, overrides=dict(args.set),
                           failure_reward=args.failure_reward, max_attempts=args.max_attempts, cma=args.cma)
    cfg.validate()
    if not (0 < args.lease_timeout <= 7 * 24 * 3600):
        raise ValueError(f"Expected --lease-timeout in (0, 604800] seconds, got {args.lease_timeout}")
    if not (0.0 <= args.verify <= 1.0):
        raise ValueError(f"Expected --verify in [0, 1], got {args.verify}")
    if args.batch is not None and args.batch < 1:
        raise ValueError(f"Expected --batch >= 1, got {args.batch}")
    return cfg


def _make_coordinator(args, cfg):
    out = args.out or os.path.join("out", cfg.problem)
    scheduler = Scheduler(max_attempts=cfg.max_attempts, lease_timeout=args.lease_timeout, batch_size=args.batch)
    resume = args.resume or (args.resume_if_present and os.path.exists(os.path.join(out, JOURNAL)))
    return Coordinator(cfg, out, resume=resume, scheduler=scheduler, progress=not args.no_progress,
                       repair_journal=args.repair_journal, verify=args.verify,
                       record=not args.no_recording, viewer=args.viewer, viewer_url=args.viewer_url)


def _finish(coord, status, out=sys.stdout):
    data = coord.finish(status)
    this = data["this_process"]
    lines = [f"{status}: {data['episodes']} episodes in {data['wall_seconds']:.1f} s "
             f"({data['episodes_per_second']:.0f} episodes/s) -> {coord.out_dir}"]
    if data["processes"] > 1:
        lines[0] += (f" (this process: {this['episodes']} episodes in {this['wall_seconds']:.1f} s, "
                     f"{this['episodes_per_second']:.0f} episodes/s)")
    for space, s in data["spaces"].items():
        last = s["best_so_far"].get(str(coord.config.episodes)) or (list(s["best_so_far"].values()) or [None])[-1]
        if last:
            lines.append(f"  {space:17s} best-so-far {last['mean']:.4g} +- {last['sem']:.2g} (mean +- s.e.m. over "
                         f"{s['runs']} runs)")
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


def _prepare(parser, args):
    setup_logging(parser, args.log_level)
    from approxik.policies import kernels_compiled

    first_run = not kernels_compiled()
    try:
        cfg = experiment_config(args)
        if first_run:
            say(f"{parser.prog}: first run: compiling the numerical kernels (about a minute, once per "
                "installation)", sys.stderr)
        return cfg, _make_coordinator(args, cfg)
    except (ValueError, OutputFolderError) as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)
    except OSError as exc:  # e.g. --out not writable
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


# --- approxik-coordinator ----------------------------------------------------------------------------------------------
def coordinator_main(argv=None):
    """Run an experiment whose rollouts are done by ``approxik-worker`` processes connected to a router."""
    parser = argparse.ArgumentParser(prog="approxik-coordinator",
                                     description="Run an experiment whose rollouts are done by approxik-worker "
                                                 "processes connected to a router.")
    add_zenoh_arguments(parser, "client", "tcp/127.0.0.1:7447")
    add_experiment_arguments(parser)
    args = parser.parse_args(argv)
    try:
        keys = Keys(args.namespace)
    except ValueError as exc:
        parser.error(str(exc))
    cfg, coord = _prepare(parser, args)
    install_signal_handlers(coord.stop_requested)
    try:
        session = open_session_waiting("client", args, coord.stop_requested, prog=parser.prog)
    except FileNotFoundError as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except SessionInterrupted:
        return _finish(coord, "interrupted")
    except SessionRefused as exc:
        coord.release()
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return _serve_and_finish(parser, coord, lambda: _serve_session(coord, session, keys))


def _serve_session(coord, session, keys):
    with session:
        return coord.serve(session, keys)


def _serve_and_finish(parser, coord, serve):
    """Run ``serve()`` and write the outputs; the service's own failures end with one clear line."""
    try:
        return _finish(coord, serve())
    except NamespaceBusy as exc:
        coord.release()
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except DiskError as exc:
        coord.release()
        print(f"{parser.prog}: error: {exc}. Every completed generation is in {coord.journal_path}: fix the disk "
              "and run the same command with --resume to continue.", file=sys.stderr)
        return EXIT_ERROR


# --- approxik run ------------------------------------------------------------------------------------------------------
def free_port():
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_router(port, timeout=20.0):
    cmd = [sys.executable, "-m", "coordinator.router", "--listen", f"tcp/127.0.0.1:{port}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True, text=True)
    line = []
    reader = threading.Thread(target=lambda: line.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout)
    if not line or "listening" not in line[0]:
        proc.kill()
        err = proc.stderr.read() if proc.poll() is not None else ""
        raise RuntimeError(f"the Zenoh router did not start on port {port}: {err.strip()}")
    return proc


def _start_workers(n, endpoint, namespace, log_level):
    procs = []
    for i in range(n):
        cmd = [sys.executable, "-m", "worker", "--connect", endpoint, "--namespace", namespace,
               "--id", f"{namespace}-w{i}", "--log-level", log_level]
        procs.append(subprocess.Popen(cmd, start_new_session=True))
    return procs


def _stop(procs, timeout=10.0):
    for p in procs:
        if p.poll() is None:
            p.terminate()
    deadline = time.monotonic() + timeout
    for p in procs:
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def run_embedded(coord, workers, log_level="WARNING"):
    """Evaluate ``coord``'s job on this machine: in-process (``workers == 0``) or through a router on a free
    loopback port and ``workers`` worker processes, all shut down at the end. Returns the status."""
    if workers == 0:
        return coord.run_in_process()
    namespace = check_namespace(f"run-{uuid.uuid4().hex[:8]}")
    router = None
    procs = []
    try:
        for attempt in range(3):
            port = free_port()
            try:
                router = _start_router(port)
                break
            except RuntimeError:
                if attempt == 2:
                    raise
        endpoint = f"tcp/127.0.0.1:{port}"
        procs = _start_workers(workers, endpoint, namespace, log_level)
        import zenoh

        with zenoh.open(zenoh_config("client", [endpoint])) as session:
            return coord.serve(session, Keys(namespace))
    finally:
        _stop(procs)
        if router is not None:
            _stop([router])


def run_main(args, parser):
    cfg, coord = _prepare(parser, args)
    install_signal_handlers(coord.stop_requested)
    return _serve_and_finish(parser, coord, lambda: run_embedded(coord, args.workers, args.log_level))


def main(argv=None):
    """approxik: experiments, recordings and analysis."""
    parser = argparse.ArgumentParser(prog="approxik", description=main.__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run an experiment on this machine (router and workers started for you)",
                         description="Run an experiment: a Zenoh router on a free loopback port, N worker "
                                     "processes and the coordinator; everything is shut down at the end.")
    add_experiment_arguments(run)
    run.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                     help="worker processes (default: one per core; 0 evaluates in this process)")
    rep = sub.add_parser("report", help="learning-curve figure (PNG + SVG) and Markdown table of an output folder")
    rep.add_argument("output_dir")
    rep.add_argument("--out", help="figure path (default: OUTPUT_DIR/learning_curves.png; an SVG is written too)")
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
        return router_main(argv[1:])
    args = parser.parse_args(argv)
    if args.command == "run":
        if args.workers < 0:
            run.error(f"--workers must be >= 0, got {args.workers}")
        return run_main(args, run)
    from . import commands

    if args.command == "report":
        return commands.report_main(args, rep)
    if args.command == "surface":
        return commands.surface_main(args, srf)
    if args.command == "compare-ik":
        return commands.compare_ik_main(args, cik)
    return EXIT_USAGE  # pragma: no cover


def router_main(argv=None):
    from .router import main as _router

    return _router(argv)


if __name__ == "__main__":
    sys.exit(main())
