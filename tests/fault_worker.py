"""``approxik-worker`` with an injected fault, for the fault suite.

    python tests/fault_worker.py [--poison SPACE/RUN/GENERATION/INDEX] [--die-at-task N]
                                 [--slow-after N [--slow-s S]] -- WORKER ARGUMENTS

``--poison``: the process kills itself (SIGKILL) when it starts evaluating that episode, every time (a task that
crashes whatever evaluates it). ``--die-at-task N``: it kills itself while evaluating its N-th task (a worker
killed young). ``--slow-after N``: from its N+1-th task on, every evaluation takes ``--slow-s`` seconds more (a
straggler; the extra time is inside the evaluation, so the worker reports it as its speed).
"""
import argparse
import os
import signal
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from worker import main as worker_main


def _key(text):
    space, run, generation, index = text.split("/")
    return (space, int(run), int(generation), int(index))


def _slowed(problem, seconds):
    class Slow:
        def evaluate(self, weights):
            time.sleep(seconds)
            return problem.evaluate(weights)

        def rollout(self, weights):
            time.sleep(seconds)
            return problem.rollout(weights)

    return Slow()


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    split = argv.index("--") if "--" in argv else len(argv)
    parser = argparse.ArgumentParser(prog="fault_worker")
    parser.add_argument("--poison", type=_key, default=None)
    parser.add_argument("--die-at-task", type=int, default=None)
    parser.add_argument("--slow-after", type=int, default=None)
    parser.add_argument("--slow-s", type=float, default=0.2)
    fault = parser.parse_args(argv[:split])
    evaluate, problem_of = worker_main.Worker.evaluate, worker_main.Worker._problem
    count = 0

    def faulty_evaluate(self, task):
        nonlocal count
        count += 1
        if task.key == fault.poison or count == fault.die_at_task:
            os.kill(os.getpid(), signal.SIGKILL)
        return evaluate(self, task)

    def faulty_problem(self, task):
        problem = problem_of(self, task)
        if fault.slow_after is not None and count > fault.slow_after:
            return _slowed(problem, fault.slow_s)
        return problem

    worker_main.Worker.evaluate = faulty_evaluate
    worker_main.Worker._problem = faulty_problem
    return worker_main.main(argv[split + 1:])


if __name__ == "__main__":
    sys.exit(main())
