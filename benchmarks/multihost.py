"""Several machines on one: the coordinator and its router in one Linux network namespace ("host" A), workers and
their own routers in others (B1, B2, ...), each joined to A by a virtual Ethernet link, the routers meshed.

Scenarios, each an experiment run to the end by ``approxik-coordinator`` in A after a warm-up:

* ``one host``: router, coordinator and ``--workers`` real workers in A (viapoint, ``cartesian-approx``,
  ``--runs`` x ``--episodes``);
* ``two hosts``: the same workers in B1, connected to B1's router, which peers with A's
  (``approxik-router --peer tcp/10.77.1.1:7447``): leases and results cross the link and a second router;
* ``two hosts, D ms``: the same with ``tc netem`` adding D ms to each direction of the link (``--delay-ms``, where
  the kernel has netem);
* with ``--synthetic N``: N synthetic workers (instant reward, see ``benchmarks/service.py``) in A, then spread
  over ``--hosts`` worker hosts with a router each (viapoint, ``joint`` and ``cartesian-approx``, 10 runs x 1050
  episodes): the coordinator's capacity through a router mesh.

The console scripts run as users run them (``approxik-router``, ``approxik-coordinator``, ``approxik-worker``,
from this interpreter's environment). The table gives each scenario's episodes per second (from the coordinator's
``summary.json``, the whole run) and its status. Needs root (``ip netns``); the namespaces are removed at the end.
All namespaces share this machine's cores: the figures measure the routers and the links, not more CPU.
Run: ``sudo python -m benchmarks.multihost [--synthetic 100 --hosts 4]``.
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

from benchmarks import ROOT
from benchmarks._table import print_table

NS_A = "approxik-a"
PORT = 7447


def ns_b(i):
    return f"approxik-b{i}"


def ip_a(i):
    """A's address on the link to worker host i."""
    return f"10.77.{i}.1"


def ip_b(i):
    return f"10.77.{i}.2"


def sh(*cmd, check=True):
    return subprocess.run(cmd, check=check, capture_output=True, text=True)


def script(name):
    """The console script ``name`` of this interpreter's environment."""
    path = os.path.join(os.path.dirname(sys.executable), name)
    if not os.path.exists(path):
        raise SystemExit(f"{name} not found next to {sys.executable}; install the package (pip install .)")
    return path


def make_hosts(n_hosts):
    """Namespace A and worker hosts B1..Bn, each Bi joined to A by a veth pair on subnet 10.77.i.0/24."""
    remove_hosts(n_hosts)
    sh("ip", "netns", "add", NS_A)
    sh("ip", "netns", "exec", NS_A, "ip", "link", "set", "lo", "up")
    for i in range(1, n_hosts + 1):
        sh("ip", "netns", "add", ns_b(i))
        sh("ip", "link", "add", f"ax-a{i}", "type", "veth", "peer", "name", f"ax-b{i}")
        sh("ip", "link", "set", f"ax-a{i}", "netns", NS_A)
        sh("ip", "link", "set", f"ax-b{i}", "netns", ns_b(i))
        for ns, dev, ip in ((NS_A, f"ax-a{i}", ip_a(i)), (ns_b(i), f"ax-b{i}", ip_b(i))):
            sh("ip", "netns", "exec", ns, "ip", "addr", "add", f"{ip}/24", "dev", dev)
            sh("ip", "netns", "exec", ns, "ip", "link", "set", dev, "up")
        sh("ip", "netns", "exec", ns_b(i), "ip", "link", "set", "lo", "up")


def set_delay(ms, host=1):
    """Add ``ms`` milliseconds to each direction of the link to worker host ``host`` (0: none)."""
    for ns, dev in ((NS_A, f"ax-a{host}"), (ns_b(host), f"ax-b{host}")):
        sh("ip", "netns", "exec", ns, "tc", "qdisc", "del", "dev", dev, "root", check=False)
        if ms > 0:
            done = sh("ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", "netem", "delay",
                      f"{ms:g}ms", check=False)
            if done.returncode != 0:
                raise SystemExit(f"cannot delay the link ({done.stderr.strip()}): this kernel has no netem qdisc; "
                                 "run without --delay-ms")


def remove_hosts(n_hosts):
    for ns in [NS_A] + [ns_b(i) for i in range(1, n_hosts + 1)]:
        sh("ip", "netns", "del", ns, check=False)


def start(ns, *cmd, log=None):
    """A process in namespace ``ns`` (its output to ``log``)."""
    return subprocess.Popen(["ip", "netns", "exec", ns, *cmd], stdout=log or subprocess.DEVNULL,
                            stderr=subprocess.STDOUT, start_new_session=True, cwd=ROOT)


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


