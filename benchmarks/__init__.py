"""Benchmark scripts that print Markdown tables, run from the repository's root as ``python -m benchmarks.NAME``
(``ik``, ``ik_fidelity``, ``rollout``, ``pouring_sigma``, ``service``, ``faults``, ``multihost``); ``--quick``
runs each at a smoke-test size (the slow test tier runs them all so), ``--help`` lists its options.
"""
import os

#: The repository's root: benchmarks read its fixtures and start its modules as processes from there.
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
