"""obstacle: reach the goal without coming close to nine obstacles.

Return (the reference code's; the paper writes a minimum over time, the code sums over all time steps and
obstacles): ``-penalty_goal_dist * |g - P[-1, :3]| - penalty_vel * sum_t |qd_t| - penalty_acc * sum_t |qdd_t|
- penalty_obstacle * sum_t sum_o max(0, 1 - d_to / obstacle_dist)``.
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
    "obstacles": Field([[0.0, -0.6, 0.65], [0.0, -0.4, 0.65], [0.0, -0.2, 0.65],
                        [0.0, -0.7, 0.8], [0.0, -0.5, 0.8], [0.0, -0.3, 0.8], [0.0, -0.1, 0.8],
                        [0.0, -0.6, 0.95], [0.0, -0.2, 0.95]], shape=(-1, 3), max_rows=100,
                       doc="obstacle centres (x, y, z) [m]"),
    "obstacle_dist": Field(0.17, positive=True, doc="distance below which an obstacle costs [m]"),
    "penalty_obstacle": Field(10.0, doc="weight of the obstacle costs"),
    "penalty_goal_dist": Field(100.0, doc="weight of the final distance to the goal [1/m]"),
    "penalty_vel": Field(0.01, doc="weight of the joint speeds [s/rad]"),
    "penalty_acc": Field(1e-5, doc="weight of the joint accelerations [s^2/rad]"),
}


def obstacle_reward(spec, Q, P):
    """Return of an obstacle-avoidance episode (see the module docstring)."""
    vel, acc = joint_velocity_penalties(Q, spec["dt"])
    obstacles = np.asarray(spec["obstacles"], dtype=np.float64).reshape(-1, 3)
    d = np.linalg.norm(P[:, None, :3] - obstacles[None], axis=2)
    collision = np.maximum(0.0, 1.0 - d / spec["obstacle_dist"]).sum()
    goal_dist = np.linalg.norm(np.asarray(spec["goal"][:3]) - P[-1, :3])
    return float(-spec["penalty_vel"] * vel.sum() - spec["penalty_acc"] * acc.sum()
                 - spec["penalty_obstacle"] * collision - spec["penalty_goal_dist"] * goal_dist)


def scene(spec):
    """The obstacles as spheres of radius ``obstacle_dist``."""
    return [scene_item("spheres", "obstacles", centers=np.asarray(spec["obstacles"]), radius=spec["obstacle_dist"],
                       color=(128, 128, 128, 80))]


def rescale(spec, move, scale):
    """The obstacles move with the start and goal; their cost distance scales."""
    return {**rescale_reaching(spec, move, scale), "obstacles": move(np.asarray(spec["obstacles"])).tolist(),
            "obstacle_dist": spec["obstacle_dist"] * scale}


DEFINITION = ProblemDefinition(
    name="obstacle", fields=FIELDS, initial_sigma=REACHING_SIGMA, budget=2000, thresholds=(-100.0, -50.0, -25.0),
    axes=("symlog", None), start=start_from_poses, rollout=kinematic_rollout(obstacle_reward), scene=scene,
    check=check_reaching, rank=1, rescale=rescale)
