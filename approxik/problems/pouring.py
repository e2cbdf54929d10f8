"""The pouring problem: the iiwa holds a bottle with 15 marbles and pours them into a glass (PyBullet physics).

The paper gives only the reward; this module defines the scene. Frames: the world frame is the robot's base
(``link_0``), z up; the table stands in front of the robot (+x).

* **Table**: a static box, top at z = 0.40 m.
* **Glass**: a static open cylinder on the table (inner radius 4.5 cm, 10 cm high), built from a bottom disc and 12
  wall boxes.
* **Bottle**: an open cylinder (inner radius 3 cm, 12 cm high, 0.25 kg) built from a bottom disc and 12 wall
  boxes, a fixed link of the robot: its axis is the flange's x axis and it sits 5.5 cm in front of the flange
  along the flange's z axis. With the flange's z axis pointing forward and its x axis up the bottle is upright;
  turning joint 7 tilts it.
* **Marbles**: 15 spheres (radius 8 mm, 5 g) resting in the bottle at the start.
* **Obstacles**: static boxes: a vase beside the glass (a pour that tilts too far hits it) and a wall behind the
  glass.
* **Control**: every policy step (dt = 0.01 s) the commanded joints go to PyBullet's position controller (the
  iiwa's torque limits), then ``dt / sim_dt`` physics steps follow. After the 101 policy steps the arm holds its
  last command for up to ``settle_time`` seconds so that marbles in flight land (less when all marbles have come
  to rest, below 1 cm/s).

**Reward** (the paper's): +1 per marble in the glass; -(horizontal distance to the glass axis)^2 [m^2] per marble
elsewhere (on the table, an obstacle or the floor of the scene); -1 per marble still in the bottle. A contact of the
arm or the bottle with the table, the glass or an obstacle is a collision: the episode ends with -100 (the bottle
may not touch the glass at all: there is no "gentle" exception). A marble that falls below the table top outside
the table ends the episode with -1000.
"""
from __future__ import annotations

import atexit
import ctypes
import hashlib
import json
import math
import os
import shutil
import sys
import tempfile
import warnings

import numpy as np

from ..dmp import DMP, CartesianDMP
from ..ik import ApproximateIK
from ..policies import EpisodeTrace, apply_command
from ..robot import Robot
from ..rotations import matrix_from_quaternion, quaternion_from_matrix
from ._kinematic import scene_item
from ._schema import MAX_SUBSTEPS, Field, ProblemDefinition, Start, default_trajectory

__all__ = ["DEFINITION", "POURING", "PouringScene", "bottle_to_flange", "demonstration", "pouring_reward"]

