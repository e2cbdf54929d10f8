"""Calibrate the pouring problem's initial CMA-ES step sizes: how far does a perturbation of the imitated weights
move the end effector in each policy space?

For each space and step size sigma, 40 weight vectors ``initial_weights + sigma * N(0, I)`` are executed
kinematically (the compiled episode of the space without physics: the robot follows its commands exactly) and the
mean over the episode of the distance between the perturbed and the unperturbed flange positions is averaged
over the samples. The problem's defaults, 60 (joint) and 30 (Cartesian), move the flange by about 2 cm (2.1 and
1.8 cm): similar displacements with the joint-space sigma at 2 times the Cartesian one, the lower end of the
paper's rule of 2 to 3. Run: ``python -m benchmarks.pouring_sigma [--samples 40] [--quick]``.
"""

import argparse

import numpy as np

import approxik
from approxik.policies import run_cartesian_episode, run_joint_episode
from benchmarks._table import print_table

SIGMAS = (10.0, 20.0, 30.0, 45.0, 60.0, 90.0)


def flange_paths(problem, W):
    """Flange positions (len(W), n_steps, 3) [m] of the weight vectors ``W`` executed kinematically from the
    problem's start (the physics task's DMP start and goal and start joints).
    """
    c = problem.constants
    nf = c.n_features
    task = problem.start.task
    out = []
    for w in W:
        if problem.space == "joint":
            tr = run_joint_episode(problem.robot, c, w.reshape(-1, nf), task.q_init, task.dmp_goal)
        else:
            tr = run_cartesian_episode(problem.robot, c, w.reshape(6, nf), task.dmp_start, task.dmp_goal,
                                       task.q_init, problem.ik)
        out.append(tr.poses[:, :3])
    return np.array(out)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--samples", type=int, default=40, help="perturbed weight vectors per sigma (default: 40)")
    parser.add_argument("--quick", action="store_true", help="2 samples per sigma (a smoke test)")
    args = parser.parse_args(argv)
    samples = 2 if args.quick else args.samples
    rows = []
    for space in approxik.SPACES:
        p = approxik.make_problem("pouring", space)
        base = flange_paths(p, p.initial_weights[None])[0]
        rng = np.random.default_rng(0)
        row = [space]
        for sigma in SIGMAS:
            W = p.initial_weights + sigma * rng.normal(size=(samples, p.n_weights))
            d = np.linalg.norm(flange_paths(p, W) - base, axis=2).mean()
            row.append(f"{100 * d:.2f}")
        row.append(f"{p.initial_sigma:g}")
        rows.append(row)
    print_table(["space"] + [f"sigma {s:g}: cm" for s in SIGMAS] + ["default sigma"], rows,
                title=f"Mean flange displacement [cm] caused by weight perturbations (pouring, kinematic, "
                      f"{samples} samples per sigma)")


if __name__ == "__main__":
    main()
