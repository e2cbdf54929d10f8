"""Service benchmark: episodes per second in-process, with 1 worker and with 2 workers, measured in one run; with
``--capacity``, the coordinator's capacity with synthetic workers.

For each space (viapoint, ``joint`` and ``cartesian-approx``) the same experiment (``--runs`` runs x
``--episodes`` episodes, all runs concurrent) is evaluated

* in-process: the coordinator evaluates every episode itself (one core, no messaging);
* with 1 and with 2 ``approxik-worker`` processes connected through a Zenoh router on loopback.

Workers are started and warmed up (problems built, kernels loaded) before the clock starts; the time is the
coordinator's serve loop from the first lease to the last result. The last column is the CPU time of the
coordinator (CMA-ES ask/tell, scheduling, journal) and the router relative to the CPU time of the workers: on a
2-core machine it is what keeps 2 workers from being twice as fast as one. Run: ``python -m benchmarks.service``.

``--capacity`` measures what router + coordinator can serve: synthetic workers (``approxik-worker``'s loop with an
instant, deterministic reward instead of a rollout: ``-|w|^2 / n``) answer every task, so the episodes per second
are the coordinator's limit. Tables: the strategy pool alone (CMA-ES of every run in 0..N engine processes, fed
rewards directly: what sharding gives when nothing else needs the cores); 0..N engine processes with a fixed number
of synthetic workers, and where the CPU goes per episode; 1..100 synthetic workers with the default engines; 2
(``--serve-processes``) serve processes; 1 and 2 real workers on ``cartesian-approx`` and on ``joint`` (viapoint),
and on ``joint`` again with a cluster key (every message sealed, as ``approxik run`` does), with the workers'
messaging share (CPU time outside rollouts / CPU time).
``--json`` prints the figures as JSON instead
(``{"capacity": {"<engines>": episodes_per_s}, "scaling": {"<workers>": episodes_per_s}, "engine_tier": {...},
"serve_processes": {"<n>": {...}}, "real": {...}, "real_joint": {...}, "real_joint_keyed": {...}}``).
"""
import argparse
import json
import math
import os
import resource
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
import zenoh

import approxik
import protocol
from benchmarks import ROOT
from benchmarks._table import print_table
from coordinator.experiment import ExperimentConfig
from coordinator.launcher import free_port, start_router
from coordinator.service import Coordinator
from coordinator.strategies import default_engines
from protocol import Keys
from protocol.auth import Keyring, new_cluster_key
from protocol.session import zenoh_config
from worker.main import Worker


