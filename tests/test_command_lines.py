"""What every command line shares, without starting processes: one-line errors, exit codes in --help, endpoint and
configuration checks, and output folders that refused starts leave as they were."""
import argparse
import os

import pytest

from coordinator import cli, options, router
from coordinator import main as coordinator_main
from coordinator.experiment import ExperimentConfig
from coordinator.folder import OutputFolderError
from coordinator.service import Coordinator
from protocol.cli import CommandParser, ExitCode, check_endpoint
from protocol.session import ZenohConfigError, read_zenoh_config
from worker import main as worker_main


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "tls/router.lab:7447", "tcp/[::1]:7447",
                                      "udp/10.0.0.1:0", "tcp/127.0.0.1:7447#iface=lo", "unixsock-stream//tmp/z.sock"])
def test_endpoints_that_zenoh_reads(endpoint):
    assert check_endpoint(endpoint) == endpoint


@pytest.mark.parametrize("endpoint,why", [("notaproto/xyz", "unknown protocol 'notaproto'"),
                                          ("tcp/127.0.0.1", "expected tcp/HOST:PORT"),
                                          ("tcp/:7447", "expected tcp/HOST:PORT"),
                                          ("tcp/host:99999", "port in 0..65535"),
                                          ("127.0.0.1:7447", "expected PROTOCOL/HOST:PORT")])
def test_malformed_endpoints_are_named(endpoint, why):
    with pytest.raises(ValueError, match=why):
        check_endpoint(endpoint)


