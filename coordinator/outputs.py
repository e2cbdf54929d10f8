"""Result files of an experiment: ``episodes.parquet`` (one row per episode) and ``summary.json``."""
from __future__ import annotations

import json
import platform
from importlib.metadata import PackageNotFoundError, version

import msgpack
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

import approxik
from approxik.analysis import best_so_far_curves, sem
from approxik.environment import numerical_environment

from . import cmaes
from .journal import atomic_write

__all__ = ["SUMMARY_EPISODES", "episode_table", "sem", "summary", "write_episodes", "write_summary"]

#: Episodes at which the summary reports the mean and standard error of the best-so-far reward.
SUMMARY_EPISODES = (21, 100, 200, 500, 1000, 2000, 5000)

COLUMNS = ("problem", "space", "run", "generation", "candidate", "episode", "reward", "best_so_far", "status",
           "worker", "eval_seconds", "attempts")


def episode_table(config, records):
    """Columns (dict of lists) of all episodes in journal ``records``, sorted by space, run and episode."""
    rows = []
    for rec in records:
        for i, (reward, info) in enumerate(zip(rec["rewards"], rec["info"])):
            info = info or {}
            rows.append((rec["space"], rec["run"], rec["generation"], i, rec["generation"] * config.popsize + i + 1,
                         float(reward), info.get("status", "ok"), info.get("worker", ""),
                         float(info.get("eval_seconds", 0.0)), int(info.get("attempts", 1))))
    order = {s: k for k, s in enumerate(config.spaces)}
    rows.sort(key=lambda r: (order.get(r[0], 99), r[1], r[4]))
    cols = {c: [] for c in COLUMNS}
    best = None
    last = None
    for space, run, gen, cand, ep, reward, status, worker, secs, attempts in rows:
        if (space, run) != last:
            best, last = -np.inf, (space, run)
        best = max(best, reward)
        for c, v in zip(COLUMNS, (config.problem, space, run, gen, cand, ep, reward, best, status, worker, secs,
                                  attempts)):
            cols[c].append(v)
    return cols


def write_episodes(path, config, records):
    """Write ``episodes.parquet`` atomically."""
    cols = episode_table(config, records)
    types = {"run": pa.int32(), "generation": pa.int32(), "candidate": pa.int32(), "episode": pa.int32(),
             "reward": pa.float64(), "best_so_far": pa.float64(), "eval_seconds": pa.float64(),
             "attempts": pa.int32()}
    table = pa.table({c: pa.array(v, type=types.get(c, pa.string())) for c, v in cols.items()})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    atomic_write(path, sink.getvalue().to_pybytes())
    return cols


def summary(config, cols, wall_seconds, status, counters, versions=None, cma_effective=None):
    """The summary dict: options, versions, the effective CMA-ES settings, per-space statistics, timing and fault
    counters.
    """
    spaces = {}
    for space in config.spaces:
        curves = best_so_far_curves(cols, space)
        at = {}
        if curves.size:
            for e in sorted(set(SUMMARY_EPISODES) | {config.episodes}):
                if e <= curves.shape[1]:
                    v = curves[:, e - 1]
                    at[str(e)] = {"mean": float(np.mean(v)), "sem": sem(v)}
        n_failed = sum(1 for s, st in zip(cols["space"], cols["status"]) if s == space and st != "ok")
        spaces[space] = {"runs": int(curves.shape[0]), "episodes": int(curves.shape[1]) if curves.size else 0,
                         "best_so_far": at, "failed_episodes": n_failed}
    n = len(cols["reward"])
    failed = [{"space": cols["space"][i], "run": cols["run"][i], "episode": cols["episode"][i],
               "generation": cols["generation"][i], "candidate": cols["candidate"][i], "status": cols["status"][i],
               "attempts": cols["attempts"][i]}
              for i in range(n) if cols["status"][i] != "ok"]
    out = {
        "experiment": config.experiment_id,
        "status": status,
        "options": config.to_dict(),
        "cma": {"preset": getattr(config, "cma", None), "effective": cma_effective or {}},
        "versions": versions or _versions(),
        "environment": numerical_environment(),
        "spaces": spaces,
        "episodes": n,
        "wall_seconds": wall_seconds,
        "episodes_per_second": n / wall_seconds if wall_seconds > 0 else 0.0,
        "counters": counters,
        "failed_episodes": failed,
        "approxik": approxik.__version__,
    }
    return out


def _versions():
    v = {"python": platform.python_version(), "approxik": approxik.__version__, "numpy": np.__version__,
         "cma": cmaes.cma.__version__, "msgpack": ".".join(map(str, msgpack.version))}
    for dist in ("eclipse-zenoh", "numba", "scipy", "pybullet", "pin", "rerun-sdk"):
        try:
            v[dist] = version(dist)
        except PackageNotFoundError:  # pragma: no cover
            v[dist] = "not installed"
    return v


def write_summary(path, data):
    """Write ``summary.json`` atomically (sorted keys, indented)."""
    atomic_write(path, json.dumps(data, indent=2, sort_keys=True) + "\n")
