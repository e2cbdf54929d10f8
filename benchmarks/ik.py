"""IK benchmark: approximate IK (LM, L-BFGS-B), exact IK and a plain pinocchio LM, measured in one run.

Methods alternate in blocks (50 targets, one path, one unreachable target), so machine drift affects all alike.

* **q = 0** (TRAC-IK's): 1000 uniform random configurations within the limits (fixed seed) -> FK -> target, each
  solved from q = 0 with weights 1/1; solved = every position component < 1e-5 m and every rotation component
  < 1e-5 rad.
* **trajectory**: 20 smooth joint-space paths of 101 waypoints (minimum-jerk between random configurations within
  60 % of the range), FK -> targets, each waypoint warm-started from the previous solution.
* **unreachable**: 200 targets 1.5 m from the shoulder (the joint-2 axis at z = 0.36 m), orientation with z along the
  direction from the shoulder, so the best achievable pose is the stretched arm: 0.901 m reach, a position gap of
  0.599 m, exact orientation. Excess = achieved position error - 0.599 m. Default weights (1, 0.001), from q = 0.

Run: ``python -m benchmarks.ik [--targets 1000]``.
"""
import argparse
import time

import numpy as np

import approxik
from approxik import ApproximateIK, ExactIK
from approxik.ik import ScipyLBFGSB
from approxik.rotations import log_map, matrix_from_quaternion, quaternion_from_matrix
from benchmarks._table import print_table

TOL = 1e-5
SHOULDER = np.array([0.0, 0.0, 0.36])
REACH = 0.901


class PinocchioLM:
    """Straightforward Python LM on pinocchio (the baseline): lambda = E + 1e-6, clamp to limits, restarts."""

    def __init__(self, robot, position_weight=1.0, rotation_weight=1.0, max_iter=100, restarts=20, seed=0):
        import pinocchio as pin

        self.pin = pin
        self.robot = robot
        self.model, self.data, self.fb, self.ft = robot.pinocchio_model()
        self.sw = np.sqrt(np.r_[[position_weight] * 3, [rotation_weight] * 3])
        self.max_iter = max_iter
        rng = np.random.default_rng(seed)
        self.seeds = [np.zeros(robot.n_joints)] + list(rng.uniform(robot.lower, robot.upper, (restarts, 7)))

    def _residual(self, q, Rd, pd):
        pin = self.pin
        J = pin.computeFrameJacobian(self.model, self.data, q, self.ft, pin.LOCAL_WORLD_ALIGNED)
        M = self.data.oMf[self.ft]
        r = pin.log3(M.rotation @ Rd.T)
        f = self.sw * np.r_[M.translation - pd, r]
        A = self.sw[:, None] * np.vstack([J[:3], pin.Jlog3(M.rotation @ Rd.T) @ J[3:]])
        return f, A

    def solve(self, pose, q_seed):
        Rd = self.pin.Quaternion(pose[3], pose[4], pose[5], pose[6]).normalized().toRotationMatrix()
        pd = pose[:3]
        lo, hi = self.robot.lower, self.robot.upper
        best = None
        for start in [q_seed] + self.seeds[1:]:
            q = np.clip(start, lo, hi)
            for _ in range(self.max_iter):
                f, A = self._residual(q, Rd, pd)
                if np.all(np.abs(f) < TOL * self.sw):
                    break
                E = 0.5 * f @ f
                dq = np.linalg.solve(A.T @ A + (E + 1e-6) * np.eye(len(q)), -A.T @ f)
                q = np.clip(q + dq, lo, hi)
            f, _ = self._residual(q, Rd, pd)
            ok = bool(np.all(np.abs(f) < TOL * self.sw))
            if best is None or ok or f @ f < best[1]:
                best = (q, f @ f, ok)
            if ok:
                break
        return best[0], best[2]


def reached(robot, q, pose):
    """Every position component < 1e-5 m and every rotation-vector component < 1e-5 rad."""
    T = robot.forward_transform(q)
    Rd = np.empty((3, 3))
    matrix_from_quaternion(pose[3:] / np.linalg.norm(pose[3:]), Rd)
    r = np.empty(3)
    log_map(Rd.T @ T[:3, :3], r)
    return bool(np.all(np.abs(T[:3, 3] - pose[:3]) < TOL) and np.all(np.abs(r) < TOL))


def min_jerk(q0, q1, n):
    s = np.linspace(0, 1, n)[:, None]
    return q0 + (q1 - q0) * (10 * s**3 - 15 * s**4 + 6 * s**5)