FIELDS = {
    "execution_time": Field(2.0, positive=True, upper=60.0, doc="T [s]"),
    "dt": Field(0.02, positive=True, doc="policy step [s]"),
    "sim_dt": Field(0.005, positive=True, doc="physics step [s]"),
    "settle_time": Field(0.6, upper=5.0, doc="longest wait for marbles in flight after the last step [s]"),
    "solver_iterations": Field(20, integer=True, upper=200, doc="PyBullet solver iterations per physics step"),
    "table_center": Field([0.72, 0.0, 0.2], shape=(3,), doc="[m]"),
    "table_half_extents": Field([0.3, 0.5, 0.2], shape=(3,), doc="[m]"),
    "glass_center": Field([0.62, 0.15, 0.4], shape=(3,), doc="centre of the glass's bottom, on the table top [m]"),
    "glass_radius": Field(0.045, positive=True, doc="inner radius [m]"),
    "glass_height": Field(0.1, positive=True, doc="[m]"),
    "bottle_radius": Field(0.03, positive=True, doc="inner radius [m]"),
    "bottle_height": Field(0.12, positive=True, doc="[m]"),
    "bottle_mass": Field(0.25, positive=True, doc="[kg]"),
    "bottle_offset": Field(0.055, doc="bottle bottom in front of the flange along its z axis [m]"),
    "wall_thickness": Field(0.004, positive=True, doc="[m]"),
    "marbles": Field(15, integer=True, upper=60, doc="number of marbles"),
    "marble_radius": Field(0.008, positive=True, doc="[m]"),
    "marble_mass": Field(0.005, positive=True, doc="[kg]"),
    "marble_friction": Field(0.4, doc="lateral friction coefficient"),
    "marble_restitution": Field(0.05, doc="restitution coefficient"),
    "marble_rolling_friction": Field(0.002, positive=True, doc="rolling friction coefficient"),
    # boxes: centre (x, y, z) and half extents (hx, hy, hz) [m]
    "obstacle_boxes": Field([[0.62, 0.3, 0.52, 0.04, 0.04, 0.12], [0.95, 0.0, 0.7, 0.02, 0.5, 0.3]], shape=(-1, 6),
                            max_rows=20, doc="rows (x, y, z, hx, hy, hz) [m]"),
    "joint_forces": Field([320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0], shape=(7,),
                          doc="largest joint torques of the position controller [N m]"),
    "position_gain": Field(0.3, positive=True, doc="PyBullet position gain"),
    # demonstration keyframes: time [s], bottle bottom centre (x, y, z) [m], tilt towards +y [rad]. The
    # demonstration tilts the bottle to 1.8 rad (103 degrees), just past where the marbles start to roll out: it
    # pours a few of them, mostly beside the glass, so the policy search has to learn to tilt further and to aim
    # (with a tilt of 2.0 rad every space pours all 15 within 90 episodes and the scene cannot discriminate)
    "keyframes": Field([[0.0, 0.54, -0.08, 0.6, 0.0], [0.6, 0.62, 0.06, 0.6, 0.0], [1.7, 0.62, 0.06, 0.6, 1.8],
                        [2.0, 0.62, 0.06, 0.6, 1.8]], shape=(-1, 5), max_rows=50,
                       doc="rows (t [s], x, y, z [m], tilt [rad])"),
    "collision_reward": Field(-100.0, signed=True, doc="return of an episode that ends in a collision"),
    "fall_reward": Field(-1000.0, signed=True, doc="return of an episode in which a marble falls off the table"),
    # pouring is a rotation task: with the kinematic problems' w_rot = 0.001 the reference's approximate IK stops
    # before it turns the bottle (each step's commanded tilt is below its gradient tolerance), and the closed-loop
    # Cartesian DMP never tilts it. The paper gives no weights for pouring; the reference weights its other
    # orientation task, throwing, with w_rot = 1.0.
    "rotation_weight": Field(1.0, doc="w_rot [1/rad^2]"),
}
INITIAL_SIGMA = {"joint": 60.0, "cartesian-approx": 30.0, "cartesian-exact": 30.0}
#: The default spec's problem settings (without the common policy and IK settings).
POURING = {key: f.default for key, f in FIELDS.items()}


#: Bottle orientation in the flange frame: bottle x = flange z, bottle y = -flange y, bottle z = flange x.
R_FLANGE_BOTTLE = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])


def _rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def bottle_to_flange(spec, position, tilt):
    """Flange pose (7,) that puts the bottle's bottom centre at ``position`` tilted by ``tilt`` towards +y."""
    R_wb = _rot_x(-tilt)
    R_wf = R_wb @ R_FLANGE_BOTTLE.T
    p_wf = np.asarray(position) - R_wf @ np.array([0.0, 0.0, spec["bottle_offset"]])
    q = np.empty(4)
    quaternion_from_matrix(R_wf, q)
    return np.r_[p_wf, q]


