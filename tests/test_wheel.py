"""The package as users install it: build the wheel, install it into a fresh virtual environment, run the console
scripts from another directory (no source tree on the path)."""
import os
import subprocess
import zipfile

import pytest
from conftest import ROOT, fresh_venv

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def installed(tmp_path_factory, project_wheel):
    return dict(fresh_venv(tmp_path_factory.mktemp("installed"), [project_wheel]), wheel=project_wheel)


def test_wheel_contains_every_subpackage_and_the_data(installed):
    names = set(zipfile.ZipFile(installed["wheel"]).namelist())
    for module in ("approxik/__init__.py", "approxik/problems/__init__.py", "approxik/problems/pouring.py",
                   "approxik/_lbfgsb.py", "approxik/data/iiwa14.urdf", "protocol/__init__.py",
                   "coordinator/cli.py", "coordinator/cmaes.py", "worker/main.py"):
        assert module in names, module
    assert not any(n.startswith("tests/") for n in names)


def test_installed_modules_come_from_the_wheel(installed):
    out = subprocess.run([str(installed["python"]), "-c",
                          "import approxik, approxik.problems, coordinator, worker, protocol; "
                          "print(approxik.__file__); print(approxik.problems.__file__)"],
                         check=True, capture_output=True, text=True, env=installed["env"], cwd=installed["cwd"])
    for line in out.stdout.split():
        assert line.startswith(str(installed["bin"].parent)) and not line.startswith(ROOT + os.sep), line


@pytest.mark.parametrize("script", ["approxik", "approxik-coordinator", "approxik-router", "approxik-worker"])
def test_console_scripts_start(installed, script):
    res = subprocess.run([str(installed["bin"] / script), "--help"], capture_output=True, text=True,
                         env=installed["env"], cwd=installed["cwd"], timeout=300)
    assert res.returncode == 0, res.stderr
    assert "usage" in res.stdout


def test_the_wheel_requires_what_its_commands_import(installed):
    # matplotlib draws report's, surface's and compare-ik's figures: a plain `pip install` of the wheel brings it
    with zipfile.ZipFile(installed["wheel"]) as z:
        (meta,) = [n for n in z.namelist() if n.endswith(".dist-info/METADATA")]
        requires = [line.split(":", 1)[1].strip() for line in z.read(meta).decode().splitlines()
                    if line.startswith("Requires-Dist:")]
    names = {r.split(";")[0].split(">")[0].split("=")[0].split("<")[0].strip().lower() for r in requires
             if "extra ==" not in r}
    assert {"matplotlib", "numpy", "numba", "pin", "pybullet", "eclipse-zenoh", "rerun-sdk", "cma"} <= names, names


def test_run_from_the_wheel(installed):
    out = installed["cwd"] / "out"
    res = subprocess.run([str(installed["bin"] / "approxik"), "run", "--problem", "viapoint", "--runs", "1",
                          "--episodes", "42", "--workers", "1", "--space", "joint", "--no-recording",
                          "--no-progress", "--out", str(out)],
                         capture_output=True, text=True, env=installed["env"], cwd=installed["cwd"], timeout=900)
    assert res.returncode == 0, res.stdout + res.stderr
    assert (out / "episodes.parquet").exists() and (out / "summary.json").exists()
    report = subprocess.run([str(installed["bin"] / "approxik"), "report", str(out)], capture_output=True, text=True,
                            env=installed["env"], cwd=installed["cwd"], timeout=300)
    assert report.returncode == 0, report.stderr
    assert (out / "learning_curves.png").stat().st_size > 1000 and (out / "report.md").exists()