def cpu_seconds(pid):
    """User + system CPU seconds of a process (Linux /proc)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def timed_serve(cfg, session, namespace, pids=(), engines=0, engine_cpu=None, keyring=None, serve_processes=1,
                config=None, steady=None):
    """Episodes per second and the CPU seconds of this process (with its serve processes) and of ``pids`` during
    the serve loop (with ``engine_cpu`` a list: the engine processes' CPU seconds are appended to it; with
    ``serve_processes`` > 1 they open sessions with ``config``, and ``steady``, a list, gets the episodes per second
    from when all of them were serving).
    """
    with tempfile.TemporaryDirectory() as out:
        coord = Coordinator(cfg, out, progress=False, engines=engines, serve_processes=serve_processes)
        assert coord.experiment.engines == engines
        engine_pids = [proc.pid for proc in getattr(coord.experiment.pool, "_procs", [])]
        before = [cpu_seconds(p) for p in pids]
        engines_before = [cpu_seconds(p) for p in engine_pids]
        c0 = time.process_time()
        k0 = resource.getrusage(resource.RUSAGE_CHILDREN)  # the serve processes, joined before serve() returns
        t0 = time.perf_counter()
        status = coord.serve(session, Keys(namespace), keyring=keyring, zenoh_config=config)
        dt = time.perf_counter() - t0
        k1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        own = time.process_time() - c0
        if serve_processes > 1:
            own += (k1.ru_utime - k0.ru_utime) + (k1.ru_stime - k0.ru_stime)
            if steady is not None:  # from when every serve process serves: (episodes / s, their CPU seconds)
                start = coord.shards.ready_at
                end = time.monotonic()
                steady.append(coord.experiment.total_episodes / (end - start) if start else float("nan"))
                steady.append(coord.shards.serving_cpu_s())
        others = [cpu_seconds(p) - b for p, b in zip(pids, before)]
        if engine_cpu is not None:
            engine_cpu.append(sum(cpu_seconds(p) - b for p, b in zip(engine_pids, engines_before)))
        coord.finish(status)
        assert status == "done", status
        return coord.experiment.total_episodes / dt, own, others


def in_process(cfg):
    with tempfile.TemporaryDirectory() as out:
        coord = Coordinator(cfg, out, progress=False)
        t0 = time.perf_counter()
        coord.run_in_process()
        dt = time.perf_counter() - t0
        coord.finish("done")
        return coord.experiment.total_episodes / dt


class SyntheticWorker(Worker):
    """The worker loop with an instant, deterministic reward (no problem is built, no rollout)."""

    def evaluate(self, task):
        w = task.weights
        self.evaluated += 1
        self.seconds_per_task = 1e-6  # reported with the next request: the scheduler sizes leases by it
        return protocol.Result(task.experiment, task.space, task.run, task.generation, task.index, task.attempt,
                               protocol.STATUS_OK, -float(w @ w) / len(w), "", self.worker_id, 0.0)


def synthetic_host(endpoint, namespace, count, prefix):
    """Run ``count`` synthetic workers (one Zenoh session each) in this process until SIGTERM."""
    import zenoh

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    sessions, threads, workers = [], [], []
    for i in range(count):
        session = zenoh.open(zenoh_config("client", [endpoint]))
        worker = SyntheticWorker(session, Keys(namespace), f"{prefix}-{i}", max_tasks=256)
        worker.stop = stop
        sessions.append(session)
        workers.append(worker)
        threads.append(threading.Thread(target=worker.run, daemon=True))
    for t in threads:
        t.start()
    stop.wait()
    for t in threads:
        t.join(30)
    for session in sessions:
        session.close()


def start_synthetic(endpoint, namespace, n_workers, env, hosts=4):
    """``n_workers`` synthetic workers spread over at most ``hosts`` processes."""
    procs = []
    per = [n_workers // hosts + (i < n_workers % hosts) for i in range(min(hosts, n_workers))]
    for h, count in enumerate(per):
        procs.append(subprocess.Popen([sys.executable, "-m", "benchmarks.service", "--synthetic-host", endpoint,
                                       namespace, str(count), f"s{h}"], env=env, cwd=ROOT))
    return procs


def stop_all(procs):
    for p in procs:
        p.terminate()
    for p in procs:
        try:
            p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()


def unit_costs(repeats=200):
    """What one generation of CMA-ES and one message cost in this process: {"cma_ms_per_generation": {n: ms},
    "protocol_us": {...}}. CMA-ES: the mean over ``repeats`` generations (it includes the eigendecompositions,
    every 11-12 generations, which a median would leave out); messages: the median of ``repeats``."""
    from coordinator.strategies import Strategies, one_blas_thread

    out = {"cma_ms_per_generation": {}, "protocol_us": {}}
    for n in (350, 300):
        for preset in ("reference", "pycma"):
            st = Strategies({"cma": preset, "cma_options": {}, "popsize": 21, "episodes": 21 * 10**6},
                            {("s", 0): (np.zeros(n), 1.0)})
            X = st.ask(("s", 0))
            times = []
            with one_blas_thread():  # as while a job runs
                for g in range(repeats):
                    t0 = time.perf_counter()
                    X = st.tell(("s", 0), g, [-float(x @ x) for x in X])
                    times.append(time.perf_counter() - t0)
            out["cma_ms_per_generation"][f"{preset} n={n}"] = 1e3 * float(np.mean(times))
    problem_spec = approxik.make_problem("viapoint", "cartesian-approx").spec
    tasks = [protocol.Task("e" * 16, "cartesian-approx", 0, 0, i, 1, problem_spec, "k" * 16, np.zeros(300))
             for i in range(32)]
    lease = protocol.Lease(1, 60.0, tasks, protocol.new_token())
    results = protocol.ResultBatch("w", 1, [protocol.Result("e" * 16, "cartesian-approx", 0, 0, i, 1,
                                                            protocol.STATUS_OK, -1.0, "", "w", 0.002)
                                            for i in range(32)], lease.token)
    lease_bytes, result_bytes = protocol.encode(lease), protocol.encode(results)
    for name, fn in (("encode lease of 32 tasks", lambda: protocol.encode(lease)),
                     ("decode lease of 32 tasks", lambda: protocol.decode(lease_bytes)),
                     ("encode 32 results", lambda: protocol.encode(results)),
                     ("decode 32 results", lambda: protocol.decode(result_bytes))):
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        out["protocol_us"][name] = 1e6 * float(np.median(times))
    return out


def _best_time(fn, repeats):
    """The fastest of ``repeats`` calls of ``fn`` [s] (the cost of the work, without the machine's noise)."""
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def cmaes_floor(repeats=20):
    """What the reference CMA-ES's rules cost at this core's own speed, per episode, against what it measures.

    For viapoint's sizes (n = 350 joint, 300 Cartesian), in one BLAS thread: the parts of a generation of 21 as
    :class:`coordinator.cmaes.ReferenceCMAES` runs them (its ``RandomState`` draws, the sampling product
    ``(Z D) B^T``, one ``tell`` without a decomposition, the eigendecomposition ``numpy.linalg.eigh`` of C every
    ``eigen_gap`` generations), each the fastest of ``repeats``; and the machine's rate for a square n x n matrix
    product (dgemm, 2 n^3 flops), the fastest this core does. ``bound_us_per_episode`` is what the rules would cost
    if every product and the eigendecomposition ran at that rate (the eigendecomposition counted at its smallest
    flop count, 10/3 n^3: 4/3 n^3 to reduce C to tridiagonal form and 2 n^3 to transform the eigenvectors back),
    with the draws as measured (the reference's generator decides them).
    """
    from coordinator.strategies import one_blas_thread

    with one_blas_thread():
        return {str(n): _cmaes_parts(n, repeats) for n in (350, 300)}


def _cmaes_parts(n, repeats):
    from coordinator.cmaes import ReferenceCMAES

    es = ReferenceCMAES(np.zeros(n), 1.0, 21, 0)
    while es.count_eigen == 0:  # past the first decomposition: sampling uses B and D from then on
        X = es.ask()
        es.tell(X, np.sum(X**2, axis=1))
    tells = []  # generations whose tell did not decompose
    for _ in range(repeats):
        X = es.ask()
        before, t0 = es.count_eigen, time.perf_counter()
        es.tell(X, np.sum(X**2, axis=1))
        if es.count_eigen == before:
            tells.append(time.perf_counter() - t0)
    rng = np.random.RandomState(1)
    Z, C = rng.randn(21, n), es.C
    A, B = np.random.rand(n, n), np.random.rand(n, n)
    rate = 2 * n**3 / _best_time(lambda: A @ B, repeats)  # flop / s
    parts = {"randn": _best_time(lambda: rng.randn(21, n), repeats),
             "sampling": _best_time(lambda: (Z * es.D) @ es.B.T, repeats),
             "tell": min(tells),
             "eigh": _best_time(lambda: np.linalg.eigh(C, UPLO="L"), max(3, repeats // 4))}
    k = es.constants
    per_generation = parts["randn"] + parts["sampling"] + parts["tell"] + parts["eigh"] / k.eigen_gap
    bound = parts["randn"] + ((2 * 21 + k.mu + 1) * n**2 + (10 / 3) * n**3 / k.eigen_gap) / rate
    return {"gflop_per_s": rate / 1e9, "eigen_gap": k.eigen_gap, "part_us": {p: 1e6 * t for p, t in parts.items()},
            "us_per_episode": 1e6 * per_generation / 21, "bound_us_per_episode": 1e6 * bound / 21}


def engine_tier(max_engines, runs, generations=60, repeats=3):
    """Episodes per second of the strategy pool alone (no Zenoh, no workers): this process tells each run its
    rewards (-|x|^2 of its candidates) as soon as the run's next generation arrives, for 0..``max_engines`` engines;
    {"<engines>": {"episodes_per_s": ..., "engines_cpu_us_per_episode": ..., "driver_cpu_us_per_episode": ...}}
    (the median of ``repeats`` by rate). Viapoint's sizes: ``runs`` runs of 350 weights (joint) and of 300
    (cartesian-approx).
    """
    from coordinator.strategies import make_pool, one_blas_thread

    config = {"cma": "reference", "cma_options": {}, "popsize": 21, "episodes": 21 * generations}
    starts = {(space, r): (np.zeros(n), 1.0) for space, n in (("joint", 350), ("cartesian-approx", 300))
              for r in range(runs)}
    out = {}
    for engines in range(max_engines + 1):
        trials = []
        for _ in range(repeats):
            pool = make_pool(config, starts, engines)
            try:
                pids = [proc.pid for proc in getattr(pool, "_procs", [])]
                X = pool.start()
                before = [cpu_seconds(p) for p in pids]
                c0, t0 = time.process_time(), time.perf_counter()
                episodes, running = 0, len(X)
                with one_blas_thread():  # as the serve loop runs
                    for key, x in X.items():
                        pool.tell(key, 0, [-float(v @ v) for v in x])
                        episodes += len(x)
                    while running:
                        for key, generation, x, _ in pool.collect(timeout=1.0):
                            if x is None:
                                running -= 1
                                continue
                            pool.tell(key, generation, [-float(v @ v) for v in x])
                            episodes += len(x)
                dt = time.perf_counter() - t0
                driver = time.process_time() - c0
                engines_cpu = sum(cpu_seconds(p) - b for p, b in zip(pids, before))
            finally:
                pool.close()
            trials.append({"episodes_per_s": episodes / dt, "engines_cpu_us_per_episode": 1e6 * engines_cpu / episodes,
                           "driver_cpu_us_per_episode": 1e6 * driver / episodes})
        trials.sort(key=lambda t: t["episodes_per_s"])
        out[str(engines)] = trials[len(trials) // 2]
    return out


def real_workers(args, session, endpoint, env, space, engines, keyring=None):
    """1 vs 2 real workers on viapoint in ``space``: {"1": {"episodes_per_s", "messaging_share"}, "2": {...}}; with
    a ``keyring``, workers with credentials of its cluster key (every message sealed).
    """
    real = ExperimentConfig(problem="viapoint", spaces=[space], runs=args.real_runs, episodes=args.real_episodes)
    warm_real = ExperimentConfig(problem="viapoint", spaces=[space], runs=2, episodes=42)
    out = {}
    for n in (1, 2):
        ns = f"cap-real-{space}-{n}"
        if keyring is not None:
            ns += "-keyed"
        workers = [subprocess.Popen([sys.executable, "-m", "worker", "--connect", endpoint, "--namespace", ns,
                                     "--id", f"r{i}", "--log-level", "INFO"],
                                    env=env if keyring is None else
                                    dict(env, APPROXIK_CREDENTIAL=keyring.credential(f"r{i}").text()),
                                    stderr=subprocess.PIPE, text=True) for i in range(n)]
        try:
            timed_serve(warm_real, session, ns, engines=engines, keyring=keyring)
            with tempfile.TemporaryDirectory() as folder:
                coord = Coordinator(real, folder, progress=False, engines=engines)
                t0 = time.perf_counter()
                status = coord.serve(session, Keys(ns), keyring=keyring)
                dt = time.perf_counter() - t0
                coord.finish(status)
            out[str(n)] = {"episodes_per_s": real.runs * real.episodes / dt}
        finally:
            stop_all(workers)
        # each worker logs its CPU time inside and outside the rollouts when it stops
        shares = []
        for w in workers:
            for line in w.stderr.read().splitlines():
                if "outside rollouts" in line:
                    shares.append(float(line.rsplit("(", 1)[1].split("%")[0]) / 100.0)
        out[str(n)]["messaging_share"] = max(shares) if shares else float("nan")
    return out


def capacity(args):
    """The coordinator's capacity with synthetic workers, and 1 vs 2 real workers on cartesian-approx and joint."""
    port = free_port()
    router = start_router(port)
    endpoint = f"tcp/127.0.0.1:{port}"
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    spaces = ["joint", "cartesian-approx"]
    cfg = ExperimentConfig(problem="viapoint", spaces=spaces, runs=args.runs, episodes=args.episodes)
    warm = ExperimentConfig(problem="viapoint", spaces=spaces, runs=2, episodes=42)
    out = {"capacity": {}, "scaling": {}, "real": {}, "real_joint": {}, "costs": unit_costs(),
           "cmaes_floor": cmaes_floor(), "engine_tier": engine_tier(args.max_engines, args.runs)}
    n_total = len(spaces) * args.runs * args.episodes  # episodes per measurement
    try:
        with zenoh.open(zenoh_config("client", [endpoint])) as session:
            # 1..N engines, a fixed number of synthetic workers
            out["cpu_us_per_episode"] = {}
            for engines in range(0, args.max_engines + 1):
                ns = f"cap-e{engines}"
                procs = start_synthetic(endpoint, ns, args.capacity_workers, env)
                try:
                    timed_serve(warm, session, ns, engines=engines)
                    trials = []
                    for _ in range(args.repeats):  # the machine is noisy: the median of a few runs
                        engine_cpu = []
                        rate, own, others = timed_serve(cfg, session, ns, [router.pid] + [p.pid for p in procs],
                                                        engines=engines, engine_cpu=engine_cpu)
                        # where the CPU goes, per episode: the serve loop's process, the engines, router, workers
                        trials.append((rate, {"serve": 1e6 * own / n_total, "engines": 1e6 * engine_cpu[0] / n_total,
                                              "router": 1e6 * others[0] / n_total,
                                              "synthetic workers": 1e6 * sum(others[1:]) / n_total}))
                    trials.sort(key=lambda t: t[0])
                    rate, cpu = trials[len(trials) // 2]
                    out["capacity"][str(engines)] = rate
                    out["cpu_us_per_episode"][str(engines)] = cpu
                finally:
                    stop_all(procs)
            # the same with several serve processes (each with the CMA-ES of its runs, no engines)
            out["serve_processes"] = {}
            config = str(zenoh_config("client", [endpoint]))
            for n in args.serve_processes:
                ns = f"cap-s{n}"
                procs = start_synthetic(endpoint, ns, args.capacity_workers, env)
                try:
                    timed_serve(warm, session, ns, serve_processes=n, config=config)
                    trials = []
                    for _ in range(args.repeats):
                        steady = []
                        rate, own, others = timed_serve(cfg, session, ns, [router.pid] + [p.pid for p in procs],
                                                        serve_processes=n, config=config, steady=steady)
                        trials.append({"episodes_per_s": rate, "episodes_per_s_serving": steady[0],
                                       "serving_cpu_us_per_episode": 1e6 * steady[1] / n_total,
                                       "cpu_us_per_episode": {"serve": 1e6 * own / n_total,
                                                              "router": 1e6 * others[0] / n_total,
                                                              "synthetic workers": 1e6 * sum(others[1:]) / n_total}})
                    trials.sort(key=lambda t: t["episodes_per_s"])
                    out["serve_processes"][str(n)] = trials[len(trials) // 2]
                finally:
                    stop_all(procs)
            # 1..64 synthetic workers, the default engines
            engines = default_engines()
            for n in args.workers:
                ns = f"cap-w{n}"
                procs = start_synthetic(endpoint, ns, n, env)
                try:
                    timed_serve(warm, session, ns, engines=engines)
                    rates = sorted(timed_serve(cfg, session, ns, engines=engines)[0] for _ in range(args.repeats))
                    out["scaling"][str(n)] = rates[len(rates) // 2]
                finally:
                    stop_all(procs)
            # 1 vs 2 real workers, cartesian-approx and joint, in the same run
            for space, key in (("cartesian-approx", "real"), ("joint", "real_joint")):
                out[key] = real_workers(args, session, endpoint, env, space, engines)
            # and joint again with a cluster key (what approxik run does): the cost of sealing every message
            out["real_joint_keyed"] = real_workers(args, session, endpoint, env, "joint", engines,
                                                   Keyring(new_cluster_key()))
    finally:
        router.terminate()
        router.wait(10)
    out["setup"] = {"problem": "viapoint", "spaces": spaces, "runs": args.runs, "episodes": args.episodes,
                    "episodes_per_measurement": n_total, "capacity_workers": args.capacity_workers,
                    "default_engines": default_engines(), "cores": os.cpu_count()}
    return out


def print_capacity(out):
    cap, scal = out["capacity"], out["scaling"]
    print_table(["cost", "time"], [[k, f"{v:.2f} ms"] for k, v in out["costs"]["cma_ms_per_generation"].items()]
                + [[k, f"{v:.0f} us"] for k, v in out["costs"]["protocol_us"].items()],
                title="CMA-ES tell + ask of one generation of 21 (mean), and messages (median; one process)")
    floor = out.get("cmaes_floor", {})  # (figures saved before it was measured have none)
    if floor:
        rows = []
        for n, f in floor.items():
            us = f["part_us"]
            rows.append([n, f"{f['gflop_per_s']:.1f} Gflop/s", f"{us['randn']:.0f} us", f"{us['sampling']:.0f} us",
                         f"{us['tell']:.0f} us", f"{us['eigh'] / 1e3:.2f} ms (k = {f['eigen_gap']})",
                         f"{f['us_per_episode']:.0f}", f"{f['bound_us_per_episode']:.0f}"])
        print_table(["n", "dgemm rate", "randn", "sampling", "tell", "eigh (every k generations)",
                     "CMA-ES us / episode", "at the dgemm rate us / episode"], rows,
                    title="Reference CMA-ES: the parts of one generation of 21 (fastest of several, one BLAS "
                          "thread), and their cost if the products and the eigendecomposition (10/3 n^3 flops) ran at "
                          "this core's n x n dgemm rate")
    tier = out["engine_tier"]
    base = "1" if "1" in tier else next(iter(tier))  # --max-engines 0 measures no engine process
    print_table(["engines (0: in this process)", "episodes / s", f"vs {base} engine(s)", "engines CPU us / episode",
                 "driver CPU us / episode"],
                [[e, f"{t['episodes_per_s']:.0f}", f"{t['episodes_per_s'] / tier[base]['episodes_per_s']:.2f} x",
                  f"{t['engines_cpu_us_per_episode']:.0f}", f"{t['driver_cpu_us_per_episode']:.0f}"]
                 for e, t in tier.items()],
                title="Strategy pool alone (CMA-ES of all runs, no Zenoh, no workers)")
    base = "1" if "1" in cap else next(iter(cap))
    print_table(["engines (0: in the serve loop's process)", "episodes / s", f"vs {base} engine(s)"],
                [[e, f"{v:.0f}", f"{v / cap[base]:.2f} x"] for e, v in cap.items()],
                title=f"Coordinator capacity ({out['setup']['capacity_workers']} synthetic workers, "
                      f"{out['setup']['cores']} cores)")
    cpu = out.get("cpu_us_per_episode", {})
    if cpu:
        parts = list(next(iter(cpu.values())))
        cores = out["setup"]["cores"]
        print_table(["engines"] + [f"{p} us / episode" for p in parts] + ["total", f"{cores} cores / total"],
                    [[e] + [f"{c[p]:.0f}" for p in parts] + [f"{sum(c.values()):.0f}",
                                                            f"{cores * 1e6 / sum(c.values()):.0f} / s"]
                     for e, c in cpu.items()],
                    title="CPU time per episode in the capacity runs (last column: the rate at which the "
                          "machine's cores would be busy)")
    sp = out.get("serve_processes", {})
    if sp:
        parts = list(next(iter(sp.values()))["cpu_us_per_episode"])
        print_table(["serve processes", "episodes / s", "episodes / s once serving"]
                    + [f"{p} us / episode" for p in parts] + ["serve processes once serving us / episode"],
                    [[n, f"{t['episodes_per_s']:.0f}", f"{t['episodes_per_s_serving']:.0f}"]
                     + [f"{t['cpu_us_per_episode'][p]:.0f}" for p in parts]
                     + [f"{t.get('serving_cpu_us_per_episode', float('nan')):.0f}"] for n, t in sp.items()],
                    title=f"Several serve processes ({out['setup']['capacity_workers']} synthetic workers; serve: "
                          "the leader and its serve processes with their start-up, each with the CMA-ES of its "
                          "runs)")
    first = next(iter(scal.values()))
    print_table(["synthetic workers", "episodes / s", "vs 1 worker"],
                [[n, f"{v:.0f}", f"{v / first:.2f} x"] for n, v in scal.items()],
                title=f"Scaling with synthetic workers ({out['setup']['default_engines']} engine(s))")
    for key, space in (("real", "cartesian-approx"), ("real_joint", "joint"),
                       ("real_joint_keyed", "joint, cluster key")):
        rows = out.get(key)
        if rows:
            print_table([f"real workers ({space})", "episodes / s", "vs 1 worker", "worker messaging share"],
                        [[n, f"{r['episodes_per_s']:.0f}", f"{r['episodes_per_s'] / rows['1']['episodes_per_s']:.2f} x",
                          f"{100 * r['messaging_share']:.1f} %"] for n, r in rows.items()],
                        title="Real workers in the same run (worker messaging share: the largest worker's CPU time "
                              "outside rollouts, over its life)")


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--synthetic-host":
        endpoint, namespace, count, prefix = sys.argv[2:6]
        return synthetic_host(endpoint, namespace, int(count), prefix)
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=None, help="runs per space (default: 20, --capacity: 10)")
    parser.add_argument("--episodes", type=int, default=None, help="episodes per run (default: 420, --capacity: 1050)")
    parser.add_argument("--spaces", nargs="*", default=["joint", "cartesian-approx"])
    parser.add_argument("--capacity", action="store_true", help="measure the coordinator with synthetic workers")
    parser.add_argument("--json", action="store_true", help="with --capacity: print the figures as JSON")
    parser.add_argument("--from-json", metavar="FILE", default=None,
                        help="print the tables of figures saved by --capacity --json (measures nothing)")
    parser.add_argument("--max-engines", type=int, default=2, help="--capacity: 0..N engines (default: 2)")
    parser.add_argument("--capacity-workers", type=int, default=8,
                        help="--capacity: synthetic workers of the engines table (default: 8)")
    parser.add_argument("--workers", type=int, nargs="*", default=[1, 2, 4, 8, 16, 32, 64, 100],
                        help="--capacity: synthetic worker counts of the scaling table")
    parser.add_argument("--serve-processes", type=int, nargs="*", default=[2],
                        help="--capacity: serve-process counts measured with the engines table's workers (default: 2)")
    parser.add_argument("--repeats", type=int, default=3, help="--capacity: runs per figure (the median counts)")
    parser.add_argument("--real-runs", type=int, default=20)
    parser.add_argument("--real-episodes", type=int, default=210)
    parser.add_argument("--quick", action="store_true", help="2 runs x 42 episodes, one space (with --capacity: 1 run, "
                                                             "1 engine, 2 and 3 synthetic workers, once; a smoke test)")
    args = parser.parse_args()
    if args.quick:
        args.runs, args.episodes = args.runs or (1 if args.capacity else 2), args.episodes or 42
        args.spaces, args.repeats, args.max_engines = args.spaces[:1], 1, 1
        args.capacity_workers, args.workers, args.real_runs, args.real_episodes = 2, [1, 3], 1, 42
    if args.from_json:
        try:
            with open(args.from_json) as f:
                out = json.load(f)
        except (OSError, ValueError) as exc:
            parser.error(f"--from-json: cannot read {args.from_json!r} ({exc}); expected the output of "
                         "--capacity --json")
        print_capacity(out)
        return None
    if args.capacity:
        args.runs = args.runs or 10
        args.episodes = args.episodes or 1050
        out = capacity(args)
        if args.json:
            print(json.dumps(out, indent=1))
        else:
            print_capacity(out)
        return None
    args.runs = args.runs or 20
    args.episodes = args.episodes or 420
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
