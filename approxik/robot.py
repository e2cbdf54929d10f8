"""Serial revolute chains read from URDF, with compiled forward kinematics and Jacobians.

Pinocchio parses the URDF; the chain between two links is then flattened into plain arrays (fixed placements and
joint axes) that the compiled kernels in :mod:`approxik._kinematics` evaluate. Pinocchio remains the ground truth
in the tests.
"""
from __future__ import annotations

import hashlib
import os
import threading
from collections import OrderedDict
from importlib import resources

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from . import _kinematics
from ._validation import ProblemNotInstalled, check_pose, check_vector

__all__ = ["IIWA14_URDF", "ROBOTS", "Robot", "check_robot_section", "iiwa14", "robot_from_section", "robot_label",
           "shipped_robot", "urdf_section"]

#: Path of the shipped KUKA LBR iiwa 14 R820 URDF (chain ``link_0`` -> ``link_7``).
IIWA14_URDF = str(resources.files("approxik") / "data" / "iiwa14.urdf")


def _pybullet_data(*parts):
    import pybullet_data

    return os.path.join(pybullet_data.getDataPath(), *parts)


#: Shipped robots by name: a function returning the URDF path, the base link and the tip link (the flange).
#: ``panda`` and ``xarm6`` are read from pybullet_data, which ships their URDFs and meshes.
ROBOTS = {
    "iiwa14": lambda: (IIWA14_URDF, "link_0", "link_7"),
    "panda": lambda: (_pybullet_data("franka_panda", "panda.urdf"), "panda_link0", "panda_link8"),
    "xarm6": lambda: (_pybullet_data("xarm", "xarm6_robot.urdf"), "link_base", "link6"),
}

_AXIS_KIND = {"JointModelRX": 0, "JointModelRY": 1, "JointModelRZ": 2, "JointModelRevoluteUnaligned": -1}


def _pose_to_matrix(pose):
    from .rotations import matrix_from_quaternion

    T = np.eye(4)
    R = np.empty((3, 3))
    matrix_from_quaternion(np.ascontiguousarray(pose[3:]), R)
    T[:3, :3] = R
    T[:3, 3] = pose[:3]
    return T


def _se3_to_matrix(placement):
    T = np.eye(4)
    T[:3, :3] = placement.rotation
    T[:3, 3] = placement.translation
    return T