def wait_listening(ns, port=PORT, timeout=60.0):
    """Wait until something listens on ``port`` inside ``ns``."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if f":{port} " in sh("ip", "netns", "exec", ns, "ss", "-ltn", check=False).stdout:
            return
        time.sleep(0.1)
    raise RuntimeError(f"nothing listens on port {port} in {ns} after {timeout} s")


def experiment(namespace, out, spaces, runs, episodes):
    """Run the coordinator in A to the end; its summary.json."""
    cmd = [script("approxik-coordinator"), "--connect", f"tcp/127.0.0.1:{PORT}", "--namespace", namespace,
           "--problem", "viapoint", "--runs", str(runs), "--episodes", str(episodes), "--out", out, "--no-progress",
           "--no-recording", "--engines", "0"]
    for space in spaces:
        cmd += ["--space", space]
    done = subprocess.run(["ip", "netns", "exec", NS_A, *cmd], capture_output=True, text=True, timeout=1800)
    if done.returncode != 0:
        raise RuntimeError(f"coordinator exited with {done.returncode}: {done.stderr[-2000:]}")
    with open(os.path.join(out, "summary.json")) as f:
        return json.load(f)


def scenario(name, placement, spaces, runs, episodes, folder):
    """Routers and workers up, a warm-up experiment, then the measured one; its summary.

    ``placement`` lists (worker host, kind, count): host 0 is A itself, kind "real" or "synthetic".
    """
    procs = []
    slug = name.replace(" ", "-").replace(",", "")
    logs = open(os.path.join(folder, slug + ".log"), "w")
    try:
        procs.append(start(NS_A, script("approxik-router"), "--listen", f"tcp/0.0.0.0:{PORT}", log=logs))
        wait_listening(NS_A)
        namespace = "mh"
        for host, kind, count in placement:
            ns, endpoint = NS_A, f"tcp/127.0.0.1:{PORT}"
            if host > 0:
                ns, endpoint = ns_b(host), f"tcp/{ip_b(host)}:{PORT}"
                procs.append(start(ns, script("approxik-router"), "--listen", endpoint, "--peer",
                                   f"tcp/{ip_a(host)}:{PORT}", log=logs))
                wait_listening(ns)
            if kind == "real":
                procs += [start(ns, script("approxik-worker"), "--connect", endpoint, "--namespace", namespace,
                                "--id", f"h{host}-w{i}", log=logs) for i in range(count)]
            else:
                procs.append(start(ns, sys.executable, "-m", "benchmarks.service", "--synthetic-host", endpoint,
                                   namespace, str(count), f"h{host}", log=logs))
        experiment(namespace, os.path.join(folder, slug + "-warm"), spaces, 2, 42)
        return experiment(namespace, os.path.join(folder, slug), spaces, runs, episodes)
    finally:
        stop(procs)
        logs.close()


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=10, help="real-worker scenarios: runs (default: 10)")
    parser.add_argument("--episodes", type=int, default=210, help="real-worker scenarios: episodes (default: 210)")
    parser.add_argument("--workers", type=int, default=2, help="real workers (default: 2)")
    parser.add_argument("--delay-ms", type=float, nargs="*", default=[],
                        help="link delays to measure as well, each direction (needs the kernel's netem qdisc)")
    parser.add_argument("--synthetic", type=int, default=0, help="synthetic workers of the capacity scenarios")
    parser.add_argument("--hosts", type=int, default=4, help="worker hosts the synthetic workers are spread over")
    parser.add_argument("--keep", metavar="DIR", default=None, help="keep the output folders and logs in DIR")
    parser.add_argument("--quick", action="store_true", help="2 runs x 42 episodes, 1 worker, no delays or synthetic "
                                                             "workers (a smoke test)")
    args = parser.parse_args()
    if args.quick:
        args.runs, args.episodes, args.workers, args.delay_ms, args.synthetic = 2, 42, 1, [], 0
    if os.geteuid() != 0 or shutil.which("ip") is None:
        raise SystemExit("needs root and iproute2 (ip netns, tc)")
    n_hosts = max(1, args.hosts if args.synthetic else 1)
    folder = args.keep or tempfile.mkdtemp(prefix="approxik-multihost-")
    os.makedirs(folder, exist_ok=True)
    real, synthetic = [], []
    try:
        make_hosts(n_hosts)
        plan = [("one host", [(0, "real", args.workers)], 0.0), ("two hosts", [(1, "real", args.workers)], 0.0)]
        plan += [(f"two hosts, {d:g} ms", [(1, "real", args.workers)], d) for d in args.delay_ms]
        for name, placement, delay in plan:
            set_delay(delay)
            s = scenario(name, placement, ["cartesian-approx"], args.runs, args.episodes, folder)
            real.append([name, s["status"], str(s["episodes"]), f"{s['episodes_per_second']:.0f}"])
        set_delay(0.0)
        if args.synthetic:
            n = args.synthetic
            per = [n // n_hosts + (i < n % n_hosts) for i in range(n_hosts)]
            for name, placement in ((f"one host, {n} synthetic workers", [(0, "synthetic", n)]),
                                    (f"{n_hosts + 1} hosts, {n} synthetic workers on {n_hosts}",
                                     [(i + 1, "synthetic", c) for i, c in enumerate(per) if c])):
                s = scenario(name, placement, ["joint", "cartesian-approx"], 10, 1050, folder)
                synthetic.append([name, s["status"], str(s["episodes"]), f"{s['episodes_per_second']:.0f}"])
    finally:
        remove_hosts(n_hosts)
        if args.keep is None:
            shutil.rmtree(folder, ignore_errors=True)
    for rows, title in ((real, f"viapoint cartesian-approx, {args.runs} runs x {args.episodes} episodes, "
                               f"{args.workers} real workers"),
                        (synthetic, "viapoint joint + cartesian-approx, 10 runs x 1050 episodes each, synthetic "
                                    "workers")):
        if not rows:
            continue
        base = float(rows[0][3])
        for r in rows:
            r.append(f"{float(r[3]) / base:.2f} x")
        print_table(["scenario", "status", "episodes", "episodes / s", "vs one host"], rows, title=title)


if __name__ == "__main__":
    main()
