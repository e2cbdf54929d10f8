"""Command-line behaviour a new user meets: waiting for a router, interrupts, bad input."""
import signal
import subprocess
import sys
import threading

import pytest
from conftest import ROOT, _env, free_port

pytestmark = pytest.mark.slow


def _lines_until(proc, needle, timeout):
    """Read ``proc.stderr`` lines until one contains ``needle`` (or ``timeout`` s pass); returns what was read."""
    seen = []
    found = threading.Event()

    def reader():
        for line in proc.stderr:
            seen.append(line)
            if needle in line:
                found.set()
                return

    threading.Thread(target=reader, daemon=True).start()
    found.wait(timeout)
    return found.is_set(), seen


@pytest.mark.parametrize("role", ["worker", "coordinator"])
def test_waits_for_a_router_visibly_and_honours_sigterm(tmp_path, role):
    port = free_port()  # nothing listens here
    if role == "worker":
        cmd = [sys.executable, "-m", "worker"]
    else:  # approxik-coordinator
        cmd = [sys.executable, "-m", "coordinator", "coordinator", "--problem", "viapoint", "--runs", "1",
               "--episodes", "21", "--no-progress", "--out", str(tmp_path / "out")]
    cmd += ["--connect", f"tcp/127.0.0.1:{port}"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
                            text=True, start_new_session=True)
    try:
        found, seen = _lines_until(proc, f"waiting for a router at tcp/127.0.0.1:{port}", timeout=120)
        assert found, seen
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 130
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_interrupt_with_a_closed_pipe_still_writes_the_outputs(tmp_path):
    # `approxik run ... 2>&1 | tee log` and Ctrl-C: tee dies first, so stdout and stderr are a closed pipe
    out = tmp_path / "o"
    cmd = [sys.executable, "-m", "coordinator", "run", "--problem", "viapoint", "--space", "joint", "--runs", "2",
           "--episodes", "2000", "--workers", "1", "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        journal = out / "checkpoint.journal"
        from conftest import wait_for

        from coordinator.journal import read_journal

        assert wait_for(lambda: journal.exists() and len(read_journal(str(journal))[0]) >= 3, timeout=300)
        proc.stdout.close()  # the reader is gone
        proc.send_signal(signal.SIGINT)
        assert proc.wait(120) == 130
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert (out / "episodes.parquet").exists() and (out / "summary.json").exists()
    import json

    assert json.loads((out / "summary.json").read_text())["status"] == "interrupted"


def _children(pid):
    """Pids of the processes whose parent is ``pid`` (from /proc)."""
    import os

    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            if ppid == pid:
                out.append(int(entry))
    return out


def _alive(pid):

    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.parametrize("command", ["coordinator", "worker", "router"])
def test_a_malformed_zenoh_config_is_one_line_exit_2_and_writes_nothing(tmp_path, command):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'client', connect: { endpoints: [ ")
    out = tmp_path / "out"
    cmd = {"coordinator": [sys.executable, "-m", "coordinator", "coordinator", "--problem", "viapoint", "--runs", "1",
                           "--out", str(out)],
           "worker": [sys.executable, "-m", "worker"],
           "router": [sys.executable, "-m", "coordinator.router"]}[command]
    res = subprocess.run(cmd + ["--zenoh-config", str(bad)], cwd=ROOT, env=_env(), capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 2, res.stderr
    assert res.stderr.count("\n") == 1 and str(bad) in res.stderr and "line 1" in res.stderr, res.stderr
    assert not out.exists()


@pytest.mark.parametrize("command", ["coordinator", "worker"])
def test_a_malformed_endpoint_is_refused_at_once(tmp_path, command):
    cmd = [sys.executable, "-m", "coordinator", "coordinator", "--problem", "viapoint", "--out", str(tmp_path / "o")] \
        if command == "coordinator" else [sys.executable, "-m", "worker"]
    res = subprocess.run(cmd + ["--connect", "notaproto/xyz"], cwd=ROOT, env=_env(), capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 2 and "unknown protocol 'notaproto'" in res.stderr, res.stderr
    assert not (tmp_path / "o").exists()


def test_a_coordinator_without_workers_says_so_and_a_stop_leaves_the_folder_as_it_was(tmp_path, router):
    out = tmp_path / "lonely"
    cmd = [sys.executable, "-m", "coordinator", "coordinator", "--problem", "viapoint", "--space", "joint", "--runs",
           "1", "--episodes", "21", "--no-progress", "--connect", router, "--namespace", "lonely", "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
                            text=True, start_new_session=True)
    try:
        found, seen = _lines_until(proc, "waiting for workers in namespace lonely", timeout=180)
        assert found, seen
        assert "approxik-worker --connect " + router in seen[-1]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 130
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert not out.exists()  # nothing was evaluated: the same command starts afresh


def _run_with_children(out, records):
    """``approxik run`` of a long joint-space experiment with 2 workers into ``out``, once its journal holds
    ``records`` records: (the process, the pids of its children: the router and the workers).
    """
    from conftest import wait_for

    from coordinator.journal import read_journal

    cmd = [sys.executable, "-m", "coordinator", "run", "--problem", "viapoint", "--space", "joint", "--runs", "2",
           "--episodes", "2000", "--workers", "2", "--no-progress", "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        journal = out / "checkpoint.journal"
        assert wait_for(lambda: journal.exists() and len(read_journal(str(journal))[0]) >= records, timeout=300)
        children = _children(proc.pid)
        assert len(children) >= 3, children  # the router and two workers
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    return proc, children


def _all_gone(pids):
    from conftest import wait_for

    # (a worker hands back its lease and a router closes its session first: seconds, more on a loaded machine)
    return wait_for(lambda: not any(_alive(c) for c in pids), timeout=120)


def test_sighup_writes_the_outputs_and_stops_every_child(tmp_path):
    # closing the terminal of `approxik run`: the outputs are written and no router or worker is left behind
    out = tmp_path / "hup"
    proc, children = _run_with_children(out, 3)
    try:
        proc.send_signal(signal.SIGHUP)
        assert proc.wait(120) == 130
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    import json

    assert json.loads((out / "summary.json").read_text())["status"] == "interrupted"
    assert _all_gone(children), [c for c in children if _alive(c)]


def test_no_child_outlives_a_killed_run(tmp_path):
    proc, children = _run_with_children(tmp_path / "killed", 2)
    proc.kill()
    proc.wait(60)
    assert _all_gone(children), [c for c in children if _alive(c)]


def test_help_of_every_command_answers_without_loading_the_science():
    # `approxik --help` imports neither numba nor pycma nor Zenoh (they take seconds on a loaded machine)
    code = ("import sys, contextlib, io\n"
            "from coordinator import cli\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    try:\n"
            "        cli.main(['--help'])\n"
            "    except SystemExit:\n"
            "        pass\n"
            "print(sorted(m for m in ('numba', 'cma', 'zenoh', 'matplotlib', 'approxik') if m in sys.modules))\n")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=_env(), capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]", res.stdout
