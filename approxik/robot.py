"""Serial revolute chains read from URDF, with compiled forward kinematics and Jacobians.

Pinocchio parses the URDF; the chain between two links is then flattened into plain arrays (fixed placements and
joint axes) that the compiled kernels in :mod:`approxik._kinematics` evaluate. Pinocchio remains the ground truth
in the tests.
"""
from __future__ import annotations

import os
from importlib import resources

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from . import _kinematics
from ._validation import check_vector

__all__ = ["IIWA14_URDF", "Robot", "iiwa14"]

#: Path of the shipped KUKA LBR iiwa 14 R820 URDF (chain ``link_0`` -> ``link_7``).
IIWA14_URDF = str(resources.files("approxik") / "data" / "iiwa14.urdf")

_AXIS_KIND = {"JointModelRX": 0, "JointModelRY": 1, "JointModelRZ": 2, "JointModelRevoluteUnaligned": -1}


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
        The URDF the chain was read from.
    chain : tuple (fixed, axes, axis_kind)
        The chain as the arrays the compiled kernels take (see :mod:`approxik._kinematics`): fixed transforms
        (n_joints + 1, 4, 4), joint axes (n_joints, 3) and axis kinds (n_joints,) int64.
    """

    def __init__(self, urdf_path: str, base_link: str, tip_link: str, joint_names: tuple, fixed: np.ndarray,
                 axes: np.ndarray, axis_kind: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> None:
        self.urdf_path = urdf_path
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
    def from_urdf(cls, urdf_path, base_link, tip_link, lower=None, upper=None):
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
            raise ValueError(f"The chain from {base_link!r} to {tip_link!r} has no moving joints")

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
                raise ValueError(
                    f"Joint {model.names[jid]!r} is of type {short}; only revolute joints with limits are supported"
                )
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
        if lower is not None:
            lo = check_vector(lower, n, "lower")
        if upper is not None:
            hi = check_vector(upper, n, "upper")
        if np.any(lo > hi) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(f"Expected finite joint limits with lower <= upper, got lower={lo}, upper={hi}")
        return cls(urdf_path, base_link, tip_link, tuple(names), fixed, axes, kinds, lo, hi)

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
        """The full pinocchio model of the URDF, for cross-checks (``model, data, base_frame_id, tip_frame_id``)."""
        model = pin.buildModelFromUrdf(self.urdf_path)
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