def demonstration(spec, n_steps=None):
    """The demonstrated flange poses (n_steps, 7): minimum-jerk segments between the keyframes."""
    T, dt = spec["execution_time"], spec["dt"]
    n = n_steps or int(T / dt + 0.5) + 1
    kf = np.asarray(spec["keyframes"], dtype=np.float64)
    t = np.arange(n) * dt
    out = np.empty((n, 7))
    prev = None
    for i, ti in enumerate(t):
        k = min(max(np.searchsorted(kf[:, 0], ti, side="right") - 1, 0), len(kf) - 2)
        t0, t1 = kf[k, 0], kf[k + 1, 0]
        s = min(max((ti - t0) / (t1 - t0), 0.0), 1.0)
        s = 10 * s**3 - 15 * s**4 + 6 * s**5
        x = kf[k, 1:] + s * (kf[k + 1, 1:] - kf[k, 1:])
        pose = bottle_to_flange(spec, x[:3], x[3])
        if prev is not None and pose[3:] @ prev[3:] < 0:
            pose[3:] *= -1  # sign-continuous quaternions
        out[i] = pose
        prev = pose
    return out


def _bottle_urdf(spec, robot_urdf):
    """The robot URDF with the bottle added as a fixed link of link_7 (written once per spec to a temp file)."""
    with open(robot_urdf) as f:
        text = f.read()
    r_in, h, w = spec["bottle_radius"], spec["bottle_height"], spec["wall_thickness"]
    pieces = [f'<collision><origin xyz="0 0 {w / 2}"/><geometry><cylinder radius="{r_in + w}" length="{w}"/>'
              f'</geometry></collision>']
    visuals = [f'<visual><origin xyz="0 0 {w / 2}"/><geometry><cylinder radius="{r_in + w}" length="{w}"/>'
               f'</geometry><material name="glass"/></visual>']
    n_walls = 12
    half_width = (r_in + w) * math.tan(math.pi / n_walls) * 1.05
    for k in range(n_walls):
        a = 2 * math.pi * k / n_walls
        cx, cy = (r_in + w / 2) * math.cos(a), (r_in + w / 2) * math.sin(a)
        box = f'<box size="{w} {2 * half_width} {h}"/>'
        org = f'<origin xyz="{cx} {cy} {h / 2}" rpy="0 0 {a}"/>'
        pieces.append(f"<collision>{org}<geometry>{box}</geometry></collision>")
        visuals.append(f'<visual>{org}<geometry>{box}</geometry><material name="glass"/></visual>')
    from scipy.spatial.transform import Rotation  # here, not at the top: it takes half a second to import

    with warnings.catch_warnings():  # R_FLANGE_BOTTLE is a gimbal-lock case; scipy picks a valid triple
        warnings.simplefilter("ignore", UserWarning)
        roll, pitch, yaw = Rotation.from_matrix(R_FLANGE_BOTTLE).as_euler("xyz")  # URDF rpy: fixed axes x, y, z
    assert np.allclose(Rotation.from_euler("xyz", [roll, pitch, yaw]).as_matrix(), R_FLANGE_BOTTLE)
    link = (f'<material name="glass"><color rgba="0.6 0.8 1.0 0.5"/></material>'
            f'<link name="bottle"><inertial><origin xyz="0 0 {h / 3}"/><mass value="{spec["bottle_mass"]}"/>'
            f'<inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>'
            + "".join(visuals) + "".join(pieces) + "</link>"
            f'<joint name="bottle_mount" type="fixed"><parent link="link_7"/><child link="bottle"/>'
            f'<origin xyz="0 0 {spec["bottle_offset"]}" rpy="{roll} {pitch} {yaw}"/></joint>')
    text = text.replace("</robot>", link + "\n</robot>")
    key = hashlib.sha256((text + json.dumps(spec, sort_keys=True)).encode()).hexdigest()[:16]
    # a folder of this process only (mode 0700, removed at exit): nobody else can plant or change the file
    path = os.path.join(_private_dir(), f"pouring-{key}.urdf")
    if not os.path.exists(path):
        with open(path, "w") as f:
            f.write(text)
    return path


_PRIVATE = None


def _private_dir():
    """The private folder (0700) of this process for the bottle URDFs, removed at exit; the folders that
    processes killed before their exit left behind (named by their process ids) are removed when the next is made.
    """
    global _PRIVATE
    if _PRIVATE is None or not os.path.isdir(_PRIVATE):
        _remove_orphans(tempfile.gettempdir())
        _PRIVATE = tempfile.mkdtemp(prefix=f"approxik-pouring-{os.getpid()}-")
        atexit.register(shutil.rmtree, _PRIVATE, True)
    return _PRIVATE