class Robot:
    """A serial chain of revolute joints between a base link and a tip link.

    Use :meth:`from_urdf` or :func:`iiwa14` to build one.

    Attributes
    ----------
    n_joints : int
        Number of joints n.
    lower, upper : array, shape (n_joints,)
        Joint limits [rad].
    joint_names : tuple of str
        Names of the chain's joints from base to tip.
    base_link, tip_link : str
        Frames the pose is expressed in (base) and of (tip).
    urdf_path : str
        The URDF the chain was read from (for a URDF given as text: the name it was given).
    urdf_text : str or None
        The URDF's text when it was given as text (:meth:`from_urdf_text`), else None.
    tool : array, shape (7,), or None
        The end effector's pose in the tip link's frame, if one was given.
    chain : tuple (fixed, axes, axis_kind)
        The chain as the arrays the compiled kernels take (see :mod:`approxik._kinematics`): fixed transforms
        (n_joints + 1, 4, 4), joint axes (n_joints, 3) and axis kinds (n_joints,) int64.
    """

    def __init__(self, urdf_path: str, base_link: str, tip_link: str, joint_names: tuple, fixed: np.ndarray,
                 axes: np.ndarray, axis_kind: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                 urdf_text: str | None = None, tool: np.ndarray | None = None) -> None:
        self.urdf_path = urdf_path
        self.urdf_text = urdf_text
        self.tool = tool
        self.base_link = base_link
        self.tip_link = tip_link
        self.joint_names = tuple(joint_names)
        self.n_joints = len(self.joint_names)
        self.chain = (np.ascontiguousarray(fixed, dtype=np.float64), np.ascontiguousarray(axes, dtype=np.float64),
                      np.ascontiguousarray(axis_kind, dtype=np.int64))
        self.lower = np.array(lower, dtype=np.float64)
        self.upper = np.array(upper, dtype=np.float64)
        self.lower.setflags(write=False)
        self.upper.setflags(write=False)

    @classmethod
    def from_urdf(cls, urdf_path, base_link, tip_link, lower=None, upper=None, tool=None):
        """Read the chain from ``base_link`` to ``tip_link`` of a URDF.

        Parameters
        ----------
        urdf_path : str or path
            The URDF file.
        base_link : str
            Link whose frame poses are expressed in.
        tip_link : str
            Link whose frame is the end effector.
        lower, upper : array-like, shape (n_joints,), optional (default: the URDF limits)
            Joint limits [rad] that replace the URDF's.
        tool : array-like, shape (7,), optional
            Pose (x, y, z, qw, qx, qy, qz) [m] of the end effector in the tip link's frame (default: the tip
            link's frame itself).

        Raises
        ------
        FileNotFoundError
            If the URDF does not exist.
        ValueError
            If a link is missing, there is no chain from base to tip, or a joint on it is not revolute.
        """
        urdf_path = os.fspath(urdf_path)
        if not os.path.isfile(urdf_path):
            raise FileNotFoundError(f"URDF file not found: {urdf_path}")
        try:
            model = pin.buildModelFromUrdf(urdf_path)
        except Exception as exc:  # pinocchio raises a plain RuntimeError/ValueError on parse errors
            raise ValueError(f"Could not parse URDF {urdf_path}: {exc}") from exc
        return cls._from_model(model, urdf_path, None, base_link, tip_link, lower, upper, tool)

    @classmethod
    def from_urdf_text(cls, text, base_link, tip_link, lower=None, upper=None, tool=None, name="robot.urdf"):
        """Read the chain from ``base_link`` to ``tip_link`` of a URDF given as text (as a spec carries it).

        ``name`` (e.g. the file the text was read from) names the URDF in errors and in ``urdf_path``; the other
        parameters are those of :meth:`from_urdf`. Meshes are not read (the kinematics need none).

        Raises
        ------
        ValueError
            If the text is no URDF, a link is missing, there is no chain from base to tip, or a joint on it is
            not revolute; the message names ``name`` and the link.
        """
        if not isinstance(text, str):
            raise ValueError(f"Expected the URDF {name} as text, got {type(text).__name__}")
        try:
            model = pin.buildModelFromXML(text)
        except Exception as exc:
            raise ValueError(f"Could not parse URDF {name}: {str(exc)[:300]}") from exc
        return cls._from_model(model, name, text, base_link, tip_link, lower, upper, tool)

    @classmethod
    def _from_model(cls, model, urdf_path, urdf_text, base_link, tip_link, lower, upper, tool):
        links = [f.name for f in model.frames if f.type == pin.FrameType.BODY]
        for name, what in ((base_link, "base_link"), (tip_link, "tip_link")):
            if not model.existFrame(name) or name not in links:
                raise ValueError(f"{what} {name!r} is not a link of {urdf_path}; links are {links}")
        base = model.frames[model.getFrameId(base_link)]
        tip = model.frames[model.getFrameId(tip_link)]

        # joints from the tip up to (excluding) the base's parent joint
        chain = []
        j = tip.parentJoint
        while j != base.parentJoint:
            if j == 0:
                raise ValueError(f"No kinematic chain from {base_link!r} to {tip_link!r} in {urdf_path}")
            chain.append(j)
            j = model.parents[j]
        chain.reverse()
        if not chain:
            raise ValueError(f"The chain from {base_link!r} to {tip_link!r} in {urdf_path} has no moving joints")

        n = len(chain)
        fixed = np.empty((n + 1, 4, 4))
        axes = np.zeros((n, 3))
        kinds = np.empty(n, dtype=np.int64)
        lo = np.empty(n)
        hi = np.empty(n)
        names = []
        base_inv = np.linalg.inv(_se3_to_matrix(base.placement))
        for i, jid in enumerate(chain):
            jm = model.joints[jid]
            short = jm.shortname()
            if short not in _AXIS_KIND:
                raise ValueError(f"Joint {model.names[jid]!r} of {urdf_path} is of type {short}; only revolute "
                                 "joints with limits are supported")
            kinds[i] = _AXIS_KIND[short]
            if kinds[i] >= 0:
                axes[i, kinds[i]] = 1.0
            else:
                axis = np.asarray(jm.extract().axis, dtype=np.float64)
                axes[i] = axis / np.linalg.norm(axis)
            placement = _se3_to_matrix(model.jointPlacements[jid])
            fixed[i] = base_inv @ placement if i == 0 else placement
            lo[i] = model.lowerPositionLimit[jm.idx_q]
            hi[i] = model.upperPositionLimit[jm.idx_q]
            names.append(model.names[jid])
        fixed[n] = _se3_to_matrix(tip.placement)
        if tool is not None:
            tool = check_pose(tool, "tool")
            fixed[n] = fixed[n] @ _pose_to_matrix(tool)
        if lower is not None:
            lo = check_vector(lower, n, "lower")
        if upper is not None:
            hi = check_vector(upper, n, "upper")
        if np.any(lo > hi) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(f"Expected finite joint limits of {urdf_path} with lower <= upper, got lower={lo}, "
                             f"upper={hi}")
        return cls(urdf_path, base_link, tip_link, tuple(names), fixed, axes, kinds, lo, hi, urdf_text, tool)

    # -- kinematics ------------------------------------------------------------------------------------------
    def _check_q(self, q):
        return check_vector(q, self.n_joints, "joint vector q")

    def forward(self, q: ArrayLike) -> np.ndarray:
        """Tip pose for joint angles ``q``.

        Parameters
        ----------
        q : array-like, shape (n_joints,)
            Joint angles [rad].

        Returns
        -------
        pose : array, shape (7,)
            Position [m] and unit quaternion of the tip in the base frame, (x, y, z, qw, qx, qy, qz), with the
            sign convention of :func:`approxik.rotations.quaternion_from_matrix`.
        """
        pose = np.empty(7)
        _kinematics.forward_pose(self._check_q(q), self.chain, pose)
        return pose

    def forward_batch(self, Q: ArrayLike) -> np.ndarray:
        """Tip poses for many joint vectors: ``Q`` (m, n_joints) [rad] -> poses (m, 7)."""
        Q = np.ascontiguousarray(Q, dtype=np.float64)
        if Q.ndim != 2 or Q.shape[1] != self.n_joints:
            raise ValueError(f"Expected joint vectors with shape (m, {self.n_joints}), got shape {Q.shape}")
        if not np.all(np.isfinite(Q)):
            raise ValueError("Expected finite joint vectors")
        P = np.empty((Q.shape[0], 7))
        _kinematics.forward_poses(Q, self.chain, P)
        return P

    def forward_transform(self, q: ArrayLike) -> np.ndarray:
        """Tip pose as a 4 x 4 homogeneous transform (tip frame -> base frame)."""
        T = np.eye(4)
        R = np.empty((3, 3))
        p = np.empty(3)
        _kinematics.forward(self._check_q(q), self.chain, R, p)
        T[:3, :3] = R
        T[:3, 3] = p
        return T

    def jacobian(self, q: ArrayLike) -> np.ndarray:
        """Geometric Jacobian at ``q``.

        Returns
        -------
        J : array, shape (6, n_joints)
            Rows 0-2: linear velocity of the tip point [m/s per rad/s]; rows 3-5: angular velocity [rad/s per
            rad/s]; both in base coordinates.
        """
        R = np.empty((3, 3))
        p = np.empty(3)
        J = np.empty((6, self.n_joints))
        _kinematics.forward_jacobian(self._check_q(q), self.chain, R, p, J)
        return J

    def within_limits(self, q: ArrayLike, tol: float = 0.0) -> bool:
        """True when every joint of ``q`` lies within [lower - tol, upper + tol]."""
        q = np.asarray(q, dtype=np.float64)
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))

    def clip(self, q: ArrayLike) -> np.ndarray:
        """``q`` clipped into the joint limits."""
        return np.minimum(np.maximum(np.asarray(q, dtype=np.float64), self.lower), self.upper)

    def pinocchio_model(self) -> tuple:
        """The full pinocchio model of the URDF, for cross-checks (``model, data, base_frame_id, tip_frame_id``;
        the tip frame is the tip link's, without a ``tool`` pose).
        """
        text = self.urdf_text
        model = pin.buildModelFromUrdf(self.urdf_path) if text is None else pin.buildModelFromXML(text)
        return model, model.createData(), model.getFrameId(self.base_link), model.getFrameId(self.tip_link)

    def __repr__(self):
        return (
            f"Robot({os.path.basename(self.urdf_path)!r}, {self.base_link!r} -> {self.tip_link!r}, "
            f"n_joints={self.n_joints})"
        )


