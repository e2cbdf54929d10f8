"""Approximate vs exact IK along a pose trajectory (``approxik compare-ik``): joints, reached poses and errors."""
from __future__ import annotations

import numpy as np

from .ik import ApproximateIK, ExactIK, IKSolver
from .policies import apply_command
from .robot import iiwa14

__all__ = ["compare_ik"]


def compare_ik(poses):
    """Approximate (LM, w_pos 1, w_rot 0.001) and exact IK (eps 1e-5, 150 iterations) warm-started along
    ``poses`` in the closed loop of the policy spaces (:func:`approxik.policies.apply_command`: a result the solver
    does not accept, a failed exact solve, leaves the joints where they are).

    Returns
    -------
    dict
        Label ("approximate IK", "exact IK") -> {"joints": (n, 7), "poses": (n, 7) reached flange poses,
        "position_error": (n,) [m], "rotation_error": (n,) [rad], "failed": (n,) bool: the target was not
        reached}.
    """
    robot = iiwa14()
    out = {}
    solvers: dict[str, IKSolver] = {"approximate IK": ApproximateIK(robot), "exact IK": ExactIK(robot)}
    cold = ApproximateIK(robot, restarts=10)
    q0 = cold.solve(poses[0], np.zeros(robot.n_joints)).q  # the same start for both
    for label, ik in solvers.items():
        q = q0.copy()
        Q, err_p, err_r, failed = [], [], [], []
        for pose in poses:
            res = ik.solve(pose, q)
            apply_command(res.q, ik.accepts(res), robot.lower, robot.upper, True, q)
            failed.append(not res.success)
            Q.append(q.copy())
            achieved = robot.forward(q)
            err_p.append(np.linalg.norm(achieved[:3] - pose[:3]))
            err_r.append(2 * np.arccos(min(1.0, abs(float(achieved[3:] @ pose[3:])))))
        joints = np.array(Q)
        out[label] = {"joints": joints, "poses": robot.forward_batch(joints), "position_error": np.array(err_p),
                      "rotation_error": np.array(err_r), "failed": np.array(failed)}
    return out
