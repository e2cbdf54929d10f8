"""Service benchmark: episodes per second in-process, with 1 worker and with 2 workers, measured in one run.

For each space (viapoint, ``joint`` and ``cartesian-approx``) the same experiment (``--runs`` runs x
``--episodes`` episodes, all runs concurrent) is evaluated

* in-process: the coordinator evaluates every episode itself (one core, no messaging);
* with 1 and with 2 ``approxik-worker`` processes connected through a Zenoh router on loopback.

Workers are started and warmed up (problems built, kernels loaded) before the clock starts; the time is the
coordinator's serve loop from the first lease to the last result. The last column is the CPU time of the
coordinator (CMA-ES ask/tell, scheduling, journal) and the router relative to the CPU time of the workers: on a
2-core machine it is what keeps 2 workers from being twice as fast as one. Run: ``python benchmarks/service.py``.
"""
import argparse
import os
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import zenoh  # noqa: E402
from _table import print_table  # noqa: E402

from coordinator.launcher import free_port, start_router  # noqa: E402
from coordinator.experiment import ExperimentConfig  # noqa: E402
from coordinator.service import Coordinator  # noqa: E402
from protocol import Keys  # noqa: E402
from protocol.session import zenoh_config  # noqa: E402


def cpu_seconds(pid):
    """User + system CPU seconds of a process (Linux /proc)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def timed_serve(cfg, session, namespace, pids=()):
    """Episodes per second and the CPU seconds of this process and of ``pids`` during the serve loop."""
    with tempfile.TemporaryDirectory() as out:
        coord = Coordinator(cfg, out, progress=False)
        before = [cpu_seconds(p) for p in pids]
        c0 = time.process_time()
        t0 = time.perf_counter()
        status = coord.serve(session, Keys(namespace))
        dt = time.perf_counter() - t0
        own = time.process_time() - c0
        others = [cpu_seconds(p) - b for p, b in zip(pids, before)]
        coord.finish(status)
        return coord.experiment.total_episodes / dt, own, others


def in_process(cfg):
    with tempfile.TemporaryDirectory() as out:
        coord = Coordinator(cfg, out, progress=False)
        t0 = time.perf_counter()
        coord.run_in_process()
        dt = time.perf_counter() - t0
        coord.finish("done")
        return coord.experiment.total_episodes / dt


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--episodes", type=int, default=420)
    parser.add_argument("--spaces", nargs="*", default=["joint", "cartesian-approx"])
    args = parser.parse_args()
    port = free_port()
    router = start_router(port)
    endpoint = f"tcp/127.0.0.1:{port}"
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    rows = []
    try:
        with zenoh.open(zenoh_config("client", [endpoint])) as session:
            for space in args.spaces:
                cfg = ExperimentConfig(problem="viapoint", spaces=[space], runs=args.runs, episodes=args.episodes)
                warm = ExperimentConfig(problem="viapoint", spaces=[space], runs=2, episodes=42)
                in_process(warm)
                local = in_process(cfg)
                rates, shares = {}, {}
                for n in (1, 2):
                    ns = f"bench-{space}-{n}"
                    workers = [subprocess.Popen([sys.executable, "-m", "worker", "--connect", endpoint,
                                                 "--namespace", ns, "--id", f"b{i}"], env=env)
                               for i in range(n)]
                    try:
                        timed_serve(warm, session, ns)  # workers connect, build the problem, load the kernels
                        pids = [router.pid] + [w.pid for w in workers]
                        rates[n], own, others = timed_serve(cfg, session, ns, pids)
                        # coordinator + router CPU relative to the workers' CPU (the rollouts and their messaging)
                        shares[n] = (own + others[0]) / max(1e-9, sum(others[1:]))
                    finally:
                        for w in workers:
                            w.terminate()
                        for w in workers:
                            w.wait(10)
                rows.append([space, f"{local:.0f}", f"{rates[1]:.0f}", f"{rates[2]:.0f}",
                             f"{rates[1] / local:.2f}", f"{rates[2] / rates[1]:.2f}",
                             f"{100 * shares[1]:.0f} % / {100 * shares[2]:.0f} %"])
    finally:
        router.terminate()
        router.wait(10)
    print_table(["space (viapoint)", "in-process ep/s", "1 worker ep/s", "2 workers ep/s", "1 worker / in-process",
                 "2 workers / 1 worker", "coordinator+router CPU / worker CPU (1 / 2 workers)"], rows,
                title=f"Service benchmark ({args.runs} runs x {args.episodes} episodes per space, 2-core machine)")


if __name__ == "__main__":
    main()