def _remove_orphans(folder):
    """Remove this user's ``approxik-pouring-<pid>-*`` folders in ``folder`` whose process is gone (a SIGKILL
    skips atexit).
    """
    try:
        names = os.listdir(folder)
    except OSError:
        return
    for name in names:
        parts = name.split("-")
        if len(parts) < 4 or parts[:2] != ["approxik", "pouring"] or not parts[2].isdigit():
            continue
        path = os.path.join(folder, name)
        try:
            if os.lstat(path).st_uid != os.getuid() or not os.path.isdir(path) or os.path.islink(path):
                continue
            os.kill(int(parts[2]), 0)
        except ProcessLookupError:
            shutil.rmtree(path, ignore_errors=True)
        except (OSError, ValueError, OverflowError):  # alive under another user, or no longer there
            continue


def _import_pybullet():
    """The pybullet module, imported without the build-time banner its C extension prints on stderr (a worker's
    stderr is its user's terminal).
    """
    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
            import pybullet

            ctypes.CDLL(None).fflush(None)  # nothing of it may stay in C's buffers
    finally:
        os.dup2(saved, 2)
        os.close(saved)
    return pybullet


class PouringScene:
    """A PyBullet world (DIRECT mode) for one pouring problem spec; ``reset`` rebuilds it identically."""

    def __init__(self, spec, robot):
        pybullet = _import_pybullet()  # here, not at the top: few processes need it
        self.spec = spec
        self.robot = robot
        self.pb = pybullet
        self.client = pybullet.connect(pybullet.DIRECT)
        self.urdf = _bottle_urdf(spec, robot.urdf_path)
        self.substeps = max(1, int(round(spec["dt"] / spec["sim_dt"])))

    def close(self):
        """Disconnect from the physics server (idempotent)."""
        if self.client is not None:
            try:
                self.pb.disconnect(self.client)
            except Exception:
                pass
            self.client = None

    def __del__(self):
        self.close()

    # -- building -------------------------------------------------------------------------------------------------
    def _box(self, center, half, mass=0.0, color=(0.6, 0.5, 0.4, 1)):
        pb, c = self.pb, self.client
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=color, physicsClientId=c)
        return pb.createMultiBody(mass, col, vis, basePosition=center, physicsClientId=c)

    def _glass(self):
        """The glass as static pieces (a bottom disc and 12 wall boxes); returns their body ids."""
        pb, c, s = self.pb, self.client, self.spec
        r, h, w = s["glass_radius"], s["glass_height"], s["wall_thickness"]
        g = np.asarray(s["glass_center"], dtype=np.float64)
        color = [0.7, 0.9, 1.0, 0.4]
        col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=r + w, height=w, physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_CYLINDER, radius=r + w, length=w, rgbaColor=color, physicsClientId=c)
        ids = [pb.createMultiBody(0, col, vis, basePosition=list(g + [0, 0, w / 2]), physicsClientId=c)]
        n = 12
        half = [w / 2, (r + w) * math.tan(math.pi / n) * 1.05, h / 2]
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=color, physicsClientId=c)
        for k in range(n):
            a = 2 * math.pi * k / n
            pos = g + [(r + w / 2) * math.cos(a), (r + w / 2) * math.sin(a), h / 2]
            ids.append(pb.createMultiBody(0, col, vis, basePosition=list(pos),
                                          baseOrientation=pb.getQuaternionFromEuler([0, 0, a]), physicsClientId=c))
        return ids

    def reset(self, q_init):
        """Rebuild the world with the robot at ``q_init`` and the marbles resting in the bottle."""
        pb, c, s = self.pb, self.client, self.spec
        pb.resetSimulation(physicsClientId=c)
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setPhysicsEngineParameter(fixedTimeStep=s["sim_dt"], numSolverIterations=int(s["solver_iterations"]),
                                     deterministicOverlappingPairs=1, physicsClientId=c)
        self.robot_id = pb.loadURDF(self.urdf, useFixedBase=True, flags=pb.URDF_USE_INERTIA_FROM_FILE,
                                    physicsClientId=c)
        self.joints = list(range(self.robot.n_joints))
        self.bottle_link = pb.getNumJoints(self.robot_id, physicsClientId=c) - 1
        for j, q in zip(self.joints, q_init):
            pb.resetJointState(self.robot_id, j, float(q), physicsClientId=c)
        self.table = self._box(s["table_center"], s["table_half_extents"])
        self.glass = self._glass()
        self.obstacles = [self._box(b[:3], b[3:], color=(0.8, 0.3, 0.3, 1)) for b in s["obstacle_boxes"]]
        self.forbidden = {self.table, *self.glass, *self.obstacles}
        self.command(q_init)
        # marbles in layers inside the bottle
        R, p = self.bottle_frame()
        r = s["marble_radius"]
        col = pb.createCollisionShape(pb.GEOM_SPHERE, radius=r, physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_SPHERE, radius=r, rgbaColor=[0.9, 0.6, 0.1, 1], physicsClientId=c)
        slots: list = []
        ring = s["bottle_radius"] - r - 0.001
        layer = 0
        while len(slots) < s["marbles"]:
            z = s["wall_thickness"] + r + 0.0005 + layer * (2 * r + 0.001)
            local = [(0.0, 0.0)] + [(ring * math.cos(2 * math.pi * k / 6 + layer), ring * math.sin(2 * math.pi * k / 6
                                     + layer)) for k in range(6)]
            slots += [(x, y, z) for x, y in local]
            layer += 1
        self.marbles = []
        for x, y, z in slots[: s["marbles"]]:
            m = pb.createMultiBody(s["marble_mass"], col, vis, basePosition=list(p + R @ np.array([x, y, z])),
                                   physicsClientId=c)
            pb.changeDynamics(m, -1, lateralFriction=s["marble_friction"], restitution=s["marble_restitution"],
                              rollingFriction=s["marble_rolling_friction"], spinningFriction=1e-4,
                              physicsClientId=c)
            self.marbles.append(m)
        for _ in range(int(round(0.2 / s["sim_dt"]))):  # let the marbles settle in the still bottle
            pb.stepSimulation(physicsClientId=c)

    # -- stepping -------------------------------------------------------------------------------------------------
    def command(self, q):
        """Set the position controller's targets to the joints ``q`` (n_joints,) [rad]."""
        s = self.spec
        self.pb.setJointMotorControlArray(self.robot_id, self.joints, self.pb.POSITION_CONTROL,
                                          targetPositions=[float(v) for v in q], forces=s["joint_forces"],
                                          positionGains=[s["position_gain"]] * len(self.joints),
                                          physicsClientId=self.client)

    def step(self, n):
        """``n`` physics steps; returns "collision", "fell" or None."""
        pb, c = self.pb, self.client
        for _ in range(n):
            pb.stepSimulation(physicsClientId=c)
        for cp in pb.getContactPoints(bodyA=self.robot_id, physicsClientId=c):
            if cp[2] in self.forbidden:
                return "collision"
        if self._fallen():
            return "fell"
        return None

    def joints_measured(self):
        """The robot's joint angles (n_joints,) [rad]."""
        states = self.pb.getJointStates(self.robot_id, self.joints, physicsClientId=self.client)
        return np.array([st[0] for st in states])

    def bottle_frame(self):
        """Rotation (3, 3) and position (3,) [m] of the bottle's frame in the world."""
        st = self.pb.getLinkState(self.robot_id, self.bottle_link, computeForwardKinematics=True,
                                  physicsClientId=self.client)
        pos, quat = np.array(st[4]), st[5]  # URDF link frame (x, y, z, w)
        R = np.empty((3, 3))
        matrix_from_quaternion(np.array([quat[3], quat[0], quat[1], quat[2]]), R)
        return R, pos

    def marbles_at_rest(self, speed=0.01):
        """True when every marble moves slower than ``speed`` [m/s]."""
        pb, c = self.pb, self.client
        return all(np.linalg.norm(pb.getBaseVelocity(m, physicsClientId=c)[0]) < speed for m in self.marbles)

    def marble_positions(self):
        """Positions of the marbles (n_marbles, 3) [m]."""
        return np.array([self.pb.getBasePositionAndOrientation(m, physicsClientId=self.client)[0]
                         for m in self.marbles])

    def _fallen(self):
        s = self.spec
        top = s["table_center"][2] + s["table_half_extents"][2]
        P = self.marble_positions()
        return bool(np.any(P[:, 2] < top - 0.05))


