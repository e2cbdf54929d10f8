"""The numerical environment a result was computed in: the versions of the packages that compute rewards and the
CPU they ran on.

Rewards are pure functions of (spec, weights) within one environment; another install may round differently (other
numba/LLVM code generation, other NumPy or OpenBLAS kernels). ``summary.json`` and the test fixtures record
:func:`numerical_environment`, and :func:`same_numerics` says whether two records promise the same bits.

>>> env = numerical_environment()
>>> same_numerics(env, env)
True
"""
from __future__ import annotations

import platform
from importlib.metadata import PackageNotFoundError, version

__all__ = ["NUMERICAL_PACKAGES", "numerical_environment", "same_numerics", "numerics_differences"]

#: The distributions whose code computes an episode's reward (and CMA-ES's samples).
NUMERICAL_PACKAGES = ("numpy", "scipy", "numba", "llvmlite", "pin", "libpinocchio", "eigenpy", "pybullet", "cma")

#: The keys of :func:`numerical_environment` that decide the bits of a reward.
_DECISIVE = ("python", "machine", "packages", "numpy_avx512")


def _version(dist):
    try:
        return version(dist)
    except PackageNotFoundError:
        return None


def _cpu():
    """The CPU as the kernels see it: LLVM's name for it, numba's target, NumPy's SIMD features, OpenBLAS's
    kernel set.
    """
    cpu = {"llvm_host": None, "numba_target": None, "numpy_simd": [], "blas": None}
    try:
        import llvmlite.binding as ll
        import numba

        cpu["llvm_host"] = ll.get_host_cpu_name()
        cpu["numba_target"] = numba.config.CPU_NAME or cpu["llvm_host"]
    except Exception:  # pragma: no cover - numba not importable
        pass
    try:
        from numpy._core._multiarray_umath import __cpu_features__

        cpu["numpy_simd"] = sorted(k for k, on in __cpu_features__.items() if on)
    except Exception:  # pragma: no cover - another NumPy layout
        pass
    try:
        from threadpoolctl import threadpool_info

        blas = [i for i in threadpool_info() if i.get("user_api") == "blas"]
        if blas:
            cpu["blas"] = {k: blas[0].get(k) for k in ("internal_api", "version", "architecture")}
    except Exception:  # pragma: no cover
        pass
    return cpu


def numerical_environment() -> dict:
    """What decides the bits of a computed reward, as plain data (JSON-ready).

    Returns
    -------
    dict
        ``python`` (major.minor version), ``machine`` (e.g. ``x86_64``), ``packages`` (distribution -> version
        or None for :data:`NUMERICAL_PACKAGES`), ``cpu`` (``llvm_host``, ``numba_target``, ``numpy_simd``,
        ``blas``) and ``numpy_avx512`` (whether NumPy runs its AVX-512 loops).
    """
    cpu = _cpu()
    return {"python": ".".join(platform.python_version_tuple()[:2]), "machine": platform.machine(),
            "packages": {d: _version(d) for d in NUMERICAL_PACKAGES}, "cpu": cpu,
            # NumPy's AVX-512 loops of sin, cos, exp, ... round differently from its others
            "numpy_avx512": any(f.startswith("AVX512") for f in cpu["numpy_simd"])}


def numerics_differences(a: dict, b: dict) -> list[str]:
    """The decisive entries in which two :func:`numerical_environment` records differ, as ``"key: a != b"``."""
    out = []
    for key in _DECISIVE:
        va, vb = a.get(key), b.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            for k in sorted(set(va) | set(vb)):
                if va.get(k) != vb.get(k):
                    out.append(f"{key}.{k}: {va.get(k)} != {vb.get(k)}")
        elif va != vb:
            out.append(f"{key}: {va} != {vb}")
    return out


def same_numerics(a: dict, b: dict) -> bool:
    """Whether rewards computed in environment ``a`` are promised to be bit-identical to those of ``b``: the same
    Python, architecture, versions of :data:`NUMERICAL_PACKAGES` and use of NumPy's AVX-512 loops.

    The CPU model is otherwise not decisive: with the same versions the rewards had the same bits with numba
    targeting the host CPU or a generic x86-64, NumPy with its AVX2/FMA3 loops disabled and OpenBLAS's kernels for
    another CPU (see "Reproducibility" in the README). NumPy's AVX-512 loops were not available to that check.
    """
    return not numerics_differences(a, b)