_IIWA14 = None


def iiwa14() -> Robot:
    """The KUKA LBR iiwa 14 R820, chain ``link_0`` -> ``link_7`` (flange), reference joint limits.

    The kinematics equal pybullet_data's ``kuka_iiwa/model.urdf``; the limits are
    +-(2.94, 2.08, 2.94, 2.08, 2.94, 2.08, 3.03) rad, those of the reference experiments. The object is shared
    (it is immutable).
    """
    global _IIWA14
    if _IIWA14 is None:
        _IIWA14 = Robot.from_urdf(IIWA14_URDF, "link_0", "link_7")
    return _IIWA14


# -- robots in problem specs ---------------------------------------------------------------------------------------

#: Longest URDF text a spec may carry [characters].
MAX_URDF_CHARS = 2_000_000
#: Most joints of a chain in a spec.
MAX_JOINTS = 32
_SECTION_KEYS = {"name", "urdf", "sha256", "file", "base_link", "tip_link", "lower", "upper", "tool"}
_MAX_LABEL = 255


def robot_label(section) -> str:
    """A short name of a spec's ``robot`` section (not checked): the shipped robot's name, else its URDF file's."""
    if isinstance(section, dict):
        return section.get("name") or section.get("file", "a URDF")
    return str(section)


def shipped_robot(name: str) -> Robot:
    """A shipped robot by name (see :data:`ROBOTS`): its chain from base link to flange, the URDF's limits
    (the iiwa 14: the reference experiments' limits).

    Raises
    ------
    ValueError
        If ``name`` is not a shipped robot.
    """
    return robot_from_section(name)