def classify_marbles(spec, P, bottle_R, bottle_p):
    """Per marble "glass", "bottle" or "outside" from positions (n, 3) and the bottle frame."""
    g = np.asarray(spec["glass_center"])
    out = []
    for x in P:
        local = bottle_R.T @ (x - bottle_p)
        if np.hypot(local[0], local[1]) < spec["bottle_radius"] + 1e-3 and -1e-3 < local[2] < spec["bottle_height"]:
            out.append("bottle")
        elif np.hypot(*(x[:2] - g[:2])) < spec["glass_radius"] and g[2] < x[2] < g[2] + spec["glass_height"] + 0.01:
            out.append("glass")
        else:
            out.append("outside")
    return out


def pouring_reward(spec, P, bottle_R, bottle_p):
    """The paper's pouring reward for final marble positions P (n, 3)."""
    g = np.asarray(spec["glass_center"])
    reward = 0.0
    for x, where in zip(P, classify_marbles(spec, P, bottle_R, bottle_p)):
        if where == "glass":
            reward += 1.0
        elif where == "bottle":
            reward -= 1.0
        else:
            reward -= float(np.sum((x[:2] - g[:2]) ** 2))
    return reward


def start_joints(spec, robot, pose, n_seeds=40):
    """Joints for the demonstration's first flange pose: among IK solutions from fixed random seeds, the one with
    the highest elbow (link_4) that keeps every joint 8 % of its range away from its limits (deterministic).
    """
    elbow = Robot.from_urdf(robot.urdf_path, robot.base_link, "link_4")
    ik = ApproximateIK(robot, 1.0, 1.0)
    rng = np.random.default_rng(0)
    best = None
    for _ in range(n_seeds):
        r = ik.solve(pose, rng.uniform(0.8 * robot.lower, 0.8 * robot.upper))
        if not r.success:
            continue
        margin = np.min(np.minimum(r.q - robot.lower, robot.upper - r.q) / (robot.upper - robot.lower))
        score = elbow.forward(r.q[:4])[2] if margin > 0.08 else -10.0 + margin
        if best is None or score > best[0]:
            best = (score, r.q)
    if best is None:
        raise ValueError("The pouring demonstration's start pose is out of reach")
    return best[1]


