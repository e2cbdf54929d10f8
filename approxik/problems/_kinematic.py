"""The kinematic benchmark problems of the reference experiments: viapoint, obstacle and pendulum.

Each problem is a default spec (plain data) plus a reward function of the executed trajectory. Rewards follow the
reference code, which produced the published curves, where it differs from the paper's formulas:

* viapoint: ``-penalty_via_point * sum_via |P[int(t / dt), :3] - via| - penalty_vel * sum_t |qd_t|
  - penalty_acc * sum_t |qdd_t|`` (paper: weights 10 / 1e-3 and sums of absolute values; code: 100 / 1e-4 / 1e-5
  and per-step Euclidean norms over the joints);
* obstacle: ``-penalty_goal_dist * |g - P[-1, :3]| - penalty_vel * sum_t |qd_t| - penalty_acc * sum_t |qdd_t|
  - penalty_obstacle * sum_t sum_o max(0, 1 - d_to / obstacle_dist)`` (paper: a minimum over time; code: a sum
  over all time steps and obstacles);
* pendulum: ``-|bob - target|^2`` after an elastic hit of the flange against a pendulum bob (paper: the distance;
  code: the squared distance); -0.5 without a hit.

``qd_t = (Q_t - Q_{t-1}) / dt`` and ``qdd_t = (qd_t - qd_{t-1}) / dt`` are backward differences whose first rows
are zero. All rewards use the FK of the executed (clipped) joints.
"""
import math

import numpy as np

ANGLE_X_180 = [0.0, 1.0, 0.0, 0.0]

#: Shared by viapoint and obstacle: the same robot task (flange pointing down, 0.4 m to the right in 1 s).
_REACHING = {
    "execution_time": 1.0,
    "dt": 0.01,
    "n_features": 50,
    "start": [-0.2, -0.5, 0.8] + ANGLE_X_180,
    "goal": [0.2, -0.5, 0.8] + ANGLE_X_180,
    "clip": True,
    "initial_sigma": {"joint": 200.0, "cartesian-approx": 100.0, "cartesian-exact": 100.0},
}

VIAPOINT = {
    **_REACHING,
    "problem": "viapoint",
    "viapoints": [
        [0.0, -0.2, -0.5, 0.8],
        [0.1, -0.1, -0.5, 1.0],
        [0.45, 0.0, -0.5, 0.5],
        [0.55, 0.1, -0.6, 0.6],
        [1.0, 0.2, -0.5, 0.8],
    ],
    "penalty_via_point": 100.0,
    "penalty_vel": 1e-4,
    "penalty_acc": 1e-5,
}

OBSTACLE = {
    **_REACHING,
    "problem": "obstacle",
    "obstacles": [
        [0.0, -0.6, 0.65], [0.0, -0.4, 0.65], [0.0, -0.2, 0.65],
        [0.0, -0.7, 0.8], [0.0, -0.5, 0.8], [0.0, -0.3, 0.8], [0.0, -0.1, 0.8],
        [0.0, -0.6, 0.95], [0.0, -0.2, 0.95],
    ],
    "obstacle_dist": 0.17,
    "penalty_obstacle": 10.0,
    "penalty_goal_dist": 100.0,
    "penalty_vel": 0.01,
    "penalty_acc": 1e-5,
}

PENDULUM = {
    "problem": "pendulum",
    "execution_time": 1.0,
    "dt": 0.01,
    "n_features": 50,
    # joint start and goal; the Cartesian DMP uses their FK
    "start_joints": [0.0] * 7,
    "goal_joints": [math.pi / 8, math.pi / 3, 0.0, -math.pi / 3, 0.0, math.pi / 3, 0.0],
    "sphere": [0.6, 0.0, 1.0],
    "pendulum_length": 0.5,
    "contact_distance": 0.2,
    "target_angle": 0.6 * math.pi,
    "target_height": 1.5,
    "flange_mass": 30.0,
    "bob_mass": 1.0,
    "gravity": 9.81,
    "clip": False,
    "initial_sigma": {"joint": 1250.0, "cartesian-approx": 500.0, "cartesian-exact": 500.0},
}


