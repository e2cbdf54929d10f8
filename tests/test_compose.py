"""``docker compose`` as the README runs it: the image built from this tree, the cluster on one machine, a resume,
bad input, a killed worker, workers of other compose projects (the multi-machine recipes) and a clean ``down``.

Needs a Docker engine; ``tests/docker_harness.py`` starts or installs what is missing and builds a stand-in base
image when the registry cannot be reached. Runs with ``make test-compose`` (and in the slow tier).
"""
import json
import os
import subprocess
import sys
import uuid

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import ROOT, _env, free_port, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.compose]

COMPOSE_FILE = os.path.join(ROOT, "docker-compose.yml")


@pytest.fixture(scope="module")
def docker():
    from docker_harness import docker_ready

    reason = docker_ready()
    if reason is not None:
        pytest.skip(f"no Docker engine can run here: {reason}")
    tag = f"test-{uuid.uuid4().hex[:6]}"
    projects = []

    def compose(project, *args, env=None, timeout=1800, check=False):
        """``docker compose -p <project> ...`` with the compose file of this tree; returns the CompletedProcess."""
        if project not in projects:
            projects.append(project)
        full = dict(os.environ, TAG=tag, **(env or {}))
        res = subprocess.run(["docker", "compose", "-f", COMPOSE_FILE, "-p", project, *args], env=full,
                             capture_output=True, text=True, timeout=timeout)
        if check:
            assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
        return res

    first = f"approxik-t{tag[5:]}"
    compose(first, "build", check=True)
    yield {"compose": compose, "tag": tag, "project": first}
    for project in projects:
        compose(project, "down", "--remove-orphans", "--timeout", "20")
    subprocess.run(["docker", "image", "rm", "-f", f"approxik:{tag}"], capture_output=True)


def _gateway():
    """This host's address on Docker's default bridge: where containers of other projects reach a published port."""
    out = subprocess.run(["docker", "network", "inspect", "bridge", "-f", "{{(index .IPAM.Config 0).Gateway}}"],
                         capture_output=True, text=True, check=True).stdout.strip()
    return out or "172.17.0.1"


def _rewards(folder):
    t = pq.read_table(os.path.join(folder, "episodes.parquet")).to_pydict()
    order = sorted(range(len(t["reward"])), key=lambda i: (t["space"][i], t["run"][i], t["episode"][i]))
    return np.array([t["reward"][i] for i in order]), t


def _approxik_run(out, problem, runs, episodes, spaces):
    cmd = [sys.executable, "-m", "coordinator", "run", "--problem", problem, "--runs", str(runs), "--episodes",
           str(episodes), "--workers", "0", "--no-progress", "--no-recording", "--out", str(out)]
    for s in spaces:
        cmd += ["--space", s]
    subprocess.run(cmd, cwd=ROOT, env=_env(), check=True, capture_output=True, timeout=900)
    return _rewards(str(out))[0]


def _experiment(out, port, **extra):
    return {"PROBLEM": "viapoint", "RUNS": "2", "EPISODES": "105", "EXTRA": "--space joint --space cartesian-approx",
            "OUT": str(out), "PORT": str(port), **extra}


def test_readme_command_resumes_and_matches_approxik_run(docker, tmp_path):
    compose, project = docker["compose"], docker["project"]
    out = tmp_path / "out"  # missing: Docker creates it as root, and it must still become the user's
    env = _experiment(out, free_port(), APPROXIK_USER="4321:4321")
    res = compose(project, "up", "--build", "--scale", "worker=2", "--attach", "coordinator",
                           "--exit-code-from", "coordinator", env=env)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    folder = out / "viapoint"
    for name in ("episodes.parquet", "summary.json", "best.npz", "checkpoint.journal", "recording.rrd"):
        path = folder / name
        assert path.exists(), name
        assert (path.stat().st_uid, path.stat().st_gid) == (4321, 4321), name
    assert (out.stat().st_uid, folder.stat().st_uid) == (4321, 4321)
    rewards, table = _rewards(str(folder))
    assert len(set(table["worker"])) == 2  # both workers' results counted
    # the kernels compiled when the image was built are the ones the containers use (also as nobody)
    logs = compose(project, "logs", "--no-color", env=env).stdout
    assert "compiling the numerical kernels" not in logs, logs[-2000:]
    expected = _approxik_run(tmp_path / "outside", "viapoint", 2, 105, ["joint", "cartesian-approx"])
    np.testing.assert_array_equal(rewards, expected)  # bit for bit, in the image as outside it
    # the same command again: the experiment is done, nothing is recomputed
    again = compose(project, "up", "--scale", "worker=2", "--attach", "coordinator",
                           "--exit-code-from", "coordinator", env=env)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["processes"] == 2 and summary["this_process"]["episodes"] == 0
    np.testing.assert_array_equal(_rewards(str(folder))[0], expected)
    compose(project, "down", "--timeout", "20", env=env, check=True)
    left = subprocess.run(["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={project}"],
                          capture_output=True, text=True, check=True).stdout.split()
    assert left == []


def test_a_bad_option_exits_2_through_compose_and_writes_nothing(docker, tmp_path):
    compose = docker["compose"]
    out = tmp_path / "bad"
    out.mkdir()
    project, env = docker["project"] + "-bad", _experiment(out, free_port(), RUNS="0")
    res = compose(project, "up", "--scale", "worker=0", "--attach", "coordinator",
                           "--exit-code-from", "coordinator", env=env)
    assert res.returncode == 2, res.stdout[-2000:] + res.stderr[-2000:]
    logs = compose(project, "logs", "--no-color", "coordinator", env=env).stdout
    assert "error: Expected a positive integer for runs" in logs, logs
    assert list(out.iterdir()) == []


