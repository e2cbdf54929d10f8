"""viapoint: pass through five via points on the way from start to goal, smoothly.

Return (the reference code's, which produced the published curves; the paper writes weights 10 / 1e-3 and sums of
absolute values): ``-penalty_via_point * sum_via |P[int(t / dt), :3] - via| - penalty_vel * sum_t |qd_t|
- penalty_acc * sum_t |qdd_t|`` with per-step Euclidean norms over the joints (see
:func:`approxik.problems._kinematic.joint_velocity_penalties`).
"""
import numpy as np

from ._kinematic import (
    REACHING_FIELDS,
    REACHING_SIGMA,
    check_reaching,
    joint_velocity_penalties,
    kinematic_rollout,
    rescale_reaching,
    scene_item,
    start_from_poses,
)
from ._schema import Field, ProblemDefinition

FIELDS = {
    **REACHING_FIELDS,
    "viapoints": Field([[0.0, -0.2, -0.5, 0.8], [0.1, -0.1, -0.5, 1.0], [0.45, 0.0, -0.5, 0.5],
                        [0.55, 0.1, -0.6, 0.6], [1.0, 0.2, -0.5, 0.8]], shape=(-1, 4), max_rows=100,
                       doc="rows (t [s], x, y, z [m])"),
    "penalty_via_point": Field(100.0, doc="weight of the via-point distances [1/m]"),
    "penalty_vel": Field(1e-4, doc="weight of the joint speeds [s/rad]"),
    "penalty_acc": Field(1e-5, doc="weight of the joint accelerations [s^2/rad]"),
}


def viapoint_reward(spec, Q, P):
    """Return of a viapoint episode (see the module docstring)."""
    vel, acc = joint_velocity_penalties(Q, spec["dt"])
    via = np.asarray(spec["viapoints"], dtype=np.float64).reshape(-1, 4)
    idx = [int(t / spec["dt"]) for t in via[:, 0]]
    dist = np.linalg.norm(P[idx, :3] - via[:, 1:], axis=1).sum()
    return float(-spec["penalty_vel"] * vel.sum() - spec["penalty_acc"] * acc.sum()
                 - spec["penalty_via_point"] * dist)


def scene(spec):
    """The via points, labelled with their times."""
    via = np.asarray(spec["viapoints"])
    return [scene_item("points", "viapoints", positions=via[:, 1:], radius=0.015, color=(255, 165, 0),
                       labels=[f"t = {t:g} s" for t in via[:, 0]])]


def rescale(spec, move, scale):
    """The via points move with the start and goal; their times stay."""
    via = np.asarray(spec["viapoints"], dtype=np.float64)
    return {**rescale_reaching(spec, move, scale),
            "viapoints": np.column_stack([via[:, 0], move(via[:, 1:])]).tolist()}


def check(spec):
    """Cross-field checks: non-zero quaternions, via-point times within the episode [0, execution_time]."""
    check_reaching(spec)
    times = [row[0] for row in spec["viapoints"]]
    if not times:
        raise ValueError("Expected at least one via point")
    bad = [t for t in times if not 0.0 <= t <= spec["execution_time"]]
    if bad:
        raise ValueError(f"Expected via-point times in [0, execution_time = {spec['execution_time']:g}] s, got "
                         f"{bad[:5]}")


DEFINITION = ProblemDefinition(
    name="viapoint", fields=FIELDS, initial_sigma=REACHING_SIGMA, budget=2000, thresholds=(-50.0, -20.0, -10.0),
    axes=("symlog", (-100, -5)), start=start_from_poses, rollout=kinematic_rollout(viapoint_reward), scene=scene,
    check=check, rank=0, widen_ylim=False, rescale=rescale)
