"""The coordinator's pieces on their own: the output folder, the engine (in-process, no Zenoh), the observers and
the server's handlers (fake queries, no Zenoh)."""
import io
import threading

import numpy as np
import pytest

import protocol
from approxik.problems import Problem
from coordinator.engine import Engine, Job, Observer, evaluate_locally
from coordinator.experiment import ExperimentConfig, ExperimentJob
from coordinator.folder import JOURNAL, OutputFolder, OutputFolderError
from coordinator.observers import ProgressBar, Recording
from coordinator.scheduler import Scheduler
from coordinator.server import Server
from coordinator.sweep import Sweep, SweepConfig


def small(**kw):
    d = dict(problem="viapoint", spaces=["joint"], runs=1, episodes=42, popsize=21)
    d.update(kw)
    return ExperimentConfig(**d)


class Events(Observer):
    """Collects what an engine tells its observers."""

    def __init__(self):
        self.episodes, self.generations, self.closed = [], [], False

    def episode(self, engine, key, reward, trajectory):
        self.episodes.append((key, reward, trajectory))

    def generation(self, engine, record):
        self.generations.append(record)

    def close(self, engine):
        self.closed = True


# -- output folder ----------------------------------------------------------------------------------------------------
def test_folder_lock_header_and_resume_checks(tmp_path):
    cfg = small()
    job_id = cfg.experiment_id
    folder = OutputFolder(str(tmp_path), job_id, cfg)
    assert folder.records == [] and folder.previous == {}
    folder.open_journal()
    with pytest.raises(OutputFolderError, match="in use by another coordinator"):
        OutputFolder(str(tmp_path), job_id, cfg, resume=True)
    folder.append({"space": "joint", "run": 0, "generation": 0, "digest": "d", "rewards": [1.0], "info": [{}]})
    folder.journal.close()
    folder.release()
    with pytest.raises(OutputFolderError, match="already holds this experiment"):
        OutputFolder(str(tmp_path), job_id, cfg)
    with pytest.raises(OutputFolderError, match="not this one"):
        OutputFolder(str(tmp_path), "another", cfg, resume=True)
    with pytest.raises(OutputFolderError, match="no experiment journal"):
        OutputFolder(str(tmp_path / "empty"), job_id, cfg, resume=True)
    again = OutputFolder(str(tmp_path), job_id, cfg, resume=True)  # refusals released the lock
    assert [r["rewards"] for r in again.records] == [[1.0]]  # the header is not a generation record
    again.release()
    assert (tmp_path / JOURNAL).exists()


# -- engine -----------------------------------------------------------------------------------------------------------
def test_engine_runs_a_job_in_process_and_tells_its_observers():
    exp = ExperimentJob(small())
    journal, events = [], Events()
    engine = Engine(exp, Scheduler(), journal=journal, observers=[events])
    assert isinstance(exp, Job)
    first = exp.runs[("joint", 0)].X.copy()
    assert engine.run_in_process(threading.Event()) == "done" and engine.done
    assert journal == exp.generation_records and len(journal) == 2 == len(events.generations)
    assert len(events.episodes) == 42 and engine.episodes_this_process == 42
    assert all(t == {} for _, _, t in events.episodes)  # no recording: tasks do not ask for trajectories
    expected = [exp.problems["joint"].evaluate(x) for x in first]
    assert journal[0]["rewards"] == expected
    engine.close()
    assert events.closed


