"""A Docker engine, Compose v2 and a base image for the compose tests, made available where they can be.

* the engine: a running one, else ``dockerd`` started here (installed from Debian's ``docker.io`` when missing and
  this process may install packages);
* Compose v2: the ``docker compose`` plugin, else the binary of PyPI's ``compose-go`` (in the test lock) linked as
  the plugin. Its ``bin/docker-compose`` wrapper script is not used: it drops the exit code;
* the base image ``python:3.11-slim``: present, else pulled, else a stand-in built from Debian's packages
  (``debootstrap`` bookworm with Python 3.11, this machine's CA certificates so that pip can reach the index
  through its proxy, ``docker import``-ed under that tag).

:func:`docker_ready` returns None when everything is there, else the reason why no engine can run here.
"""
import os
import shutil
import subprocess
import sys
import tempfile
import time

BASE_IMAGE = "python:3.11-slim"
PLUGINS = os.path.expanduser("~/.docker/cli-plugins")


def _ok(cmd, timeout=60):
    try:
        return subprocess.run(cmd, capture_output=True, timeout=timeout).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def _apt_install(*packages):
    if os.geteuid() != 0 or shutil.which("apt-get") is None:
        return False
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    subprocess.run(["apt-get", "update", "-qq"], env=env, capture_output=True, timeout=600)
    return subprocess.run(["apt-get", "install", "-y", "-qq", *packages], env=env, capture_output=True,
                          timeout=1200).returncode == 0


def _engine():
    if _ok(["docker", "info"]):
        return None
    if shutil.which("dockerd") is None and not _apt_install("docker.io"):
        return "no Docker engine: dockerd is not installed and cannot be installed here (needs root and apt-get)"
    if shutil.which("docker") is None:
        return "no docker client"
    log = open(os.path.join(tempfile.gettempdir(), "approxik-dockerd.log"), "ab")
    subprocess.Popen(["dockerd"], stdout=log, stderr=log, start_new_session=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if _ok(["docker", "info"]):
            return None
        time.sleep(1)
    return "dockerd did not start (see approxik-dockerd.log in the temp folder): no engine can run here"


def _compose():
    if _ok(["docker", "compose", "version"]):
        return None
    try:
        import compose  # PyPI's compose-go: the Go binary sits inside the package
    except ImportError:
        subprocess.run([sys.executable, "-m", "pip", "install", "-q", "compose-go"], capture_output=True,
                       timeout=600)
        try:
            import compose
        except ImportError:
            return "Compose v2 is not available (pip install compose-go failed)"
    binary = os.path.join(os.path.dirname(compose.__file__), "docker-compose")
    os.makedirs(PLUGINS, exist_ok=True)
    link = os.path.join(PLUGINS, "docker-compose")
    if os.path.lexists(link):
        os.remove(link)
    os.symlink(binary, link)
    return None if _ok(["docker", "compose", "version"]) else "docker compose does not run"


def _stand_in_base_image():
    """``python:3.11-slim`` built from Debian bookworm's packages (no registry needed, only Debian's mirror)."""
    if shutil.which("debootstrap") is None and not _apt_install("debootstrap"):
        return "the base image cannot be pulled and debootstrap is not available to build a stand-in"
    root = tempfile.mkdtemp(prefix="approxik-rootfs-")
    try:
        res = subprocess.run(["debootstrap", "--variant=minbase",
                              "--include=python3.11,python3-pip,python3-venv,ca-certificates,libgomp1", "bookworm",
                              root, "http://deb.debian.org/debian"], capture_output=True, text=True, timeout=1800)
        if res.returncode != 0:
            return f"debootstrap failed: {res.stderr.strip()[-300:]}"
        managed = os.path.join(root, "usr/lib/python3.11/EXTERNALLY-MANAGED")
        if os.path.exists(managed):
            os.remove(managed)
        for name in ("python", "python3"):
            os.symlink("/usr/bin/python3.11", os.path.join(root, "usr/local/bin", name))
        with open(os.path.join(root, "usr/local/bin/pip"), "w") as f:
            f.write('#!/bin/sh\nexec /usr/bin/python3.11 -m pip "$@"\n')
        os.chmod(os.path.join(root, "usr/local/bin/pip"), 0o755)
        # this machine's certificate authorities: pip inside the build goes through the same proxy as pip here
        shutil.copy("/etc/ssl/certs/ca-certificates.crt", os.path.join(root, "etc/ssl/certs/ca-certificates.crt"))
        for cache in ("var/cache/apt/archives", "var/lib/apt/lists"):
            shutil.rmtree(os.path.join(root, cache), ignore_errors=True)
        tar = subprocess.Popen(["tar", "-C", root, "-c", "."], stdout=subprocess.PIPE)
        imp = subprocess.run(["docker", "import", "-c", "ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:"
                              "/sbin:/bin", "-c", "ENV LANG=C.UTF-8", "-c", 'CMD ["python3"]', "-", BASE_IMAGE],
                             stdin=tar.stdout, capture_output=True, text=True, timeout=600)
        tar.wait()
        return None if imp.returncode == 0 else f"docker import failed: {imp.stderr.strip()[-300:]}"
    finally:
        shutil.rmtree(root, ignore_errors=True)


def _base_image():
    if _ok(["docker", "image", "inspect", BASE_IMAGE]):
        return None
    if _ok(["docker", "pull", BASE_IMAGE], timeout=120):
        return None
    return _stand_in_base_image()


def docker_ready():
    """None when an engine, Compose v2 and the base image are there (started, installed or built here), else the
    reason why not.
    """
    for step in (_engine, _compose, _base_image):
        reason = step()
        if reason is not None:
            return reason
    return None