def joint_velocity_penalties(Q, dt):
    """Per-step Euclidean norms of the backward-difference joint velocities and accelerations.

    Returns
    -------
    vel, acc : array, shape (n_steps,)
        |qd_t| [rad/s] and |qdd_t| [rad/s^2], first rows zero.
    """
    qd = np.zeros_like(Q)
    qd[1:] = np.diff(Q, axis=0) / dt
    qdd = np.zeros_like(Q)
    qdd[1:] = np.diff(qd, axis=0) / dt
    return np.linalg.norm(qd, axis=1), np.linalg.norm(qdd, axis=1)


def viapoint_reward(spec, Q, P):
    """Return of a viapoint episode (see the module docstring)."""
    vel, acc = joint_velocity_penalties(Q, spec["dt"])
    via = np.asarray(spec["viapoints"], dtype=np.float64).reshape(-1, 4)
    idx = [int(t / spec["dt"]) for t in via[:, 0]]
    dist = np.linalg.norm(P[idx, :3] - via[:, 1:], axis=1).sum()
    return float(-spec["penalty_vel"] * vel.sum() - spec["penalty_acc"] * acc.sum()
                 - spec["penalty_via_point"] * dist)


def obstacle_reward(spec, Q, P):
    """Return of an obstacle-avoidance episode (see the module docstring)."""
    vel, acc = joint_velocity_penalties(Q, spec["dt"])
    obstacles = np.asarray(spec["obstacles"], dtype=np.float64).reshape(-1, 3)
    d = np.linalg.norm(P[:, None, :3] - obstacles[None], axis=2)
    collision = np.maximum(0.0, 1.0 - d / spec["obstacle_dist"]).sum()
    goal_dist = np.linalg.norm(np.asarray(spec["goal"][:3]) - P[-1, :3])
    return float(-spec["penalty_vel"] * vel.sum() - spec["penalty_acc"] * acc.sum()
                 - spec["penalty_obstacle"] * collision - spec["penalty_goal_dist"] * goal_dist)


def pendulum_target(spec):
    """Where the bob should end up: (x, y, z) [m]."""
    sphere = np.asarray(spec["sphere"], dtype=np.float64)
    L = spec["pendulum_length"]
    a = spec["target_angle"]
    return np.array([sphere[0] + L * math.cos(a), sphere[1] + L * math.sin(a), spec["target_height"]])


def pendulum_bob(spec, P):
    """Final bob position after the flange trajectory P hits it (or the rest position without a hit)."""
    sphere = np.asarray(spec["sphere"], dtype=np.float64)
    p = P[:, :3]
    d = np.linalg.norm(p - sphere, axis=1)
    hits = np.nonzero(d[:-1] < spec["contact_distance"])[0]
    if len(hits) == 0:
        return sphere.copy()
    t = hits[0]
    v = (p[t + 1] - p[t]) / spec["dt"]
    m1, m2 = spec["flange_mass"], spec["bob_mass"]
    speed = 2.0 * m1 * math.hypot(v[0], v[1]) / (m1 + m2)  # elastic collision, horizontal part only
    L = spec["pendulum_length"]
    h = min(max(speed**2 / (2.0 * spec["gravity"]), 0.0), 2.0 * L)
    disp = L * math.sin(math.acos((L - h) / L))
    phi = math.atan2(v[1], v[0])
    return sphere + np.array([disp * math.cos(phi), disp * math.sin(phi), h])


def pendulum_reward(spec, Q, P):
    """Return of a pendulum episode: minus the squared distance of the deflected bob to the target."""
    bob = pendulum_bob(spec, P)
    return float(-np.sum((bob - pendulum_target(spec)) ** 2))


DEFAULTS = {"viapoint": VIAPOINT, "obstacle": OBSTACLE, "pendulum": PENDULUM}
REWARDS = {"viapoint": viapoint_reward, "obstacle": obstacle_reward, "pendulum": pendulum_reward}
