"""Several machines on one: the coordinator and its router in one Linux network namespace, the workers and their
router in another, the two routers meshed over a virtual Ethernet link (optionally with a delay on it).

Scenarios, each the same experiment (viapoint, ``cartesian-approx``, ``--runs`` x ``--episodes``) after a warm-up:

* ``one host``: router, coordinator and workers in namespace A (the workers connect to A's router);
* ``two hosts``: router A (10.77.0.1) with the coordinator, router B (10.77.0.2, ``--peer tcp/10.77.0.1:7447``)
  with the workers; leases and results cross the link;
* ``two hosts, D ms``: the same with ``tc netem`` adding D ms to each direction of the link (``--delay-ms``, where
  the kernel has netem).

The console scripts run as users run them (``approxik-router``, ``approxik-coordinator``, ``approxik-worker``,
from this interpreter's environment). The table gives each scenario's episodes per second (from the coordinator's
``summary.json``) and its status. Needs root (``ip netns``); the namespaces are removed at the end.
Run: ``sudo python benchmarks/multihost.py``.
"""
import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(__file__))
from _table import print_table  # noqa: E402

NS_A, NS_B = "approxik-a", "approxik-b"
IP_A, IP_B = "10.77.0.1", "10.77.0.2"
PORT = 7447


def sh(*cmd, check=True):
    return subprocess.run(cmd, check=check, capture_output=True, text=True)


def script(name):
    """The console script ``name`` of this interpreter's environment."""
    path = os.path.join(os.path.dirname(sys.executable), name)
    if not os.path.exists(path):
        raise SystemExit(f"{name} not found next to {sys.executable}; install the package (pip install .)")
    return path


def make_hosts():
    """Namespaces A and B joined by a veth pair, each with its address and loopback up."""
    remove_hosts()
    sh("ip", "netns", "add", NS_A)
    sh("ip", "netns", "add", NS_B)
    sh("ip", "link", "add", "ax-a", "type", "veth", "peer", "name", "ax-b")
    sh("ip", "link", "set", "ax-a", "netns", NS_A)
    sh("ip", "link", "set", "ax-b", "netns", NS_B)
    for ns, dev, ip in ((NS_A, "ax-a", IP_A), (NS_B, "ax-b", IP_B)):
        sh("ip", "netns", "exec", ns, "ip", "addr", "add", f"{ip}/24", "dev", dev)
        sh("ip", "netns", "exec", ns, "ip", "link", "set", dev, "up")
        sh("ip", "netns", "exec", ns, "ip", "link", "set", "lo", "up")


def set_delay(ms):
    """Add ``ms`` milliseconds to each direction of the link (0: none)."""
    for ns, dev in ((NS_A, "ax-a"), (NS_B, "ax-b")):
        sh("ip", "netns", "exec", ns, "tc", "qdisc", "del", "dev", dev, "root", check=False)
        if ms > 0:
            done = sh("ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", "netem", "delay",
                      f"{ms:g}ms", check=False)
            if done.returncode != 0:
                raise SystemExit(f"cannot delay the link ({done.stderr.strip()}): this kernel has no netem qdisc; "
                                 "run without --delay-ms")


def remove_hosts():
    for ns in (NS_A, NS_B):
        sh("ip", "netns", "del", ns, check=False)


def start(ns, *cmd, log=None):
    """A process in namespace ``ns`` (its output to ``log``)."""
    return subprocess.Popen(["ip", "netns", "exec", ns, *cmd], stdout=log or subprocess.DEVNULL,
                            stderr=subprocess.STDOUT, start_new_session=True)


