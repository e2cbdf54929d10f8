"""The lock files: every dependency pinned to one version with its hashes, consistent with pyproject.toml."""
import os
import re
import tomllib

import pytest
from conftest import ROOT
from packaging.markers import Marker
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

LOCK = os.path.join(ROOT, "requirements", "lock.txt")
LOCK_TEST = os.path.join(ROOT, "requirements", "lock-test.txt")
# the environment the locks are installed in (make install, the Dockerfile): CPython 3.11 on Linux
ENV = {"python_version": "3.11", "python_full_version": "3.11.7", "sys_platform": "linux",
       "platform_system": "Linux", "implementation_name": "cpython", "platform_python_implementation": "CPython",
       "os_name": "posix", "platform_machine": "x86_64"}


def parse_lock(path):
    """{name: (version, number of hashes)} of the entries whose marker holds in ENV."""
    with open(path) as f:
        text = f.read().replace("\\\n", " ")
    pins = {}
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        spec, *hashes = re.split(r"\s+--hash=", line)
        req = Requirement(spec.strip())
        if req.marker is not None and not req.marker.evaluate(ENV):
            continue
        (op, version), = [(s.operator, s.version) for s in req.specifier]
        assert op == "==", f"{path}: {spec} is not pinned exactly"
        assert hashes and all(h.startswith("sha256:") for h in hashes), f"{path}: {spec} has no sha256 hashes"
        name = canonicalize_name(req.name)
        assert name not in pins, f"{path}: {name} pinned twice for CPython 3.11 on Linux"
        pins[name] = (version, len(hashes))
    return pins


def project():
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        return tomllib.load(f)["project"]


@pytest.mark.parametrize("path,extras", [(LOCK, ()), (LOCK_TEST, ("test",))])
def test_lock_pins_every_requirement_of_pyproject_within_its_range(path, extras):
    pins = parse_lock(path)
    reqs = [Requirement(r) for r in project()["dependencies"]]
    for extra in extras:
        reqs += [Requirement(r) for r in project()["optional-dependencies"][extra]]
    for req in reqs:
        if req.marker is not None and not req.marker.evaluate(ENV):
            continue
        name = canonicalize_name(req.name)
        assert name in pins, f"{req} is not in {os.path.basename(path)}: run make lock"
        assert req.specifier.contains(pins[name][0], prereleases=True), \
            f"{os.path.basename(path)} pins {name}=={pins[name][0]}, outside pyproject.toml's {req}: run make lock"


def test_the_test_lock_has_the_runtime_lock_s_versions_and_the_build_tools():
    runtime, test = parse_lock(LOCK), parse_lock(LOCK_TEST)
    for name, (version, _) in runtime.items():
        assert test.get(name, (None,))[0] == version, name
    assert {"setuptools", "wheel"} <= set(test)  # make install builds the editable install from the lock


def test_markers_of_the_lock_parse():
    # a marker the installer cannot read would silently drop a pin
    with open(LOCK_TEST) as f:
        for line in f:
            if ";" in line and not line.lstrip().startswith("#"):
                Marker(line.split(";", 1)[1].split("\\")[0].strip())
