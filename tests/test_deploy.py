"""The compose file and Dockerfile name only commands and options that exist (no Docker engine needed)."""
import os
import re
import shlex
import subprocess

import pytest
import yaml
from conftest import ROOT

COMPOSE = os.path.join(ROOT, "docker-compose.yml")


def _substitute(value, env=None):
    """Compose's interpolation for the forms the file uses: ${VAR:-default}, ${VAR:+replacement}, $VAR."""
    env = env or {}

    def one(m):
        name, op, arg = m.group(1), m.group(2), m.group(3)
        value = env.get(name, "")
        if op == ":-":
            return value or arg
        return _substitute(arg, env) if value else ""

    value = re.sub(r"\$\{([A-Z_]+)(:-|:\+)([^}]*)\}", one, value)
    return re.sub(r"\$([A-Z_]+)", lambda m: env.get(m.group(1), ""), value)


def _services():
    with open(COMPOSE) as f:
        doc = yaml.safe_load(f)
    return doc["services"]


def _parsers():
    # the commands' own parsers
    from coordinator import main as coordinator_main
    from coordinator import router
    from worker import main as worker_main

    return {"approxik-coordinator": coordinator_main.build_parser, "approxik-worker": worker_main.build_parser,
            "approxik-router": router.build_parser}


def _command(svc, env=None):
    """A service's command as the container runs it, without the run-as-owner wrapper (its folder checked)."""
    command = svc["command"]
    command = shlex.split(_substitute(command, env)) if isinstance(command, str) else [_substitute(str(c), env)
                                                                                       for c in command]
    if command[0] == "run-as-owner":
        assert command[1] == "/out"
        command = command[2:]
    return command


def test_compose_services_and_commands():
    services = _services()
    assert set(services) == {"router", "coordinator", "worker"}
    parsers = _parsers()
    with open(os.path.join(ROOT, "pyproject.toml")) as f:
        scripts = f.read()
    for name, svc in services.items():
        exe, *args = _command(svc)
        assert f"{exe} = " in scripts, f"{name}: {exe} is not a console script of the package"
        parsers[exe]().parse_args(args)  # raises SystemExit on an unknown option
        assert svc.get("init") is True, f"{name}: needs init: true for signals"
    worker = services["worker"]
    assert "container_name" not in worker and "ports" not in worker  # scalable with --scale worker=N
    # the compose network's router unless ROUTER names another one (workers of another machine)
    assert _substitute(worker["environment"]["APPROXIK_CONNECT"]) == "tcp/router:7447"
    assert _substitute(worker["environment"]["APPROXIK_CONNECT"], {"ROUTER": "tcp/10.0.0.1:7447"}) == \
        "tcp/10.0.0.1:7447"
    # the workers of a study serve several namespaces
    assert _substitute(worker["environment"]["APPROXIK_NAMESPACE"], {"NAMESPACE": "a,b"}) == "a,b"
    # no version in the compose file: the package's version lives in approxik/__init__.py only
    assert {svc["image"] for svc in services.values()} == {"approxik:${TAG:-latest}"}
    # published on the host's loopback unless told otherwise (PUBLISH), on port 7447 unless told otherwise (PORT)
    assert _substitute(services["router"]["ports"][0]) == "127.0.0.1:7447:7447"
    assert _substitute(services["router"]["ports"][0], {"PUBLISH": "0.0.0.0", "PORT": "17447"}) == "0.0.0.0:17447:7447"
    # the coordinator's exit is the experiment's end: it is never restarted (exit 2 would loop)
    assert services["coordinator"]["restart"] == "no"
    assert "unless-stopped" not in {svc.get("restart") for svc in services.values()}
    # no UID/GID variables (read-only in bash and zsh): the results' owner comes from run-as-owner
    assert "user" not in services["coordinator"] and not re.search(r"\$\{?[UG]ID\b", open(COMPOSE).read())
    assert services["worker"]["user"] == services["router"]["user"] == "65534:65534"


def test_compose_experiment_variables():
    svc = _services()["coordinator"]
    parser = _parsers()["approxik-coordinator"]()
    args = parser.parse_args(_command(svc)[1:])
    assert (args.problem, args.runs, args.episodes, args.cma) == ("viapoint", 30, None, "reference")
    env = {"PROBLEM": "obstacle", "RUNS": "5", "EPISODES": "400", "CMA": "pycma",
           "EXTRA": "--space joint --set penalty_vel=0"}
    args = parser.parse_args(_command(svc, env)[1:])
    assert (args.problem, args.runs, args.episodes, args.cma, args.spaces) == ("obstacle", 5, 400, "pycma", ["joint"])
    assert args.out == "/out/obstacle" and args.set == [("penalty_vel", 0)]