def stop(procs):
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def wait_listening(ns, ip, port, timeout=60.0):
    """Wait until something listens on ip:port inside ``ns``."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        out = sh("ip", "netns", "exec", ns, "ss", "-ltn", check=False).stdout
        if f"{ip}:{port}" in out:
            return
        time.sleep(0.1)
    raise RuntimeError(f"nothing listens on {ip}:{port} in {ns} after {timeout} s")


def experiment(ns, endpoint, namespace, out, runs, episodes):
    """Run the coordinator to the end; its summary.json."""
    cmd = [script("approxik-coordinator"), "--connect", endpoint, "--namespace", namespace, "--problem", "viapoint",
           "--space", "cartesian-approx", "--runs", str(runs), "--episodes", str(episodes), "--out", out,
           "--no-progress", "--no-recording", "--engines", "0"]
    done = subprocess.run(["ip", "netns", "exec", ns, *cmd], capture_output=True, text=True, timeout=1800)
    if done.returncode != 0:
        raise RuntimeError(f"coordinator exited with {done.returncode}: {done.stderr[-2000:]}")
    with open(os.path.join(out, "summary.json")) as f:
        return json.load(f)


def scenario(name, two_hosts, args, folder):
    """Routers and workers up, a warm-up experiment, the measured one; (name, summary)."""
    procs = []
    logs = open(os.path.join(folder, f"{name.replace(' ', '-').replace(',', '')}.log"), "w")
    try:
        procs.append(start(NS_A, script("approxik-router"), "--listen", f"tcp/{IP_A}:{PORT}", log=logs))
        wait_listening(NS_A, IP_A, PORT)
        worker_ns, worker_endpoint = NS_A, f"tcp/{IP_A}:{PORT}"
        if two_hosts:
            procs.append(start(NS_B, script("approxik-router"), "--listen", f"tcp/{IP_B}:{PORT}", "--peer",
                               f"tcp/{IP_A}:{PORT}", log=logs))
            wait_listening(NS_B, IP_B, PORT)
            worker_ns, worker_endpoint = NS_B, f"tcp/{IP_B}:{PORT}"
        namespace = "mh"
        for i in range(args.workers):
            procs.append(start(worker_ns, script("approxik-worker"), "--connect", worker_endpoint, "--namespace",
                               namespace, "--id", f"w{i}", log=logs))
        endpoint = f"tcp/{IP_A}:{PORT}"
        experiment(NS_A, endpoint, namespace, os.path.join(folder, name + "-warm"), 2, 42)
        return experiment(NS_A, endpoint, namespace, os.path.join(folder, name), args.runs, args.episodes)
    finally:
        stop(procs)
        logs.close()


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--episodes", type=int, default=210)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--delay-ms", type=float, nargs="*", default=[],
                        help="link delays to measure as well, each direction (needs the kernel's netem qdisc)")
    parser.add_argument("--keep", metavar="DIR", default=None, help="keep the output folders and logs in DIR")
    args = parser.parse_args()
    if os.geteuid() != 0 or shutil.which("ip") is None:
        raise SystemExit("needs root and iproute2 (ip netns, tc)")
    folder = args.keep or tempfile.mkdtemp(prefix="approxik-multihost-")
    os.makedirs(folder, exist_ok=True)
    rows = []
    try:
        make_hosts()
        plan = [("one host", False, 0.0), ("two hosts", True, 0.0)]
        plan += [(f"two hosts, {d:g} ms", True, d) for d in args.delay_ms]
        for name, two, delay in plan:
            set_delay(delay)
            s = scenario(name, two, args, folder)
            rows.append([name, s["status"], str(s["episodes"]), f"{s['episodes_per_second']:.0f}"])
    finally:
        remove_hosts()
        if args.keep is None:
            shutil.rmtree(folder, ignore_errors=True)
    base = float(rows[0][3])
    for r in rows:
        r.append(f"{float(r[3]) / base:.2f} x")
    print_table(["scenario", "status", "episodes", "episodes / s", "vs one host"], rows,
                title=f"viapoint cartesian-approx, {args.runs} runs x {args.episodes} episodes, {args.workers} workers")


if __name__ == "__main__":
    main()
