"""A secured cluster on loopback: TLS with mutual authentication, user/password and access control.

Certificates are generated for the test (openssl); the router, a worker and the coordinator run as separate
processes with the configurations of :mod:`protocol.secure`.
"""
import os
import shutil
import subprocess
import sys
import threading

import pytest
from conftest import ROOT, _env, free_port

from protocol import Keys
from protocol.secure import write_configs

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")]


def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def _certificates(folder):
    """A CA, certificates for router/coordinator/worker signed by it, and a second, unrelated CA."""
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
             "-subj", "/CN=approxik-test-ca", cwd=folder)
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "other.key", "-out", "other.pem", "-days",
             "2", "-subj", "/CN=some-other-ca", cwd=folder)
    with open(os.path.join(folder, "san.ext"), "w") as f:
        f.write("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    out = {"ca": os.path.join(folder, "ca.pem")}
    for name in ("router", "coordinator", "worker"):
        _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj",
                 f"/CN={name}", cwd=folder)
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
                 "-out", f"{name}.pem", "-days", "2", "-extfile", "san.ext", cwd=folder)
        out[name] = (os.path.join(folder, f"{name}.pem"), os.path.join(folder, f"{name}.key"))
    return out


def _start(args, **kw):
    return subprocess.Popen([sys.executable, *args], cwd=ROOT, env=_env(), start_new_session=True, text=True, **kw)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    folder = str(tmp_path_factory.mktemp("secure"))
    certs = _certificates(folder)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    files = write_configs(os.path.join(folder, "cfg"), endpoint, certs, {"coordinator": "c-pw", "worker": "w-pw"},
                          workers=["secure-w0"])
    router = _start(["-m", "coordinator.router", "--zenoh-config", files["router"]], stdout=subprocess.PIPE)
    line = []
    reader = threading.Thread(target=lambda: line.append(router.stdout.readline()), daemon=True)
    reader.start()
    reader.join(60)
    assert line and "listening" in line[0], line
    yield {"folder": folder, "certs": certs, "files": files, "endpoint": endpoint}
    router.terminate()
    router.wait(30)


def _variant(cluster, name, **changes):
    """A copy of the worker's configuration with some TLS/auth settings changed."""
    import json

    with open(cluster["files"]["worker"]) as f:
        cfg = json.load(f)
    tls, auth = cfg["transport"]["link"]["tls"], cfg["transport"]["auth"]["usrpwd"]
    for key, value in changes.items():
        (auth if key in ("user", "password") else tls)[key] = value
        if value is None:
            (auth if key in ("user", "password") else tls).pop(key)
    path = os.path.join(cluster["folder"], f"{name}.json5")
    with open(path, "w") as f:
        json.dump(cfg, f)
    return path


def test_experiment_through_the_secured_router(cluster, tmp_path):
    files = cluster["files"]
    # the router authenticates the roles, the cluster key the worker's identity
    worker = _start(["-m", "worker", "--zenoh-config", files["worker"], "--credential",
                     files["credentials"]["secure-w0"]])
    try:
        res = subprocess.run([sys.executable, "-m", "coordinator", "coordinator", "--zenoh-config",
                              files["coordinator"], "--cluster-key", files["cluster_key"],
                              "--problem", "viapoint", "--space", "joint", "--runs", "1",
                              "--episodes", "42", "--no-progress", "--no-recording", "--out", str(tmp_path / "o")],
                             cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, res.stderr
        assert (tmp_path / "o" / "episodes.parquet").exists()
        import pyarrow.parquet as pq

        assert set(pq.read_table(tmp_path / "o" / "episodes.parquet")["worker"].to_pylist()) == {"secure-w0"}
    finally:
        worker.terminate()
        worker.wait(30)


_REFUSED = {
    "wrong-password": {"password": "guess"},
    "no-credentials": {"user": None, "password": None},
    "wrong-ca": {"root_ca_certificate": "other.pem"},
    "no-client-certificate": {"connect_certificate": None, "connect_private_key": None, "enable_mtls": None},
}


def test_refused_clients_say_so_and_give_up(cluster):
    # each worker gives up after three checks 5 s apart that find the router's port open: all four at once
    procs = {}
    try:
        for name, changes in _REFUSED.items():
            if "root_ca_certificate" in changes:
                changes = dict(changes, root_ca_certificate=os.path.join(cluster["folder"], "other.pem"))
            config = _variant(cluster, name, **changes)
            procs[name] = _start(["-m", "worker", "--zenoh-config", config], stderr=subprocess.PIPE)
        for name, proc in procs.items():
            _, err = proc.communicate(timeout=180)
            assert proc.returncode == 2, (name, err)
            assert "refuses this client" in err and cluster["endpoint"] in err, (name, err)
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def test_worker_credentials_do_not_make_a_coordinator(cluster):
    import zenoh

    files = cluster["files"]
    hits = []
    with zenoh.open(zenoh.Config.from_file(files["worker"])) as impostor, \
            zenoh.open(zenoh.Config.from_file(files["worker"])) as victim:
        keys = Keys("default")
        q = impostor.declare_queryable(keys.lease(impostor.zid()), lambda query: hits.append(query))
        token = impostor.liveliness().declare_token(keys.coordinator_alive(impostor.zid()))
        try:
            replies = list(victim.get(keys.lease(impostor.zid()), timeout=2.0))
            seen = list(victim.liveliness().get(keys.coordinators_alive, timeout=2.0))
        finally:
            q.undeclare()
            token.undeclare()
    assert hits == [] and all(r.ok is None for r in replies)  # the router never delivered the query
    assert [r for r in seen if r.ok is not None] == []  # nor the forged coordinator token
