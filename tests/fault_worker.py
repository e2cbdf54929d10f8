"""``approxik-worker`` with an injected fault, for the fault suite.

    python tests/fault_worker.py [--poison SPACE/RUN/GENERATION/INDEX] [--die-at-task N]
                                 [--slow-after N [--slow-s S]] [--die-after-acks K] [--freeze-after-acks K]
                                 -- WORKER ARGUMENTS

``--poison``: the process kills itself (SIGKILL) when it starts evaluating that episode, every time (a task that
crashes whatever evaluates it). ``--die-at-task N``: it kills itself while evaluating its N-th task (a worker
killed young). ``--slow-after N``: from its N+1-th task on, every evaluation takes ``--slow-s`` seconds more (a
straggler; the extra time is inside the evaluation, so the worker reports it as its speed).
``--die-after-acks K`` / ``--freeze-after-acks K``: once K result batches were acknowledged, the worker kills
(SIGKILL) or stops (SIGSTOP, once; SIGCONT resumes it) itself when it starts its next task: a death or freeze of a
worker that has delivered work and holds a lease, at a point the code defines rather than a moment a test picks.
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

        def __getattr__(self, name):  # everything else (trajectory, spec, ...) is the problem's
            return getattr(problem, name)

    return Slow()


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    split = argv.index("--") if "--" in argv else len(argv)
    parser = argparse.ArgumentParser(prog="fault_worker")
    parser.add_argument("--poison", type=_key, default=None)
    parser.add_argument("--die-at-task", type=int, default=None)
    parser.add_argument("--slow-after", type=int, default=None)
    parser.add_argument("--slow-s", type=float, default=0.2)
    parser.add_argument("--die-after-acks", type=int, default=None)
    parser.add_argument("--freeze-after-acks", type=int, default=None)
    fault = parser.parse_args(argv[:split])
    evaluate, problem_of = worker_main.Worker.evaluate, worker_main.Worker._problem
    send = worker_main.Worker._send_results
    count = acks = 0
    frozen = False

    def counted_send(self, ns, zid, lease, results):
        nonlocal acks
        ok = send(self, ns, zid, lease, results)
        acks += bool(ok)
        return ok

    def faulty_evaluate(self, task):
        nonlocal count, frozen
        count += 1
        if task.key == fault.poison or count == fault.die_at_task:
            os.kill(os.getpid(), signal.SIGKILL)
        if fault.die_after_acks is not None and acks >= fault.die_after_acks:
            os.kill(os.getpid(), signal.SIGKILL)
        if fault.freeze_after_acks is not None and acks >= fault.freeze_after_acks and not frozen:
            frozen = True
            os.kill(os.getpid(), signal.SIGSTOP)
        return evaluate(self, task)

    def faulty_problem(self, task):
        problem = problem_of(self, task)
        if fault.slow_after is not None and count > fault.slow_after:
            return _slowed(problem, fault.slow_s)
        return problem

    worker_main.Worker.evaluate = faulty_evaluate
    worker_main.Worker._send_results = counted_send
    worker_main.Worker._problem = faulty_problem
    return worker_main.main(argv[split + 1:])


if __name__ == "__main__":
    sys.exit(main())
