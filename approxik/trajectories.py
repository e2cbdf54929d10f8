"""Built-in pose trajectories for comparing IK solvers (``approxik compare-ik``).

* ``line``: a straight line x = 0.6 m, z = 0.5 m, y from -0.9 to 0.9 m, flange pointing down; both ends are
  out of reach.
* ``viapoint``: the viapoint problem's via points joined by straight segments over 1 s, flange pointing down.
* ``spiral``: 3 turns around (0.45, 0, 0.5) m in the plane z = 0.5 m with the radius growing from 0 to 0.6 m,
  flange pointing down; the outer part is out of reach (the arm reaches 0.9 m from its shoulder at
  z = 0.36 m, less with the flange pointing down).
"""
import numpy as np

from .problems.viapoint import FIELDS

__all__ = ["TRAJECTORIES", "trajectory"]

DOWN = np.array([0.0, 1.0, 0.0, 0.0])  # 180 degrees about x: the flange's z axis points down


def _line(n):
    P = np.zeros((n, 7))
    P[:, 0] = 0.6
    P[:, 1] = np.linspace(-0.9, 0.9, n)
    P[:, 2] = 0.5
    P[:, 3:] = DOWN
    return P


def _viapoint(n):
    via = np.asarray(FIELDS["viapoints"].default)
    t = np.linspace(0.0, 1.0, n)
    P = np.empty((n, 7))
    for k in range(3):
        P[:, k] = np.interp(t, via[:, 0], via[:, 1 + k])
    P[:, 3:] = DOWN
    return P


def _spiral(n):
    s = np.linspace(0.0, 1.0, n)
    angle = 3 * 2 * np.pi * s
    r = 0.6 * s
    P = np.empty((n, 7))
    P[:, 0] = 0.45 + r * np.cos(angle)
    P[:, 1] = r * np.sin(angle)
    P[:, 2] = 0.5
    P[:, 3:] = DOWN
    return P


TRAJECTORIES = {"line": _line, "viapoint": _viapoint, "spiral": _spiral}


def trajectory(name, n_steps=None):
    """Poses (n_steps, 7) of a built-in trajectory (default lengths: line 200, viapoint 101, spiral 500)."""
    if name not in TRAJECTORIES:
        raise ValueError(f"Unknown trajectory {name!r}; expected one of {', '.join(TRAJECTORIES)}")
    default = {"line": 200, "viapoint": 101, "spiral": 500}[name]
    n = default if n_steps is None else int(n_steps)
    if n < 2:
        raise ValueError(f"Expected at least 2 steps, got {n}")
    return TRAJECTORIES[name](n)