class PouringTask:
    """The pouring problem in one policy space: demonstration, imitated initial weights, physics episodes."""

    def __init__(self, spec, space, robot, constants, ik):
        self.spec, self.space, self.robot, self.constants = spec, space, robot, constants
        self.ik = ik
        self.demo = demonstration(spec, constants.n_phases)
        self.q_init = start_joints(spec, robot, self.demo[0])
        track = ApproximateIK(robot, 1.0, 1.0)
        Q = [self.q_init]
        for pose in self.demo[1:]:  # the demonstration's joint-space image
            Q.append(track.solve(pose, Q[-1]).q)
        self.demo_joints = np.array(Q)
        nf = constants.n_features
        dmp: DMP | CartesianDMP
        if space == "joint":
            dmp = DMP(robot.n_joints, constants.execution_time, constants.dt, nf)
            dmp.imitate(self.demo_joints)
        else:
            dmp = CartesianDMP(constants.execution_time, constants.dt, nf)
            dmp.imitate(self.demo)
        self.initial_weights = dmp.weights.copy()
        self.dmp_goal = dmp.goal.copy()
        self.dmp_start = np.array(dmp.start)  # set by imitate
        self._scene = None

    @property
    def scene(self):
        if self._scene is None:
            self._scene = PouringScene(self.spec, self.robot)
        return self._scene

    def execute(self, weights):
        """One physics episode; returns (EpisodeTrace, info) with info["reward"], ["end"], ["end_step"],
        ["marbles"] (final positions, (15, 3)).
        """
        spec, robot, c = self.spec, self.robot, self.constants
        scene = self.scene
        scene.reset(self.q_init)
        N, n = c.n_phases, robot.n_joints
        tr = EpisodeTrace.allocate(N, n, n if self.space == "joint" else 7)
        Q, P, D = tr.joints, tr.poses, tr.desired
        err_p, err_r, failed = tr.ik_position_error, tr.ik_rotation_error, tr.ik_failed
        dmp: DMP | CartesianDMP
        if self.space == "joint":
            dmp = DMP(n, c.execution_time, c.dt, c.n_features)
            dmp.configure(goal=self.dmp_goal)
        else:
            dmp = CartesianDMP(c.execution_time, c.dt, c.n_features)
            dmp.configure(start=self.dmp_start, goal=self.dmp_goal)
        dmp.set_weights(weights)
        ik = self.ik
        q = scene.joints_measured()
        command = q.copy()
        end, end_step = "done", N
        for t in range(N):
            if ik is None:
                D[t] = dmp.step(q)
                candidate, accepted = D[t], True
            else:
                D[t] = dmp.step(robot.forward(q))
                res = ik.solve(D[t], q)
                err_p[t], err_r[t] = res.position_error, res.rotation_error
                candidate, accepted = res.q, ik.accepts(res)
            # a refused command leaves the previous one in force: the position controller holds it
            failed[t] = not apply_command(candidate, accepted, robot.lower, robot.upper, spec["clip"], command)
            scene.command(command)
            status = scene.step(scene.substeps)
            q = scene.joints_measured()
            Q[t], P[t] = q, robot.forward(q)
            if status is not None:
                end, end_step = status, t + 1
                break
        if end == "done":
            for _ in range(int(round(spec["settle_time"] / spec["dt"]))):
                status = scene.step(scene.substeps)
                if status is not None:
                    end = status
                    break
                if scene.marbles_at_rest():  # nothing left to land: a deterministic early stop
                    break
        if end_step < N:  # the episode ended early: the robot stays where it was
            Q[end_step:], P[end_step:], D[end_step:] = Q[end_step - 1], P[end_step - 1], D[end_step - 1]
        R, p = scene.bottle_frame()
        marbles = scene.marble_positions()
        if end == "collision":
            reward = float(spec["collision_reward"])
        elif end == "fell":
            reward = float(spec["fall_reward"])
        else:
            reward = pouring_reward(spec, marbles, R, p)
        info = {"reward": reward, "end": end, "end_step": end_step, "marbles": marbles,
                "where": classify_marbles(spec, marbles, R, p)}
        return tr, info


