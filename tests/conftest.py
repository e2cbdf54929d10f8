"""Helpers for tests that need a real Zenoh router and worker processes (loopback only, multicast off)."""
import os
import socket
import subprocess
import sys
import threading
import time

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def build_wheel(source, dist):
    """The wheel of a project folder ``source``, built into ``dist`` (a path)."""
    before = set(dist.glob("*.whl")) if dist.exists() else set()
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(source)],
                   check=True, cwd=str(dist.parent))
    (wheel,) = set(dist.glob("*.whl")) - before
    return wheel


@pytest.fixture(scope="session")
def project_wheel(tmp_path_factory):
    """This project's wheel, built once per test session."""
    return build_wheel(ROOT, tmp_path_factory.mktemp("wheel") / "dist")


def fresh_venv(tmp, wheels):
    """A new virtual environment with ``wheels`` and nothing else installed; the dependencies come from this
    environment's site-packages, added after the new environment's own (so the wheels' modules win over an
    editable install of this project). Returns ``{"bin", "python", "env", "cwd"}`` (``cwd``: an empty folder
    outside the source tree).
    """
    import sysconfig
    import venv

    env_dir = tmp / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    python = env_dir / "bin" / "python"
    purelib = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             check=True, capture_output=True, text=True).stdout.strip()
    # install first, into the empty environment (pip must not see this project's editable install below)
    clean = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-index", "-q",
                    "--force-reinstall", *map(str, wheels)], check=True, env=clean)
    with open(os.path.join(purelib, "_dependencies.pth"), "w") as f:
        f.write(f"import site; site.addsitedir({sysconfig.get_paths()['purelib']!r})\n")
    work = tmp / "elsewhere"
    work.mkdir()
    return {"bin": env_dir / "bin", "python": python, "env": dict(clean, OPENBLAS_NUM_THREADS="1"), "cwd": work}


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env():
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    return env


def spawn(args, env=None, **kw):
    """Start ``python -m ...`` from the project root as a fresh process (its own session for signals)."""
    return subprocess.Popen([sys.executable, *args], cwd=ROOT, env=env or _env(), start_new_session=True, **kw)


def stop(procs, timeout=10.0):
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@pytest.fixture
def router():
    """A router subprocess on a free loopback port; yields its endpoint."""
    port = free_port()
    proc = spawn(["-m", "coordinator.router", "--listen", f"tcp/127.0.0.1:{port}"], stdout=subprocess.PIPE,
                 text=True)
    line = []
    reader = threading.Thread(target=lambda: line.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(120)  # a router that never answers fails the test instead of hanging it
    assert line and "listening" in line[0], line
    yield f"tcp/127.0.0.1:{port}"
    stop([proc])


@pytest.fixture
def processes():
    """Collects started processes and stops them at the end of the test."""
    procs = []
    yield procs
    stop(procs)


def start_worker(endpoint, namespace, worker_id, procs, fault=(), credential=None, extra=()):
    """An ``approxik-worker`` process; with ``fault`` (options of ``tests/fault_worker.py``) one with that fault;
    with ``credential`` (a :class:`protocol.auth.Credential`) one that seals its requests with it.
    """
    args = ["--connect", endpoint, "--namespace", namespace, "--id", worker_id, *extra]
    env = _env()
    if credential is not None:
        env["APPROXIK_CREDENTIAL"] = credential.text()
    if fault:
        p = spawn([os.path.join(ROOT, "tests", "fault_worker.py"), *fault, "--", *args], env=env)
    else:
        p = spawn(["-m", "worker", *args], env=env)
    procs.append(p)
    return p


def stopped(proc):
    """Whether ``proc`` is stopped (SIGSTOP: state T in /proc)."""
    try:
        with open(f"/proc/{proc.pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("T", "t")
    except FileNotFoundError:
        return False


def client_session(endpoint):
    import zenoh

    from protocol.session import zenoh_config

    return zenoh.open(zenoh_config("client", [endpoint]))


def wait_for(predicate, timeout=60.0, interval=0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return False


def wait_for_workers(endpoint, namespace, worker_ids, timeout=180.0):
    """Block until the liveliness tokens of ``worker_ids`` are visible in ``namespace`` (workers announce
    themselves once their kernels are loaded, just before they ask for work).
    """
    from protocol import Keys

    keys = Keys(namespace)
    with client_session(endpoint) as probe:
        def alive():
            seen = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in probe.liveliness().get(keys.workers_alive,
                                                                                          timeout=2.0)
                    if r.ok is not None}
            return set(worker_ids) <= seen

        assert wait_for(alive, timeout=timeout), f"workers {worker_ids} did not appear in {namespace}"
