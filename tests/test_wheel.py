"""The package as users install it: build the wheel, install it into a fresh virtual environment, run the console
scripts from another directory (no source tree on the path)."""
import os
import subprocess
import sys
import sysconfig
import venv
import zipfile

import pytest
from conftest import ROOT

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wheel")
    dist = tmp / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), ROOT], check=True,
                   cwd=str(tmp))
    (wheel,) = dist.glob("approxik-*.whl")
    env_dir = tmp / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    python = env_dir / "bin" / "python"
    purelib = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             check=True, capture_output=True, text=True).stdout.strip()
    # install first, into the empty environment (pip must not see this project's editable install below)
    clean = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-index", "-q",
                    "--force-reinstall", str(wheel)], check=True, env=clean)
    # the dependencies come from this environment's site-packages, added after the new environment's own (so the
    # wheel's modules win over an editable install of this project there, which test_installed_modules_... checks)
    with open(os.path.join(purelib, "_dependencies.pth"), "w") as f:
        f.write(f"import site; site.addsitedir({sysconfig.get_paths()['purelib']!r})\n")
    env = dict(clean, OPENBLAS_NUM_THREADS="1")
    work = tmp / "elsewhere"
    work.mkdir()
    return {"wheel": wheel, "bin": env_dir / "bin", "python": python, "env": env, "cwd": work}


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
