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
