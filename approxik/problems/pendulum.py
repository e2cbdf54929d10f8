"""pendulum: hit a pendulum bob so that it swings to a target.

Return: ``-|bob - target|^2`` after an elastic hit of the flange against the bob (the paper: the distance; the
reference code: the squared distance); -0.5 without a hit. Joints are not clipped (as in the reference).
"""
import math

import numpy as np

from ._kinematic import kinematic_rollout, scene_item, start_from_joints
from ._schema import Field, ProblemDefinition

FIELDS = {
    # joint start and goal; the Cartesian DMP uses their FK
    "start_joints": Field([0.0] * 7, per_joint=True, doc="joints at the start [rad]"),
    "goal_joints": Field([math.pi / 8, math.pi / 3, 0.0, -math.pi / 3, 0.0, math.pi / 3, 0.0], per_joint=True,
                         doc="goal of the joint-space DMP [rad]"),
    "sphere": Field([0.6, 0.0, 1.0], shape=(3,), doc="the bob at rest (x, y, z) [m]"),
    "pendulum_length": Field(0.5, positive=True, doc="[m]"),
    "contact_distance": Field(0.2, positive=True, doc="flange-bob distance of a hit [m]"),
    "target_angle": Field(0.6 * math.pi, doc="direction of the target around the pivot [rad]"),
    "target_height": Field(1.5, doc="[m]"),
    "flange_mass": Field(30.0, positive=True, doc="[kg]"),
    "bob_mass": Field(1.0, positive=True, doc="[kg]"),
    "gravity": Field(9.81, positive=True, doc="[m/s^2]"),
    "clip": Field(False, doc="clip commands to the joint limits (the reference does not)"),
}
INITIAL_SIGMA = {"joint": 1250.0, "cartesian-approx": 500.0, "cartesian-exact": 500.0}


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


def pendulum_info(spec, P):
    """The rollout's extras: the bob's final position."""
    return {"bob": pendulum_bob(spec, P)}


def scene(spec):
    """The bob and the target."""
    r = spec["contact_distance"] / 2
    return [scene_item("spheres", "pendulum/bob", centers=np.asarray([spec["sphere"]]), radius=r,
                       color=(128, 128, 128)),
            scene_item("points", "pendulum/target", positions=np.asarray([pendulum_target(spec)]), radius=0.03,
                       color=(255, 165, 0), labels=["target"])]


DEFINITION = ProblemDefinition(
    name="pendulum", fields=FIELDS, initial_sigma=INITIAL_SIGMA, budget=600, thresholds=(-0.3, -0.1, -0.03),
    axes=("linear", (-0.5, 0)), start=start_from_joints, rollout=kinematic_rollout(pendulum_reward, pendulum_info),
    scene=scene, rank=2)