#: The most physics work one pouring episode may take: physics steps x solver iterations (the default spec has
#: (2 + 0.6) / 0.005 x 20 = 10,400; this allows about ten times that, a few seconds).
MAX_PHYSICS_WORK = 100_000


def check(spec):
    """Cross-field checks: the physics work of an episode (:data:`MAX_PHYSICS_WORK`), the robot (the scene is
    built around the iiwa 14's flange, its PyBullet model and torque limits), physics steps per policy step,
    increasing keyframe times.
    """
    steps = (spec["execution_time"] + spec["settle_time"]) / spec["sim_dt"]
    if steps * spec["solver_iterations"] > MAX_PHYSICS_WORK:
        raise ValueError(f"Expected at most {MAX_PHYSICS_WORK} physics steps x solver iterations per episode "
                         f"((execution_time + settle_time) / sim_dt x solver_iterations), got "
                         f"{steps * spec['solver_iterations']:.3g}")
    if spec["robot"] != "iiwa14":
        raise ValueError("Expected robot 'iiwa14' for pouring: its PyBullet scene, bottle mount and joint forces "
                         "are built for the iiwa 14")
    if spec["dt"] / spec["sim_dt"] > MAX_SUBSTEPS:
        raise ValueError(f"Expected at most {MAX_SUBSTEPS} physics steps per policy step (dt / sim_dt), got "
                         f"{spec['dt'] / spec['sim_dt']:.0f}")
    times = [k[0] for k in spec["keyframes"]]
    if len(times) < 2 or any(b <= a for a, b in zip(times, times[1:])):
        raise ValueError("Expected at least two keyframes with strictly increasing times")