def urdf_section(urdf_path, base_link: str, tip_link: str, lower=None, upper=None, tool=None) -> dict:
    """The ``robot`` section of a problem spec for a URDF file: its text, SHA-256 and file name travel with the
    spec, so that workers need no copy of the file.

    Parameters
    ----------
    urdf_path : str or path
    base_link, tip_link : str
    lower, upper : array-like, shape (n_joints,), optional
        Joint limits [rad] instead of the URDF's.
    tool : array-like, shape (7,), optional
        End-effector pose (x, y, z, qw, qx, qy, qz) [m] in the tip link's frame.

    Returns
    -------
    section : dict
        Plain data (str, lists of float), checked by building the robot once.
    """
    urdf_path = os.fspath(urdf_path)
    if not os.path.isfile(urdf_path):
        raise FileNotFoundError(f"URDF file not found: {urdf_path}")
    with open(urdf_path, encoding="utf-8") as f:
        text = f.read()
    section: dict = {"urdf": text, "sha256": hashlib.sha256(text.encode("utf-8")).hexdigest(),
                     "file": os.path.basename(urdf_path), "base_link": base_link, "tip_link": tip_link}
    for key, value in (("lower", lower), ("upper", upper), ("tool", tool)):
        if value is not None:
            section[key] = np.asarray(value, dtype=np.float64).tolist()
    checked = check_robot_section(section)
    robot_from_section(checked)
    return section  # a URDF section is its own normal form


def _label(value, key, where):
    if not isinstance(value, str) or not value or len(value) > _MAX_LABEL:
        raise ValueError(f"Expected {where}{key} as a non-empty string of at most {_MAX_LABEL} characters, "
                         f"got {str(value)[:80]!r}")
    return value


def _numbers(value, key, where, length=None):
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = np.empty(0)
        ok = False
    else:
        ok = arr.ndim == 1 and (arr.size == length if length else 1 <= arr.size <= MAX_JOINTS)
    if not ok or not np.all(np.isfinite(arr)) or np.any(np.abs(arr) > 1e6):
        want = f"{length} finite numbers" if length else f"1 to {MAX_JOINTS} finite numbers"
        raise ValueError(f"Expected {where}{key} as {want}, got {str(value)[:80]}")
    return arr.tolist()


