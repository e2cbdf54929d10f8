"""The compose file and Dockerfile name only commands and options that exist (no Docker engine needed)."""
import os
import re
import shlex

import pytest
import yaml

from conftest import ROOT

COMPOSE = os.path.join(ROOT, "docker-compose.yml")


def _substitute(value):
    # ${VAR:-default} -> default, as compose does when VAR is unset
    return re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", value)


def _services():
    with open(COMPOSE) as f:
        doc = yaml.safe_load(f)
    return doc["services"]


def _parsers():
    import argparse

    from coordinator import cli
    from coordinator import router
    from protocol.session import add_zenoh_arguments
    from worker import main as worker_main

    def coordinator_parser():
        p = argparse.ArgumentParser(prog="approxik-coordinator")
        add_zenoh_arguments(p, "client")
        cli.add_experiment_arguments(p)
        return p

    def worker_parser():
        p = argparse.ArgumentParser(prog="approxik-worker")
        add_zenoh_arguments(p, "client")
        p.add_argument("--id")
        p.add_argument("--max-tasks", type=int)
        p.add_argument("--log-level")
        return p

    def router_parser():
        p = argparse.ArgumentParser(prog="approxik-router")
        add_zenoh_arguments(p, "router")
        return p

    assert callable(worker_main.main) and callable(router.main)
    return {"approxik-coordinator": coordinator_parser, "approxik-worker": worker_parser,
            "approxik-router": router_parser}


def test_compose_services_and_commands():
    services = _services()
    assert set(services) == {"router", "coordinator", "worker"}
    parsers = _parsers()
    with open(os.path.join(ROOT, "pyproject.toml")) as f:
        scripts = f.read()
    for name, svc in services.items():
        command = svc["command"]
        command = shlex.split(command) if isinstance(command, str) else [_substitute(str(c)) for c in command]
        exe, args = command[0], command[1:]
        assert f"{exe} = " in scripts, f"{name}: {exe} is not a console script of the package"
        parsers[exe]().parse_args(args)  # raises SystemExit on an unknown option
        assert svc.get("init") is True, f"{name}: needs init: true for signals"
    worker = services["worker"]
    assert "container_name" not in worker and "ports" not in worker  # scalable with --scale worker=N
    assert worker["environment"]["APPROXIK_CONNECT"] == "tcp/router:7447"
    assert services["router"]["ports"] == ["7447:7447"]


def test_dockerfile_installs_the_package():
    with open(os.path.join(ROOT, "Dockerfile")) as f:
        text = f.read()
    assert re.search(r"^FROM python:3\.11", text, re.M)
    for folder in ("approxik", "protocol", "coordinator", "worker"):
        assert f"COPY {folder} ./{folder}" in text
    assert "pip install" in text


def test_workers_wait_for_the_router():
    # a worker started before its router keeps trying (connect/timeout_ms = -1) instead of failing at once
    import json

    from protocol.session import zenoh_config

    cfg = zenoh_config("client", ["tcp/router:7447"], wait_for_router=True)
    assert json.loads(cfg.get_json("connect/timeout_ms")) == -1
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    with pytest.raises(FileNotFoundError, match="not found"):
        zenoh_config("client", None, "/nonexistent.json5")
