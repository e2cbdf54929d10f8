"""The coordinator: CMA-ES jobs served to stateless workers over Zenoh (see :mod:`coordinator.service`), and the
Python API to run them: :class:`coordinator.api.Experiment` and :class:`coordinator.api.Results`, also importable
from here (loaded on first use, so that the command lines start without them).
"""

__all__ = ["Experiment", "Results"]


def __getattr__(name):
    if name in __all__:
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module 'coordinator' has no attribute {name!r}")