def start(problem):
    """The demonstration, the start joints and the weights that imitate the demonstration (the search's start);
    the physics task of the problem's policy space is the start's ``task``.
    """
    task = PouringTask(problem.spec, problem.space, problem.robot, problem.constants, problem.ik)
    return Start(q_init=task.q_init, x0=task.demo[0], goal=task.demo[-1], joint_start=task.demo_joints[0],
                 joint_goal=task.demo_joints[-1], initial_weights=task.initial_weights, task=task)


def rollout(problem, weights):
    """One physics episode: (trace, reward, info without the reward)."""
    trace, info = problem.start.task.execute(weights)
    return trace, info.pop("reward"), info


def trajectory(problem, rollout):
    """The joints and flange positions of the episode and where its ``marbles`` ended (15, 3) [m]."""
    return {**default_trajectory(problem, rollout), "marbles": np.asarray(rollout.info["marbles"], dtype=np.float64)}


def bottle_pose(spec, robot, q):
    """Where the bottle is when the robot is at joints ``q``: its base centre (3,) [m], its orientation as a
    matrix (3, 3) and as a quaternion (qw, qx, qy, qz).
    """
    T = robot.forward_transform(q)
    R = T[:3, :3] @ R_FLANGE_BOTTLE
    p = T[:3, 3] + T[:3, :3] @ np.array([0.0, 0.0, spec["bottle_offset"]])
    quat = np.empty(4)
    quaternion_from_matrix(R, quat)
    return p, R, quat


def final_scene(problem, trajectory):
    """Where the marbles ended and the bottle at the episode's final joints."""
    spec = problem.spec
    p, R, quat = bottle_pose(spec, problem.robot, np.asarray(trajectory["joints"])[-1])
    centre = p + R[:, 2] * spec["bottle_height"] / 2
    return [scene_item("points", "marbles", positions=np.asarray(trajectory["marbles"]), radius=0.008,
                       color=None),
            scene_item("cylinders", "bottle", centers=np.asarray([centre]), lengths=[spec["bottle_height"]],
                       radii=[spec["bottle_radius"]], quaternions=[quat.tolist()], color=(150, 200, 255, 120))]


def scene(spec):
    """Table, glass and obstacle boxes."""
    g = np.asarray(spec["glass_center"], dtype=np.float64)
    boxes = np.asarray(spec["obstacle_boxes"], dtype=np.float64).reshape(-1, 6)
    return [scene_item("boxes", "table", centers=np.asarray([spec["table_center"]]),
                       half_sizes=np.asarray([spec["table_half_extents"]]), color=(160, 130, 100)),
            scene_item("cylinders", "glass", centers=np.asarray([g + [0, 0, spec["glass_height"] / 2]]),
                       lengths=[spec["glass_height"]], radii=[spec["glass_radius"]], color=(170, 220, 255, 90)),
            scene_item("boxes", "obstacles", centers=boxes[:, :3], half_sizes=boxes[:, 3:], color=(200, 80, 80, 160))]


DEFINITION = ProblemDefinition(
    name="pouring", fields=FIELDS, initial_sigma=INITIAL_SIGMA, budget=300, thresholds=(10.0, 13.0, 15.0),
    axes=("linear", None), start=start, rollout=rollout, scene=scene, check=check, trajectory=trajectory,
    final_scene=final_scene, rank=3)