def test_a_malformed_zenoh_configuration_is_one_line_naming_the_file_and_place(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "client", connect: { endpoints: [ "tcp/127.0.0.1:7447" ')
    with pytest.raises(ZenohConfigError) as err:
        read_zenoh_config(str(bad))
    text = str(err.value)
    assert "\n" not in text and str(bad) in text and "line 1, column" in text
    with pytest.raises(ZenohConfigError, match="not found"):
        read_zenoh_config(str(tmp_path / "missing.json5"))


def test_usage_errors_are_one_line_and_exit_2(capsys):
    parser = CommandParser(prog="approxik-x")
    parser.add_argument("--n", type=int)
    with pytest.raises(SystemExit) as exit_:
        parser.parse_args(["--n", "many"])
    assert exit_.value.code == ExitCode.USAGE
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("approxik-x: error: argument --n") and "--help" in err


@pytest.mark.parametrize("make", [lambda: cli.build_parser("all"), coordinator_main.build_parser,
                                  worker_main.build_parser, router.build_parser])
def test_every_command_lists_its_exit_codes(make):
    text = make().format_help()
    assert "exit codes:" in text and "  0 " in text and "  2 " in text


def test_an_option_may_take_a_value_that_starts_with_a_dash():
    args = cli.build_parser("surface").parse_args(["surface", "--problem", "viapoint", "--offsets", "-10:10:5",
                                                   "--run", "1"])
    assert args.offsets == "-10:10:5" and args.run == 1
    with pytest.raises(SystemExit):  # an option without dash_value keeps argparse's rule
        cli.build_parser("surface").parse_args(["surface", "--problem", "viapoint", "--episodes", "-1:2"])


@pytest.mark.parametrize("command,module", [("coordinator", coordinator_main), ("router", router)])
def test_the_service_commands_of_approxik_are_the_console_scripts(command, module):
    # `approxik coordinator ...` parses with the same options as `approxik-coordinator ...` and runs the same code
    extra = ["--problem", "viapoint"] if command == "coordinator" else []
    sub = cli.build_parser(command).parse_args([command, *extra])
    own = module.build_parser()
    assert sub._main.__name__ == f"_{command}_main"
    assert ({a.dest for a in sub._parser._actions} == {a.dest for a in own._actions})
    assert {o for a in sub._parser._actions for o in a.option_strings} == {
        o for a in own._actions for o in a.option_strings}


def test_run_help_lists_problems_spaces_and_exit_codes():
    sub = cli.build_parser("run").parse_args(["run", "--problem", "viapoint"])._parser
    text = sub.format_help()
    for word in ("viapoint", "pouring", "cartesian-approx", "130", "--resume"):
        assert word in text, word
    with pytest.raises(SystemExit):  # without the command named, its options are not built
        cli.build_parser(None).parse_args(["run", "--problem", "viapoint"])


def _run_args(*extra):
    parser = cli.build_parser("run")
    return parser.parse_args(["run", "--problem", "viapoint", *extra])


@pytest.mark.parametrize("flag,value", [("--verify", "nan"), ("--failure-reward", "inf"),
                                        ("--lease-timeout", "nan"), ("--viewer-url", "http://127.0.0.1:9876"),
                                        ("--viewer-url", "rerun+http://:9876/proxy"), ("--space", "polar")])
def test_values_that_are_refused_at_once(flag, value):
    with pytest.raises(SystemExit) as exit_:
        _run_args(flag, value)
    assert exit_.value.code == ExitCode.USAGE


def test_report_thresholds_must_be_finite():
    with pytest.raises(SystemExit):
        cli.build_parser("report").parse_args(["report", "out/x", "--threshold", "nan"])


def test_unknown_settings_name_only_real_settings():
    args = _run_args("--set", "foo=1")
    with pytest.raises(ValueError) as err:
        options.experiment_config(args)
    known = str(err.value).split("known settings are", 1)[1]
    assert "'foo'" in str(err.value) and "'penalty_vel'" in known
    assert "'problem'" not in known and "'space'" not in known


def _listing(path):
    return sorted((os.path.relpath(os.path.join(d, f), path), os.path.getsize(os.path.join(d, f)))
                  for d, _, files in os.walk(path) for f in files)


def test_resume_of_nothing_leaves_no_folder(tmp_path):
    cfg = ExperimentConfig(problem="viapoint", spaces=["joint"], runs=1, episodes=21)
    out = tmp_path / "new" / "deeper"
    with pytest.raises(OutputFolderError, match="no experiment journal"):
        Coordinator(cfg, str(out), resume=True, progress=False)
    assert not (tmp_path / "new").exists()


def test_an_abandoned_start_leaves_the_folder_as_it_was(tmp_path):
    cfg = ExperimentConfig(problem="viapoint", spaces=["joint"], runs=1, episodes=21)
    fresh = tmp_path / "fresh"
    coord = Coordinator(cfg, str(fresh), progress=False, record=True)
    assert (fresh / "checkpoint.journal").exists() and (fresh / "recording.rrd").exists()
    coord.abandon()
    assert not fresh.exists()
    # a folder that held something before keeps exactly that; the same experiment can then start there
    kept = tmp_path / "kept"
    kept.mkdir()
    (kept / "notes.txt").write_text("mine")
    before = _listing(kept)
    coord = Coordinator(cfg, str(kept), progress=False, record=True)
    coord.abandon()
    assert _listing(kept) == before
    again = Coordinator(cfg, str(kept), progress=False)
    assert again.finish(again.run_in_process())["status"] == "done"


def test_an_abandoned_resume_keeps_the_experiment(tmp_path):
    cfg = ExperimentConfig(problem="viapoint", spaces=["joint"], runs=1, episodes=42)
    first = Coordinator(cfg, str(tmp_path), progress=False)
    first.finish(first.run_in_process())
    before = _listing(tmp_path)
    resumed = Coordinator(cfg, str(tmp_path), resume=True, progress=False, record=True)
    resumed.abandon()  # e.g. the router refused the credentials
    assert _listing(tmp_path) == before


def test_the_viewer_of_the_installed_rerun_sdk_is_found():
    from coordinator.recording import viewer_executable

    path = viewer_executable()
    assert path is not None and os.access(path, os.X_OK)


def test_finite_type_names_the_value():
    from protocol.cli import finite_float

    with pytest.raises(argparse.ArgumentTypeError, match="finite"):
        finite_float("nan")


def test_compare_ik_to_an_unwritable_place_is_one_line(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert cli.main(["compare-ik", "--trajectory", "line", "--out", str(blocker / "figure.png")]) == ExitCode.USAGE
    err = capsys.readouterr().err
    assert err.startswith("approxik compare-ik: error:") and err.count("\n") == 1, err


def test_one_run_prints_no_standard_error(tmp_path):
    import io

    cfg = ExperimentConfig(problem="viapoint", spaces=["joint"], runs=1, episodes=21)
    coord = Coordinator(cfg, str(tmp_path), progress=False)
    out = io.StringIO()
    assert options.finish(coord, coord.run_in_process(), out) == ExitCode.OK
    assert "(one run)" in out.getvalue() and "+-" not in out.getvalue()


def test_pybullet_s_banner_is_not_printed():
    import subprocess
    import sys

    from conftest import ROOT, _env

    res = subprocess.run([sys.executable, "-c", "from approxik.problems.pouring import _import_pybullet; "
                          "print(_import_pybullet().DIRECT)"], cwd=ROOT, env=_env(), capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0 and res.stdout.strip() == "2" and "pybullet build time" not in res.stderr, res.stderr


def test_warm_up_says_so_before_it_compiles(monkeypatch):
    from approxik import policies, problems

    told = []
    problems.warm_up(spaces=["joint"], notice=told.append)
    assert told == []  # compiled already: nothing to say
    monkeypatch.setattr(policies, "kernels_compiled", lambda: False)
    problems.warm_up(spaces=["joint"], notice=told.append)
    assert len(told) == 1 and told[0].startswith("first run: compiling the numerical kernels")


_SIGNALS_WHILE_WAITING = """
import os, signal, threading
from protocol.cli import install_stop_handlers

stop = threading.Event()
install_stop_handlers(stop)
with stop._cond:  # a signal lands while the main thread holds the event's lock (inside stop.wait())
    for _ in range(50):  # and more arrive while the first one is handled
        os.kill(os.getpid(), signal.SIGTERM)
    os.kill(os.getpid(), signal.SIGHUP)
print("stopped" if stop.wait(60) else "not stopped", flush=True)
"""


def test_stop_signals_never_deadlock_the_process_they_stop():
    # a router stopped by its parent's death and by a second SIGTERM at once hung in its handler for good
    import subprocess
    import sys

    from conftest import ROOT, _env

    res = subprocess.run([sys.executable, "-c", _SIGNALS_WHILE_WAITING], cwd=ROOT, env=_env(), capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "stopped"


def test_the_science_commands_load_no_service_module(tmp_path):
    # `approxik report` and `approxik compare-ik` need neither Zenoh nor the coordinator's service
    import subprocess
    import sys

    from conftest import ROOT, _env

    code = ("import sys, contextlib, io\n"
            "from coordinator import cli\n"
            "with contextlib.redirect_stderr(io.StringIO()):\n"
            f"    assert cli.main(['report', {str(tmp_path / 'nothing')!r}]) == 2\n"
            f"    assert cli.main(['compare-ik', '--out', {str(tmp_path / 'no' / 'x.png')!r}]) in (0, 2)\n"
            "print(sorted(m for m in ('zenoh', 'coordinator.service', 'coordinator.server', 'coordinator.options')"
            " if m in sys.modules))\n")
    (tmp_path / "no").write_text("a file where compare-ik wants a folder")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=_env(), capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]", res.stdout


def test_robot_prints_the_chain_and_the_moved_tasks(capsys):
    assert cli.main(["robot", "xarm6"]) == ExitCode.OK
    out = capsys.readouterr().out
    assert "xarm6: 6 revolute joints, link_base -> link6" in out and "0.848 x the iiwa 14's" in out
    assert "| joint6 |" in out
    for problem in ("viapoint", "obstacle"):
        assert f"| {problem} | yes (" in out


def test_robot_refuses_what_it_cannot_read_or_reach(tmp_path, capsys):
    assert cli.main(["robot", "ur5"]) == ExitCode.USAGE
    assert "approxik robot: error: Expected ROBOT as one of iiwa14, panda, xarm6" in capsys.readouterr().err
    assert cli.main(["robot", str(tmp_path / "arm.urdf") + ":base:tip"]) == ExitCode.USAGE
    assert "cannot read the URDF" in capsys.readouterr().err
    # a two-link arm 0.5 m long cannot reach the tasks moved to it: named, exit 2
    arm = tmp_path / "arm.urdf"
    arm.write_text("""<robot name="arm"><link name="base"/><link name="l1"/><link name="l2"/><link name="tip"/>
      <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
        <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
      <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0 0 0.1"/>
        <axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
      <joint name="j3" type="revolute"><parent link="l2"/><child link="tip"/><origin xyz="0 0 0.25"/>
        <axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint></robot>""")
    assert cli.main(["robot", f"{arm}:base:tip", "--problem", "viapoint"]) == ExitCode.USAGE
    captured = capsys.readouterr()
    assert "3 revolute joints" in captured.out and "| viapoint | NO (" in captured.out
    assert "out of the robot's reach" in captured.err


def test_log_lines_cannot_be_forged_through_what_peers_send():
    import logging

    from protocol.cli import OneLineFormatter

    record = logging.LogRecord("approxik.coordinator", logging.WARNING, __file__, 1, "malformed %s: %s",
                               ("lease request", "bad\n2026-12-17 00:00:00 approxik ERROR forged\r\x1b[2J"), None)
    line = OneLineFormatter("%(levelname)s %(message)s").format(record)
    assert "\n" not in line and "\r" not in line and "\x1b" not in line
    assert line == "WARNING malformed lease request: bad\\x0a2026-12-17 00:00:00 approxik ERROR forged\\x0d\\x1b[2J"