def _container_ids(project, service):
    return subprocess.run(["docker", "ps", "-q", "--filter", f"label=com.docker.compose.project={project}",
                           "--filter", f"label=com.docker.compose.service={service}"], capture_output=True,
                          text=True, check=True).stdout.split()


def _restarts(container):
    return int(subprocess.run(["docker", "inspect", "-f", "{{.RestartCount}}", container], capture_output=True,
                              text=True, check=True).stdout.strip() or 0)


#: Run in a worker container: whether the worker process's numba cache is its user's alone (and the image's copy
#: writable by root alone).
_OWN_CACHE = """
import os, stat
def cmdline(p):
    return open(f'/proc/{p}/cmdline', 'rb').read()
# the worker, not the init process that started it (its command line names the worker too)
pid = next(p for p in os.listdir('/proc') if p.isdigit() and p != '1' and b'approxik-worker' in cmdline(p))
env = dict(kv.split('=', 1) for kv in open(f'/proc/{pid}/environ').read().split('\\0') if '=' in kv)
cache, uid = env['NUMBA_CACHE_DIR'], os.stat(f'/proc/{pid}').st_uid
st = os.stat(cache)
assert st.st_uid == uid and stat.S_IMODE(st.st_mode) & 0o077 == 0, (cache, st)
assert any(name.endswith('.nbi') for _, _, files in os.walk(cache) for name in files), 'no compiled kernels'
for root, dirs, files in os.walk('/opt/numba-cache'):
    for name in dirs + files:
        mode = os.stat(os.path.join(root, name)).st_mode
        assert not mode & (stat.S_IWGRP | stat.S_IWOTH), (root, name)
print('own cache')
"""


def test_a_killed_worker_is_restarted_and_changes_nothing(docker, tmp_path):
    compose = docker["compose"]
    project = docker["project"] + "-kill"
    out = tmp_path / "kill"
    env = _experiment(out, free_port(), RUNS="3", EPISODES="2100", EXTRA="--space cartesian-approx")
    up = subprocess.Popen(["docker", "compose", "-f", COMPOSE_FILE, "-p", project, "up", "--scale", "worker=2",
                           "--attach", "coordinator", "--exit-code-from", "coordinator"],
                          env=dict(os.environ, TAG=docker["tag"], **env),
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        journal = out / "viapoint" / "checkpoint.journal"
        from coordinator.journal import read_journal

        assert wait_for(lambda: journal.exists() and len(read_journal(str(journal))[0]) >= 4, timeout=600)
        victim = _container_ids(project, "worker")[0]
        # its kernel cache is its own (numba unpickles it): a copy of the image's, writable by nobody else
        check = subprocess.run(["docker", "exec", victim, "python", "-c", _OWN_CACHE], capture_output=True, text=True,
                               timeout=60)
        assert check.stdout.strip() == "own cache", (check.stdout, check.stderr)
        # the worker process dies (as on an OOM kill): the container exits non-zero and its policy restarts it
        # (`docker kill` would not do: Docker never restarts a container it was told to stop)
        subprocess.run(["docker", "exec", victim, "python", "-c",
                        "import os, signal\n"
                        "for p in os.listdir('/proc'):\n"
                        "    if p.isdigit() and int(p) != os.getpid() and \\\n"
                        "            b'approxik-worker' in open(f'/proc/{p}/cmdline', 'rb').read():\n"
                        "        os.kill(int(p), signal.SIGKILL)\n"], capture_output=True, timeout=60)
        assert wait_for(lambda: _restarts(victim) >= 1, timeout=120)
        assert up.wait(900) == 0
    finally:
        if up.poll() is None:
            up.kill()
        compose(project, "down", "--timeout", "20", env=env)
    expected = _approxik_run(tmp_path / "outside", "viapoint", 3, 2100, ["cartesian-approx"])
    np.testing.assert_array_equal(_rewards(str(out / "viapoint"))[0], expected)


def test_workers_of_other_machines_join_through_the_published_port(docker, tmp_path):
    # machine A: router and coordinator, no local worker; machine B joins A's router (ROUTER=); machine C brings a
    # router of its own meshed with A's (PEER=) and a worker on it
    compose = docker["compose"]
    gateway = _gateway()
    port_a, port_c = free_port(), free_port()
    out = tmp_path / "mesh"
    env_a = _experiment(out, port_a, PUBLISH=gateway)
    a, b, c = (docker["project"] + s for s in ("-a", "-b", "-c"))
    up = subprocess.Popen(["docker", "compose", "-f", COMPOSE_FILE, "-p", a, "up", "--scale", "worker=0",
                           "--attach", "coordinator", "--exit-code-from", "coordinator"],
                          env=dict(os.environ, TAG=docker["tag"], **env_a),
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        compose(b, "up", "-d", "--no-deps", "--scale", "worker=1", "worker", check=True,
                env={"ROUTER": f"tcp/{gateway}:{port_a}", "PORT": str(free_port())})
        compose(c, "up", "-d", "--scale", "worker=1", "router", "worker", check=True,
                env={"PEER": f"tcp/{gateway}:{port_a}", "PORT": str(port_c)})
        assert up.wait(900) == 0
    finally:
        if up.poll() is None:
            up.kill()
        for project in (b, c, a):
            compose(project, "down", "--timeout", "20")
    _, table = _rewards(str(out / "viapoint"))
    assert len(set(table["worker"])) == 2, set(table["worker"])  # B's worker and C's worker both contributed