def test_compose_router_meshes_with_the_router_of_another_machine():
    command = _services()["router"]["command"]
    parser = _parsers()["approxik-router"]()
    alone = parser.parse_args(shlex.split(_substitute(command))[1:])
    assert alone.endpoints == ["tcp/0.0.0.0:7447"] and alone.peers is None
    meshed = parser.parse_args(shlex.split(_substitute(command, {"PEER": "tcp/10.0.0.1:7447"}))[1:])
    assert meshed.endpoints == ["tcp/0.0.0.0:7447"] and meshed.peers == ["tcp/10.0.0.1:7447"]


def test_compose_file_is_valid_compose():
    """``docker compose config`` where the Compose plugin exists; otherwise the compose-spec parser (an independent
    implementation of the Compose Specification)."""
    import shutil

    docker = shutil.which("docker")
    if docker and subprocess.run([docker, "compose", "version"], capture_output=True).returncode == 0:
        res = subprocess.run([docker, "compose", "-f", COMPOSE, "config", "-q"], capture_output=True, text=True)
        assert res.returncode == 0, res.stderr
        return
    from compose_spec import PyCompose

    with open(COMPOSE) as f:
        text = _substitute(f.read())  # compose interpolates the variables (here: their defaults) first
    compose = PyCompose.from_yaml(text)
    assert set(compose.service_names()) == {"router", "coordinator", "worker"}
    with pytest.raises(ValueError):  # the parser does reject what Compose rejects
        PyCompose.from_yaml(text.replace('restart: "no"', "restart: sometimes"))


def test_dockerfile_installs_the_package():
    with open(os.path.join(ROOT, "Dockerfile")) as f:
        text = f.read()
    assert re.search(r"^FROM python:3\.11", text, re.M)
    for folder in ("approxik", "protocol", "coordinator", "worker"):
        assert f"COPY {folder} ./{folder}" in text
    # the locked versions, hashes checked, then the package itself without resolving anything again
    assert "pip install --no-cache-dir --require-hashes -r requirements/lock.txt" in text
    assert "pip install --no-cache-dir --no-deps ." in text


def test_workers_wait_for_the_router():
    # a worker started before its router keeps trying (connect/timeout_ms = -1) instead of failing at once
    import json

    from protocol.session import ZenohConfigError, zenoh_config

    cfg = zenoh_config("client", ["tcp/router:7447"], wait_for_router=True)
    assert json.loads(cfg.get_json("connect/timeout_ms")) == -1
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    with pytest.raises(ZenohConfigError, match="not found"):
        zenoh_config("client", None, "/nonexistent.json5")


def test_dockerfile_checks_the_installed_package_outside_the_source_tree():
    with open(os.path.join(ROOT, "Dockerfile")) as f:
        text = f.read()
    run = text[text.index("RUN pip install --no-cache-dir --no-deps ."):]  # the package's own step
    # the import check must not see the copied sources: it runs after leaving and deleting them
    assert run.index("rm -rf /opt/approxik") < run.index("python -c")
    assert run.index("cd /") < run.index("python -c")
    assert "import approxik, approxik.problems" in run


def test_dockerignore_keeps_the_build_context_small():
    with open(os.path.join(ROOT, ".dockerignore")) as f:
        ignored = {line.strip() for line in f if line.strip() and not line.startswith("#")}
    assert {".venv", ".git", "out", "tests"} <= ignored
    for needed in ("approxik", "protocol", "coordinator", "worker", "pyproject.toml", "README.md"):
        assert needed not in ignored


def test_sessions_use_no_shared_memory_and_the_config_file_endpoints():
    import argparse
    import json

    from protocol.cli import add_zenoh_arguments
    from protocol.session import session_endpoints, zenoh_config

    cfg = zenoh_config("client", ["tcp/127.0.0.1:1"])
    assert json.loads(cfg.get_json("transport/shared_memory/enabled")) is False
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p, "router", "tcp/127.0.0.1:7447")
    assert session_endpoints(p.parse_args([])) == ["tcp/127.0.0.1:7447"]  # loopback by default
    assert session_endpoints(p.parse_args(["--zenoh-config", "x.json5"])) is None  # the file's endpoints win
    assert session_endpoints(p.parse_args(["--zenoh-config", "x.json5", "--listen", "tls/0.0.0.0:7447"])) == [
        "tls/0.0.0.0:7447"]
