"""reach: put the flange on a target inside a shelf without touching the shelf's board above it.

Return: ``-penalty_target * |P[-1, :3] - target| - penalty_board * sum_t max(0, board_z + clearance - z_t)``
over the steps whose flange lies above the board's footprint, ``- penalty_vel * sum_t |qd_t|`` (joint speeds as
in viapoint). The episode is the kinematic one of the shipped problems, in any policy space and on any robot.
"""
import numpy as np

from approxik.problems import (
    Field,
    ProblemDefinition,
    joint_velocity_penalties,
    kinematic_rollout,
    pose,
    rescale_reaching,
    scene_item,
    start_from_poses,
)

DOWN = [0.0, 1.0, 0.0, 0.0]  # flange pointing down: 180 degrees about x

FIELDS = {
    "start": pose([0.3, -0.4, 0.9] + DOWN, "start pose of the DMP (x, y, z, qw, qx, qy, qz) [m]"),
    "goal": pose([0.5, 0.2, 0.6] + DOWN, "goal pose of the DMP [m]"),
    "target": Field([0.55, 0.25, 0.55], shape=(3,), doc="where the flange should end (x, y, z) [m]"),
    "board": Field([0.55, 0.1, 0.75, 0.15, 0.2], shape=(5,),
                   doc="the shelf's board: centre (x, y, z) and half sizes (x, y) [m]"),
    "clearance": Field(0.05, doc="distance the flange keeps below the board [m]"),
    "penalty_target": Field(100.0, doc="weight of the final distance to the target [1/m]"),
    "penalty_board": Field(100.0, doc="weight of the flange's height above the board's clearance [1/m]"),
    "penalty_vel": Field(1e-3, doc="weight of the joint speeds [s/rad]"),
}
INITIAL_SIGMA = {"joint": 200.0, "cartesian-approx": 100.0, "cartesian-exact": 100.0}


def under_board(spec, P):
    """Per step: how far the flange is above the board's clearance while inside its footprint [m] (0 elsewhere)."""
    x, y, z, hx, hy = spec["board"]
    inside = (np.abs(P[:, 0] - x) <= hx) & (np.abs(P[:, 1] - y) <= hy) & (P[:, 2] < z)
    return np.where(inside, np.maximum(0.0, P[:, 2] - (z - spec["clearance"])), 0.0)


def reward(spec, Q, P):
    """Return of a reach episode (see the module docstring)."""
    vel, _ = joint_velocity_penalties(Q, spec["dt"])
    miss = np.linalg.norm(P[-1, :3] - np.asarray(spec["target"]))
    return float(-spec["penalty_target"] * miss - spec["penalty_board"] * under_board(spec, P).sum()
                 - spec["penalty_vel"] * vel.sum())


def scene(spec):
    """The target and the board."""
    x, y, z, hx, hy = spec["board"]
    return [scene_item("points", "target", positions=[spec["target"]], radius=0.02, color=(0, 160, 0),
                       labels=["target"]),
            scene_item("boxes", "board", centers=[[x, y, z]], half_sizes=[[hx, hy, 0.01]], color=(150, 110, 60))]


def final_scene(problem, trajectory):
    """Where the best episode of each space ended."""
    return [scene_item("points", "reached", positions=trajectory["positions"][-1:], radius=0.015, color=None)]


def rescale(spec, move, scale):
    """The target and the board move with the start and goal."""
    x, y, z, hx, hy = spec["board"]
    centre = move([x, y, z])[0]
    return {**rescale_reaching(spec, move, scale), "target": move(spec["target"])[0].tolist(),
            "board": [*centre.tolist(), hx * scale, hy * scale]}


def check(spec):
    """Cross-field checks: non-zero quaternions and a board of positive size."""
    for key in ("start", "goal"):
        if np.linalg.norm(spec[key][3:]) < 1e-12:
            raise ValueError(f"Expected a non-zero quaternion in {key}[3:]")
    if min(spec["board"][3:]) <= 0:
        raise ValueError("Expected the board's half sizes > 0")


DEFINITION = ProblemDefinition(
    name="reach", fields=FIELDS, initial_sigma=INITIAL_SIGMA, budget=500, thresholds=(-20.0, -5.0, -2.0),
    axes=("symlog", None), start=start_from_poses, rollout=kinematic_rollout(reward), scene=scene, check=check,
    final_scene=final_scene, rescale=rescale)