def test_engine_books_a_generation_completed_elsewhere_as_if_recorded_here():
    # a serve process of the job (holding the run's strategy) completed it: the leader's job, journal, counts and
    # observers take it as if its episodes were recorded here, and nothing is told to a strategy
    there = ExperimentJob(small())
    x = there.runs[("joint", 0)].X.copy()
    for i, reward in enumerate(-np.arange(21.0)):
        rec = there.record("joint", 0, 0, i, float(reward), {"status": "ok", "worker": "w"})
    here = ExperimentJob(small())
    journal, events = [], Events()
    engine = Engine(here, Scheduler(), journal=journal, observers=[events])
    best = x[0]  # reward 0: the best of the generation
    engine.book(rec, best)
    assert journal == [rec] == here.generation_records == [g for g in events.generations]
    assert [k for k, _, _ in events.episodes] == [("joint", 0, 0, i) for i in range(21)]
    assert engine.episodes_done == 21 and engine.core.best[("joint", 0)] == 0.0
    state = here.runs[("joint", 0)]
    assert state.history == list(-np.arange(21.0)) and state.best_reward == 0.0 and state.best_episode == 1
    np.testing.assert_array_equal(state.best_weights, best)
    with pytest.raises(ValueError, match="does not follow"):  # the same generation twice
        engine.book(rec, best)
    assert len(journal) == 1 and engine.episodes_done == 21


def test_engine_stops_when_asked():
    engine = Engine(ExperimentJob(small()), Scheduler())
    stop = threading.Event()
    stop.set()
    assert engine.run_in_process(stop) == "interrupted" and engine.episodes_done == 0


def test_in_process_trajectories_are_the_workers_and_keep_the_reward():
    exp = ExperimentJob(small())
    events = Events()
    engine = Engine(exp, Scheduler(), trajectories=True, observers=[events])
    x = exp.runs[("joint", 0)].X[0].copy()
    engine.run_in_process(threading.Event())
    (key, reward, trajectory), *_ = events.episodes
    assert key == ("joint", 0, 0, 0) and reward == exp.problems["joint"].evaluate(x)
    rollout = exp.problems["joint"].rollout(x)
    np.testing.assert_array_equal(trajectory["joints"], rollout.joints)
    np.testing.assert_array_equal(trajectory["positions"], rollout.poses[:, :3])
    task = protocol.Task("e", "joint", 0, 0, 0, 1, exp.problems["joint"].spec, "k", x, trajectory=True)
    result = protocol.decode(protocol.encode(evaluate_locally(exp.problems["joint"], task, "w")))
    np.testing.assert_array_equal(result.trajectory["joints"], rollout.joints)  # the same through the wire


def test_engine_verification_distrusts_a_lying_worker():
    exp = ExperimentJob(small(episodes=21))
    engine = Engine(exp, Scheduler(batch_size=21), verify=1.0)
    lease_id, _, tasks, token = engine.scheduler.lease("liar", 21, 0.0, 2, 0.0)
    for t in tasks:
        res = protocol.Result(t.experiment, t.space, t.run, t.generation, t.index, t.attempt, "ok", -0.001, "",
                              "liar", 0.0)
        assert engine.handle_result(res, lease_id, token) == "accepted"  # held for a second opinion
    assert engine.episodes_done == 0 and engine.scheduler.queued == 21
    lease_id, _, tasks, token = engine.scheduler.lease("honest", 21, 0.0, 2, 0.0)
    problem = exp.problems["joint"]
    for t in tasks:
        engine.handle_result(evaluate_locally(problem, t, "honest"), lease_id, token)
    assert engine.untrusted == {"liar"}
    while engine.scheduler.queued:  # second opinions that only "honest" could give: the coordinator's own
        assert engine.lease("honest") is None
    assert engine.done and engine.counters["verified"] >= 1
    assert engine.counters["mismatches"] >= 1
    assert {i["worker"] for i in exp.generation_records[0]["info"]} <= {"honest", "coordinator"}


def test_a_sweep_is_a_job_and_forgets_an_untrusted_workers_rewards():
    cfg = SweepConfig(problem="viapoint", spaces=["joint"], weight_index=3, offsets=[-1.0, 0.0, 1.0],
                      base_weights={"joint": [0.0] * 350})
    sweep = Sweep(cfg)
    assert isinstance(sweep, Job)
    engine = Engine(sweep, Scheduler(batch_size=2))
    lease_id, _, tasks, token = engine.scheduler.lease("w", 2, 0.0, 1, 0.0)
    for t in tasks:
        engine.handle_result(evaluate_locally(sweep.problems["joint"], t, "w"), lease_id, token)
    assert [t.index for t in sweep.unrecord_by("w")] == [0, 1]
    assert sweep.runs[("joint", 0)].rewards == [None, None, None]


