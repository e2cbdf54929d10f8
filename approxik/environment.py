"""The numerical environment a result was computed in: the versions of the packages that compute rewards and the
CPU they ran on.

Rewards are pure functions of (spec, weights) within one environment, and an experiment's CMA-ES runs are pure
functions of the rewards. Another machine may round differently: the C library picks its ``sin``, ``cos``, ``exp``,
... by the CPU's features (FMA, AVX2), which changes rewards in their last bits, and OpenBLAS picks its kernels by
the CPU, which changes CMA-ES's samples from its second generation on. ``summary.json`` and the test fixtures
record :func:`numerical_environment`, and :func:`same_numerics` says whether two records promise the same bits.

>>> env = numerical_environment()
>>> same_numerics(env, env)
True
"""
from __future__ import annotations

import platform
from importlib.metadata import PackageNotFoundError, version

__all__ = ["NUMERICAL_PACKAGES", "numerical_environment", "numerics_differences", "same_numerics"]

#: The distributions whose code computes an episode's reward (and CMA-ES's samples).
NUMERICAL_PACKAGES = ("numpy", "scipy", "numba", "llvmlite", "pin", "libpinocchio", "eigenpy", "pybullet", "cma")

#: The CPU features by which the C library's and NumPy's math functions choose their code.
_MATH_FEATURES = ("sse4.1", "sse4.2", "avx", "avx2", "fma", "fma4", "avx512f")


def _version(dist):
    try:
        return version(dist)
    except PackageNotFoundError:
        return None


def _cpu():
    """The CPU as the kernels see it: LLVM's name for it and its math features, numba's target, NumPy's SIMD
    features, OpenBLAS's kernel set.
    """
    cpu: dict = {"llvm_host": None, "features": [], "numba_target": None, "numpy_simd": [], "blas": None}
    try:
        import llvmlite.binding as ll
        import numba

        cpu["llvm_host"] = ll.get_host_cpu_name()
        flags = ll.get_host_cpu_features()
        cpu["features"] = sorted(f for f in _MATH_FEATURES if flags.get(f, False))
        cpu["numba_target"] = getattr(numba.config, "CPU_NAME", None) or cpu["llvm_host"]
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
        ``python`` (major.minor version), ``machine`` (e.g. ``x86_64``), ``libc`` (e.g. ``glibc 2.36``),
        ``packages`` (distribution -> version or None for :data:`NUMERICAL_PACKAGES`) and ``cpu``: ``llvm_host``
        (the CPU's name, e.g. ``znver3``), ``features`` (its math features), ``numba_target``, ``numpy_simd`` and
        ``blas`` (OpenBLAS's version and kernel set).
    """
    return {"python": ".".join(platform.python_version_tuple()[:2]), "machine": platform.machine(),
            "libc": " ".join(platform.libc_ver()).strip() or None,
            "packages": {d: _version(d) for d in NUMERICAL_PACKAGES}, "cpu": _cpu()}


def _decisive(env):
    cpu = env.get("cpu") or {}
    return {"python": env.get("python"), "machine": env.get("machine"), "libc": env.get("libc"),
            "packages": env.get("packages") or {},
            "cpu": {"llvm_host": cpu.get("llvm_host"), "features": cpu.get("features"), "blas": cpu.get("blas")}}


def numerics_differences(a: dict, b: dict) -> list[str]:
    """The decisive entries in which two :func:`numerical_environment` records differ, as ``"key: a != b"``."""
    da, db = _decisive(a), _decisive(b)
    out = []
    for key in da:
        va, vb = da[key], db[key]
        if isinstance(va, dict):
            out += [f"{key}.{k}: {va.get(k)} != {vb.get(k)}" for k in sorted(set(va) | set(vb))
                    if va.get(k) != vb.get(k)]
        elif va != vb:
            out.append(f"{key}: {va} != {vb}")
    return out


def same_numerics(a: dict, b: dict) -> bool:
    """Whether results computed in environment ``a`` are promised to be bit-identical to those of ``b``: the same
    Python, architecture, C library, versions of :data:`NUMERICAL_PACKAGES`, CPU model, math features and OpenBLAS
    kernels.

    Measured (see "Reproducibility" in the README): on one CPU the rewards of fixed policies had the same bits with
    numba 0.59 to 0.68, NumPy 1.26 to 2.4, SciPy 1.11 to 1.17 and pinocchio 3.3 to 4.1, with numba targeting a
    generic x86-64 and with NumPy's AVX2/FMA3 loops off; with the C library's FMA/AVX2 variants off, or on another
    CPU, they differed in their last bits, and with OpenBLAS's kernels of another CPU the experiments' CMA-ES
    samples differed from the second generation on. The promise is kept conservative: every entry that was not
    shown to be irrelevant counts.
    """
    return not numerics_differences(a, b)