def check_robot_section(section) -> str | dict:
    """The normalised ``robot`` section of a problem spec, or ValueError naming what is wrong.

    A section is the name of a shipped robot (:data:`ROBOTS`), or a map: ``{"name": ...}`` with optional
    ``base_link``, ``tip_link``, ``lower``, ``upper`` and ``tool``, or ``{"urdf": text, "sha256": hex digest of
    the UTF-8 text, "base_link": ..., "tip_link": ...}`` with optional ``file`` (a label: the file it was read
    from), ``lower``, ``upper`` and ``tool`` (see :func:`urdf_section`). Cheap: no robot is built.
    """
    where = "robot."
    if isinstance(section, str):
        section = {"name": section}
    if not isinstance(section, dict):
        raise ValueError(f"Expected robot as the name of a shipped robot ({', '.join(ROBOTS)}) or a map, got "
                         f"{type(section).__name__}")
    unknown = sorted(str(k)[:40] for k in set(section) - _SECTION_KEYS)
    if unknown:
        raise ValueError(f"Unknown robot key(s) {unknown}; known keys are {sorted(_SECTION_KEYS)}")
    out: dict = {}
    if ("name" in section) == ("urdf" in section):
        raise ValueError("Expected robot to name a shipped robot ('name') or carry a URDF ('urdf'), not both "
                         "or neither")
    if "name" in section:
        if section["name"] not in ROBOTS:
            raise ValueError(f"Unknown robot {str(section['name'])[:80]!r}; shipped robots are "
                             f"{', '.join(ROBOTS)} (or give a URDF)")
        if {"sha256", "file"} & set(section):
            raise ValueError("Expected sha256 and file only with a URDF text ('urdf')")
        out["name"] = section["name"]
    else:
        text = section["urdf"]
        if not isinstance(text, str) or len(text) > MAX_URDF_CHARS:
            raise ValueError(f"Expected robot.urdf as a text of at most {MAX_URDF_CHARS} characters")
        digest = section.get("sha256")
        actual = hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()
        if digest != actual:
            raise ValueError(f"robot.sha256 does not match the URDF text (expected {actual}, got "
                             f"{str(digest)[:80]!r})")
        out["urdf"], out["sha256"] = text, actual
        out["file"] = _label(section.get("file", "robot.urdf"), "file", where)
        for key in ("base_link", "tip_link"):
            if key not in section:
                raise ValueError(f"Expected robot.{key} with a URDF")
    for key in ("base_link", "tip_link"):
        if key in section:
            out[key] = _label(section[key], key, where)
    for key in ("lower", "upper"):
        if key in section:
            out[key] = _numbers(section[key], key, where)
    if "tool" in section:
        out["tool"] = _numbers(section["tool"], "tool", where, 7)
        if np.linalg.norm(out["tool"][3:]) < 1e-12:
            raise ValueError("Expected a non-zero quaternion in robot.tool[3:] (qw, qx, qy, qz)")
    return out["name"] if set(out) == {"name"} else out


_BUILT: OrderedDict = OrderedDict()
_BUILT_LOCK = threading.Lock()
_CACHE_SIZE = 32


def robot_from_section(section) -> Robot:
    """The robot of a spec's ``robot`` section (see :func:`check_robot_section`), built once per section and
    process (a :class:`Robot` is immutable, so it is shared).

    Raises
    ------
    ValueError
        For a bad section or a URDF that does not give the chain; the message names the URDF file and the link.
    """
    section = check_robot_section(section)
    if section == "iiwa14":
        return iiwa14()
    key = repr(section) if isinstance(section, str) else repr(sorted(
        (k, v) for k, v in section.items() if k != "urdf"))
    with _BUILT_LOCK:
        robot = _BUILT.get(key)
        if robot is not None:
            _BUILT.move_to_end(key)
            return robot
    s = {"name": section} if isinstance(section, str) else section
    options = {k: s.get(k) for k in ("lower", "upper", "tool")}
    if "name" in s:
        path, base, tip = ROBOTS[s["name"]]()
        try:
            robot = Robot.from_urdf(path, s.get("base_link", base), s.get("tip_link", tip), **options)
        except FileNotFoundError as exc:
            raise ProblemNotInstalled(f"The shipped robot {s['name']!r} is not installed here: {exc}") from None
    else:
        robot = Robot.from_urdf_text(s["urdf"], s["base_link"], s["tip_link"], name=s["file"], **options)
    if robot.n_joints > MAX_JOINTS:
        raise ValueError(f"Expected at most {MAX_JOINTS} joints in the robot's chain, got {robot.n_joints}")
    with _BUILT_LOCK:
        _BUILT[key] = robot
        if len(_BUILT) > _CACHE_SIZE:
            _BUILT.popitem(last=False)
    return robot