# -- observers --------------------------------------------------------------------------------------------------------
def test_progress_bar_counts_episodes():
    stream = io.StringIO()
    bar = ProgressBar("viapoint", ["joint"], stream=stream)
    engine = Engine(ExperimentJob(small()), Scheduler(), observers=[bar])
    engine.run_in_process(threading.Event())
    assert bar.bar.n == 42 and "workers 0" in bar.postfix(engine)
    engine.close()
    assert "42/42" in stream.getvalue()


class FakeRecorder:
    def __init__(self, spaces):
        self.best = {s: -np.inf for s in spaces}
        self.improvements, self.generations = [], 0

    def generation(self, space, run, generation, best_so_far):
        self.generations += 1

    def improved(self, space, run, episode, reward, trajectory):
        self.best[space] = reward
        self.improvements.append((space, episode, reward, trajectory))

    def service(self, elapsed, rate, workers):
        pass

    def close(self):
        pass


def test_recording_shows_the_returned_trajectory_and_runs_no_rollout(monkeypatch):
    exp = ExperimentJob(small(runs=2))
    recorder = FakeRecorder(["joint"])
    engine = Engine(exp, Scheduler(), trajectories=True)
    engine.observers.append(Recording(recorder, engine))
    returned = {}

    def evaluating(problem, task, worker):  # stands in for the workers: what they returned, by episode
        result = evaluate_locally(problem, task, worker)
        returned[task.key] = result.trajectory
        return result

    rollouts = [0]
    original = Problem.rollout

    def counting(self, weights):
        rollouts[0] += 1
        return original(self, weights)

    monkeypatch.setattr(Problem, "rollout", counting)
    while not engine.done:
        lease_id, _, tasks, token = engine.scheduler.lease("w", 1 << 30, 0.0, 1, 0.0)
        for t in tasks:
            engine.handle_result(evaluating(exp.problems["joint"], t, "w"), lease_id, token)
    assert rollouts[0] == 84  # one per episode, none for the recording
    assert recorder.generations == 4 and recorder.improvements
    for space, episode, reward, trajectory in recorder.improvements:
        (key,) = [k for k, t in returned.items() if t is trajectory]  # the trajectory a worker returned
        assert exp.runs[(space, key[1])].history[episode - 1] == reward  # ... for the improving episode


# -- server -----------------------------------------------------------------------------------------------------------
class Query:
    """What the server's handlers use of a Zenoh query."""

    def __init__(self, message, key="approxik/t/lease"):
        payload = protocol.encode(message)
        self.payload = type("P", (), {"to_bytes": lambda _: payload})()
        self.key_expr = key
        self.replies = []

    def reply(self, key, data):
        self.replies.append(protocol.decode(data))

    def reply_err(self, data):
        self.replies.append(data)

    def drop(self):
        pass


def serve(server, kind, item, now=0.0):
    """One inbox item through the server's translation, the core and back out as replies."""
    server.engine.reply = server._reply
    server.engine.handle(server._event(kind, item), now)


def test_server_leases_tasks_that_ask_for_trajectories_and_applies_results():
    exp = ExperimentJob(small(episodes=21))
    engine = Engine(exp, Scheduler(batch_size=21), trajectories=True)
    server = Server(engine)
    q = Query(protocol.WorkRequest("w0", 64, 0.0))
    serve(server, "lease", q)
    assert engine.core.held == [] and engine.live_workers == set()  # a request is no liveliness token
    (lease,) = q.replies
    assert isinstance(lease, protocol.Lease) and all(t.trajectory for t in lease.tasks)
    results = [evaluate_locally(exp.problems["joint"], t, "w0") for t in lease.tasks]
    r = Query(protocol.ResultBatch("w0", lease.lease_id, results, lease.token), "approxik/t/results")
    serve(server, "results", r)
    assert r.replies[0] == protocol.Ack(21, 0, 0) and engine.done
    idle = Query(protocol.WorkRequest("w0", 64, 0.0))
    serve(server, "lease", idle)
    assert engine.core.held == [] and isinstance(idle.replies[0], protocol.Wait)
    bad = Query(protocol.Wait(1.0))  # not a lease request
    serve(server, "lease", bad)
    assert b"malformed lease request" in bad.replies[0] and engine.counters["malformed"] == 1