def stretch_orientation(u):
    """A quaternion whose z axis is ``u`` (unit)."""
    z = u / np.linalg.norm(u)
    x = np.cross([0.0, 1.0, 0.0], z)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross([1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    q = np.empty(4)
    quaternion_from_matrix(np.column_stack([x, y, z]), q)
    return q


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--targets", type=int, default=1000, help="targets of the q = 0 protocol")
    parser.add_argument("--paths", type=int, default=20, help="trajectories of 101 waypoints")
    parser.add_argument("--unreachable", type=int, default=200, help="unreachable targets")
    parser.add_argument("--quick", action="store_true", help="20 targets, 2 paths, 5 unreachable (a smoke test)")
    args = parser.parse_args()
    if args.quick:
        args.targets, args.paths, args.unreachable = 20, 2, 5

    robot = approxik.iiwa14()
    tight = ScipyLBFGSB(gradient_tolerance=1e-12, function_tolerance=1e-16)
    methods = {
        "approximate IK (LM)": (
            ApproximateIK(robot, 1.0, 1.0, restarts=20),
            ApproximateIK(robot, 1.0, 1.0, restarts=0),
            ApproximateIK(robot),
        ),
        "approximate IK (reference L-BFGS-B, compiled)": (
            ApproximateIK(robot, 1.0, 1.0, method="lbfgsb", restarts=5),
            ApproximateIK(robot, 1.0, 1.0, method="lbfgsb"),
            ApproximateIK(robot, method="lbfgsb"),
        ),
        "approximate IK (scipy L-BFGS-B, tight)": (
            ApproximateIK(robot, 1.0, 1.0, method=tight, restarts=5),
            ApproximateIK(robot, 1.0, 1.0, method=tight),
            ApproximateIK(robot, method=tight),
        ),
        "approximate IK (scipy L-BFGS-B, reference stopping)": (
            ApproximateIK(robot, 1.0, 1.0, method="scipy", restarts=5),
            ApproximateIK(robot, 1.0, 1.0, method="scipy"),
            ApproximateIK(robot, method="scipy"),
        ),
        "exact IK (KDL NR, eps 1e-5, 150 it.)": (ExactIK(robot), ExactIK(robot), ExactIK(robot)),
        "pinocchio Python LM (baseline)": (
            PinocchioLM(robot, restarts=20),
            PinocchioLM(robot, restarts=0),
            PinocchioLM(robot, 1.0, 0.001, restarts=0),
        ),
    }

    def run(solver, pose, seed):
        t0 = time.perf_counter()
        out = solver.solve(pose, seed)
        dt = time.perf_counter() - t0
        q = out[0] if isinstance(out, tuple) else out.q
        return q, dt

    rng = np.random.default_rng(0)
    Q = rng.uniform(robot.lower, robot.upper, (args.targets, 7))
    targets = robot.forward_batch(Q)
    zero = np.zeros(7)
    paths = []
    for _ in range(args.paths):
        a, b = rng.uniform(0.6 * robot.lower, 0.6 * robot.upper, (2, 7))
        qs = min_jerk(a, b, 101)
        paths.append((qs[0], robot.forward_batch(qs)))
    far = []
    while len(far) < args.unreachable:
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        if np.degrees(np.arccos(u[2])) <= 100:
            far.append(np.r_[SHOULDER + 1.5 * u, stretch_orientation(u)])

    # warm up (numba compilation) outside the timings
    for cold, warm, _ in methods.values():
        run(cold, targets[0], zero)
        run(warm, targets[0], zero)

    stats = {name: {"t0": [], "ok0": 0, "tw": [], "okw": 0, "excess": [], "inside": 0, "n": 0} for name in methods}
    # methods alternate in blocks of 50 targets: robust to machine drift without trashing each other's caches
    for start in range(0, len(targets), 50):
        for name, (cold, _, _) in methods.items():
            s = stats[name]
            for pose in targets[start:start + 50]:
                q, dt = run(cold, pose, zero)
                s["t0"].append(dt)
                s["ok0"] += reached(robot, q, pose)
                s["inside"] += robot.within_limits(q)
                s["n"] += 1
    for q_first, poses in paths:
        for name, (_, warm, _) in methods.items():
            s = stats[name]
            q = q_first
            for pose in poses:
                q, dt = run(warm, pose, q)
                s["tw"].append(dt)
                s["okw"] += reached(robot, q, pose)
                s["inside"] += robot.within_limits(q)
                s["n"] += 1
    for pose in far:
        for name, (_, _, unreach) in methods.items():
            s = stats[name]
            q, _ = run(unreach, pose, zero)
            gap = np.linalg.norm(pose[:3] - SHOULDER) - REACH
            s["excess"].append(np.linalg.norm(robot.forward(q)[:3] - pose[:3]) - gap)
            s["inside"] += robot.within_limits(q)
            s["n"] += 1

    rows = []
    for name, s in stats.items():
        t0 = np.array(s["t0"]) * 1e6
        tw = np.array(s["tw"]) * 1e6
        ex = np.array(s["excess"]) * 1e3
        rows.append([
            name,
            f"{100 * s['ok0'] / len(targets):.1f} %",
            f"{np.median(t0):.0f}",
            f"{np.mean(t0):.0f}",
            f"{np.median(tw):.1f}",
            f"{100 * s['okw'] / len(tw):.1f} %",
            f"{np.median(ex):.3f}",
            f"{np.max(ex):.1f}",
            f"{100 * s['inside'] / s['n']:.1f} %",
        ])
    print_table(
        ["method", "solved from q=0", "median us", "mean us", "warm us/waypoint", "warm solved",
         "unreach. excess median mm", "max mm", "inside limits"],
        rows,
        title=f"IK benchmark, KUKA LBR iiwa 14 ({len(targets)} targets from q = 0, {len(paths)} x 101 waypoints, "
        f"{len(far)} unreachable targets)",
    )
    print("\nFor scale: TRAC-IK publishes 99.84 % at 310 us mean for this arm (C++, 2 threads, other hardware).")


if __name__ == "__main__":
    main()