def test_a_batch_that_completes_several_generations_hands_out_all_their_successors_at_once():
    exp = ExperimentJob(small(runs=2, episodes=42))
    engine = Engine(exp, Scheduler(batch_size=64))
    server = Server(engine)
    first = Query(protocol.WorkRequest("w0", 64, 0.0))
    serve(server, "lease", first)
    (lease,) = first.replies
    assert len(lease.tasks) == 42  # generation 0 of both runs
    waiting = Query(protocol.WorkRequest("w1", 64, 0.0))
    serve(server, "lease", waiting)
    assert waiting.replies == []  # nothing queued: held
    results = [evaluate_locally(exp.problems["joint"], t, "w0") for t in lease.tasks]
    serve(server, "results", Query(protocol.ResultBatch("w0", lease.lease_id, results, lease.token)))
    (successors,) = waiting.replies
    assert isinstance(successors, protocol.Lease) and {(t.run, t.generation) for t in successors.tasks} == {
        (0, 1), (1, 1)} and len(successors.tasks) == 42


def test_a_lost_workers_waiting_request_gets_no_lease():
    # its request waited (long poll) when its token went: a lease granted to it would be lost, and a suspect in it
    # charged when it expires
    import zenoh

    exp = ExperimentJob(small(episodes=21))
    engine = Engine(exp, Scheduler(batch_size=1))
    server = Server(engine)
    serve(server, "lease", Query(protocol.WorkRequest("w0", 64, 0.0)))
    assert engine.core.held == []  # w0 takes a task
    waiting = Query(protocol.WorkRequest("w1", 64, 0.0))
    engine.scheduler._queue.clear()  # nothing else queued: w1's request is held
    serve(server, "lease", waiting)
    assert len(engine.core.held) == 1 and waiting.replies == []
    gone = type("S", (), {"key_expr": "approxik/t/alive/worker/w1", "kind": zenoh.SampleKind.DELETE})()
    serve(server, "alive", gone, 0.5)
    assert engine.core.held == [] and isinstance(waiting.replies[0], protocol.Wait)
    assert "w1" not in engine.scheduler.workers_with_leases()


def test_a_running_job_collects_garbage_less_often_and_restores_the_thresholds():
    import gc

    from coordinator.engine import GC_THRESHOLD, few_collections

    before = gc.get_threshold()
    seen = []

    class Seeing(Observer):
        def episode(self, engine, key, reward, trajectory):
            seen.append(gc.get_threshold()[0])

    engine = Engine(ExperimentJob(small(episodes=21)), Scheduler(), observers=[Seeing()])
    assert engine.run_in_process(threading.Event()) == "done"
    assert seen and set(seen) == {GC_THRESHOLD} and gc.get_threshold() == before
    with pytest.raises(KeyError), few_collections():
        raise KeyError("an error inside")
    assert gc.get_threshold() == before


def test_replies_are_sent_in_order_from_their_own_thread_and_flushed_on_close():
    from coordinator.server import Replier

    release, sent, threads = threading.Event(), [], set()

    def send(instruction):
        threads.add(threading.current_thread().name)
        if instruction == "first":
            assert release.wait(60)  # a reply that waits for the router: the loop goes on meanwhile
        sent.append(instruction)

    replier = Replier(send)
    for instruction in ("first", "second", "third"):
        replier.put(instruction)  # returns while the first reply still waits
    assert sent == []
    release.set()
    replier.close()
    assert sent == ["first", "second", "third"] and threads == {"approxik-replies"}
