"""The coordinator's core as a state machine: lists of events in, lists of instructions out (no Zenoh, no clock)."""
import pytest

import protocol
from coordinator.core import (
    Closing,
    Core,
    Evaluate,
    Evaluated,
    LeaseRequested,
    MessageMalformed,
    Notice,
    ReplyAck,
    ReplyError,
    ReplyLease,
    ReplyWait,
    ResultsArrived,
    TasksReady,
    Tick,
    WorkerAppeared,
    WorkerGone,
)
from coordinator.scheduler import Scheduler


class Config:
    failure_reward = -1e6


class Run:
    history = ()


class Job:
    """The smallest job: one run of one generation of ``n`` tasks, rewards kept in a dict."""

    id = "job"
    config = Config()

    def __init__(self, n=3):
        self.tasks = [protocol.Task("job", "joint", 0, 0, i, 0, {}, "k", [float(i)]) for i in range(n)]
        self.runs = {("joint", 0): Run()}
        self.rewards = {}
        self.more = False  # a successor generation follows

    @property
    def done(self):
        return not self.more and len(self.rewards) == len(self.tasks)

    def pending_tasks(self):
        return [t for t in self.tasks if t.index not in self.rewards]

    def record(self, space, run, generation, index, reward, info):
        if index in self.rewards:
            raise ValueError("recorded twice")
        self.rewards[index] = (reward, info["worker"])
        if len(self.rewards) < len(self.tasks):
            return None
        return {"space": space, "run": run, "generation": 0, "rewards": [self.rewards[i][0] for i in range(len(self.tasks))]}

    def unrecord_by(self, worker):
        gone = [i for i, (_, w) in self.rewards.items() if w == worker]
        for i in gone:
            del self.rewards[i]
        return [self.tasks[i] for i in gone]

    def episodes_done(self):
        return 0


def result(task, worker, reward=None, status="ok"):
    reward = -float(task.index) if reward is None else reward
    return protocol.Result("job", task.space, task.run, task.generation, task.index, task.attempt, status,
                           reward, "boom" if status != "ok" else "", worker, 0.01)


def request(worker, max_tasks=64):
    return protocol.WorkRequest(worker, max_tasks, 0.0)


def kinds(instructions):
    return [type(i).__name__ for i in instructions]


def drive(core, events):
    """Feed (time, event) pairs; returns the instructions of each event."""
    return [core.handle(event, now) for now, event in events]


def test_a_lease_and_its_results_give_records_journal_tell_and_ack_in_order():
    job = Job()
    core = Core(job, Scheduler(batch_size=3))
    (granted,) = core.handle(LeaseRequested("q1", request("w")), 0.0)
    assert isinstance(granted, ReplyLease) and granted.query == "q1"
    lease = granted.lease
    assert [t.index for t in lease.tasks] == [0, 1, 2] and core.live_workers == set()  # tokens alone say so
    batch = protocol.ResultBatch("w", lease.lease_id, [result(t, "w") for t in lease.tasks], lease.token)
    out = core.handle(ResultsArrived("q2", batch), 0.1)
    assert kinds(out) == ["EpisodeRecorded"] * 3 + ["AppendJournal", "Tell", "GenerationCompleted", "ReplyAck"]
    assert [i.key.index for i in out[:3]] == [0, 1, 2] and [i.reward for i in out[:3]] == [0.0, -1.0, -2.0]
    assert out[3].record is out[4].record is out[5].record and out[3].record["rewards"] == [0.0, -1.0, -2.0]
    assert out[-1] == ReplyAck("q2", protocol.Ack(3, 0, 0), ("accepted",) * 3)
    assert core.done and core.episodes_done == 3 and core.counters["accepted"] == 3
    # the same batch again: duplicates, nothing recorded
    again = core.handle(ResultsArrived("q3", batch), 0.2)
    assert again == [ReplyAck("q3", protocol.Ack(0, 3, 0), ("duplicate",) * 3)]


def test_a_request_without_work_is_held_then_answered_with_work_or_a_wait():
    job = Job()
    core = Core(job, Scheduler(batch_size=3), hold_s=1.0)
    core.handle(LeaseRequested("a", request("w1")), 0.0)  # takes all three tasks
    assert core.handle(LeaseRequested("b", request("w2")), 0.0) == [] and len(core.held) == 1
    assert core.handle(Tick(), 0.5) == []  # still within hold_s
    assert core.handle(Tick(), 1.0) == [ReplyWait("b", protocol.Wait(0.0))] and core.held == []
    # new work wakes a held request at once
    assert core.handle(LeaseRequested("c", request("w2")), 1.1) == []
    extra = protocol.Task("job", "joint", 1, 0, 0, 0, {}, "k", [0.0])
    (reply,) = core.handle(TasksReady((extra,)), 1.2)
    assert isinstance(reply, ReplyLease) and reply.query == "c" and reply.lease.tasks == [extra]


def test_a_gone_worker_releases_its_held_request_and_its_tasks_go_to_another():
    job = Job()
    core = Core(job, Scheduler(batch_size=3, min_delivered=0))
    core.handle(WorkerAppeared("w1"), 0.0)
    core.handle(WorkerAppeared("w2"), 0.0)
    (first,) = core.handle(LeaseRequested("a", request("w1")), 0.0)
    assert core.live_workers == {"w1"}  # w2 has a token but has not asked yet
    core.handle(LeaseRequested("b", request("w1")), 0.0)  # its prefetch request, held
    out = core.handle(WorkerGone("w1"), 0.5)
    assert out == [ReplyWait("b", protocol.Wait(0.0))] and core.live_workers == set()
    assert core.counters["lost_leases"] == 1 and core.counters["isolated"] == 3  # it held several: suspects
    # suspects are evaluated alone, one per lease, once the death settled
    (lease,) = core.handle(LeaseRequested("c", request("w2")), 0.5 + Scheduler.SETTLE_S)
    assert len(lease.lease.tasks) == 1 and lease.lease.tasks[0].key in {t.key for t in first.lease.tasks}


def test_losses_after_a_freeze_of_the_coordinator_charge_nothing():
    job = Job()
    core = Core(job, Scheduler(batch_size=1), poll_s=0.05)
    core.handle(WorkerAppeared("w1"), 0.0)
    core.handle(LeaseRequested("a", request("w1")), 0.0)
    core.handle(Tick(), 0.05)
    core.handle(Tick(), 0.05 + 0.05 + Core.FREEZE_S + 0.1)  # the process did not run for ~2 s
    assert core.counters["freezes"] == 1
    core.handle(WorkerGone("w1"), 2.5)
    assert core.counters["isolated"] == 0 and core.counters["retries"] == 0 and core.counters["requeued_lost"] == 1


def test_malformed_messages_failed_handlers_and_untrusted_workers_get_errors():
    job = Job()
    core = Core(job, Scheduler(batch_size=1))
    assert core.handle(MessageMalformed("q", "lease request", "bad key"), 0.0) == [
        ReplyError("q", "malformed lease request: bad key")]
    assert core.counters["malformed"] == 1
    broken = protocol.ResultBatch("w", 1, [object()], "t")  # no result at all: the handler fails
    assert core.handle(ResultsArrived("r", broken), 0.0) == [ReplyError("r", "internal error")]
    assert core.counters["handler_errors"] == 1
    core.untrusted.add("liar")
    assert core.handle(LeaseRequested("l", request("liar")), 0.0) == [
        ReplyError("l", "this worker is not trusted by the coordinator")]


def test_closing_releases_held_requests_and_tells_later_ones_to_wait():
    job = Job()
    core = Core(job, Scheduler(batch_size=3))
    core.handle(LeaseRequested("a", request("w1")), 0.0)
    core.handle(LeaseRequested("b", request("w2")), 0.0)
    assert core.handle(Closing(), 0.1) == [ReplyWait("b", protocol.Wait(1.0))]
    assert core.handle(LeaseRequested("c", request("w2")), 0.2) == [ReplyWait("c", protocol.Wait(1.0))]


def test_a_notice_when_no_worker_is_there():
    core = Core(Job(), Scheduler(), namespace="lab")
    assert core.handle(Tick(), 0.0) == []
    assert core.handle(Tick(), Core.NOTICE_S) == [Notice("waiting for workers in namespace lab")]
    assert core.handle(Tick(), Core.NOTICE_S + 1.0) == []
    core.handle(WorkerAppeared("w"), Core.NOTICE_S + 2.0)
    core.handle(LeaseRequested("q", request("w")), Core.NOTICE_S + 2.0)  # a worker is one that asks
    assert not [i for i in core.handle(Tick(), 3 * Core.NOTICE_S) if isinstance(i, Notice)]


def test_a_mismatch_asks_for_a_referee_and_the_liar_loses_trust():
    job = Job()
    core = Core(job, Scheduler(batch_size=3), verify=1.0)
    core.handle(WorkerAppeared("liar"), 0.0)
    core.handle(WorkerAppeared("honest"), 0.0)
    (liar,) = core.handle(LeaseRequested("a", request("liar")), 0.0)
    lies = [result(t, "liar", reward=5.0) for t in liar.lease.tasks]
    out = core.handle(ResultsArrived("b", protocol.ResultBatch("liar", liar.lease.lease_id, lies,
                                                               liar.lease.token)), 0.1)
    assert out == [ReplyAck("b", protocol.Ack(3, 0, 0), ("accepted",) * 3)] and core.episodes_done == 0
    (honest,) = core.handle(LeaseRequested("c", request("honest")), 0.2)  # the second opinions
    truths = [result(t, "honest") for t in honest.lease.tasks]
    out = core.handle(ResultsArrived("d", protocol.ResultBatch("honest", honest.lease.lease_id, truths,
                                                               honest.lease.token)), 0.3)
    assert kinds(out) == ["Evaluate"] * 3 + ["ReplyAck"] and core.counters["mismatches"] == 3
    referee = core.handle(Evaluated(result(out[0].task, "coordinator")), 0.4)
    assert kinds(referee) == ["EpisodeRecorded"] and referee[0].reward == -out[0].task.index
    assert core.untrusted == {"liar"}
    assert core.handle(LeaseRequested("e", request("liar")), 0.5) == [
        ReplyError("e", "this worker is not trusted by the coordinator")]
    for instruction in out[1:3]:
        core.handle(Evaluated(result(instruction.task, "coordinator")), 0.6)
    assert core.done and {w for _, w in job.rewards.values()} == {"coordinator"}


def test_a_second_opinion_nobody_else_can_give_is_evaluated_here():
    job = Job(n=3)
    core = Core(job, Scheduler(batch_size=3), verify=1.0)
    core.handle(WorkerAppeared("only"), 0.0)
    (lease,) = core.handle(LeaseRequested("a", request("only")), 0.0)
    batch = protocol.ResultBatch("only", lease.lease.lease_id, [result(t, "only") for t in lease.lease.tasks],
                                 lease.lease.token)
    core.handle(ResultsArrived("b", batch), 0.1)
    out = core.handle(LeaseRequested("c", request("only")), 0.2)
    for step in range(3):  # one second opinion per pass over the held request, each the coordinator's
        (evaluate,) = [i for i in out if isinstance(i, Evaluate)]
        out = core.handle(Evaluated(result(evaluate.task, "coordinator")), 0.3 + step)
        assert kinds(out)[0] == "EpisodeRecorded"
    assert core.done and core.counters["verified"] == 3 and core.counters["mismatches"] == 0


def _fail(core, query, worker, now):
    """``worker`` asks for a lease and answers its task with an error; returns the instructions."""
    core.handle(WorkerAppeared(worker), now)
    (lease,) = [i for i in core.handle(LeaseRequested(query, request(worker)), now) if isinstance(i, ReplyLease)]
    bad = result(lease.lease.tasks[0], worker, reward=0.0, status="error")
    return core.handle(ResultsArrived("r", protocol.ResultBatch(worker, lease.lease.lease_id, [bad],
                                                                lease.lease.token)), now + 0.5)


def test_error_results_count_once_a_second_identity_failed_too_then_fail_with_the_failure_reward():
    job = Job(n=1)
    core = Core(job, Scheduler(batch_size=1, max_attempts=2))
    core.handle(WorkerAppeared("w2"), 0.0)
    (lease,) = core.handle(LeaseRequested("q-w1", request("w1")), 0.0)
    assert core.handle(LeaseRequested("q-w2", request("w2")), 0.0) == []
    assert core.handle(LeaseRequested("again", request("w1")), 0.1) == []
    bad = result(lease.lease.tasks[0], "w1", reward=0.0, status="error")
    out = core.handle(ResultsArrived("r", protocol.ResultBatch("w1", lease.lease.lease_id, [bad],
                                                               lease.lease.token)), 0.5)
    assert core.counters["retries"] == 1 and core.scheduler.charged(job.tasks[0].key) == 0  # one identity
    (again,) = [i for i in out if isinstance(i, ReplyLease)]  # never back to the one that failed
    assert again.query == "q-w2"
    bad = result(again.lease.tasks[0], "w2", reward=0.0, status="error")
    out = core.handle(ResultsArrived("r", protocol.ResultBatch("w2", again.lease.lease_id, [bad],
                                                               again.lease.token)), 0.6)
    # confirmed by a second identity: both count
    assert kinds(out) == ["EpisodeRecorded", "AppendJournal", "Tell", "GenerationCompleted", "ReplyAck"]
    assert out[0].reward == -1e6 and core.counters["retries"] == 1 and core.counters["failed"] == 1


def test_an_error_on_the_only_worker_is_tried_in_the_coordinator():
    for status, recorded in (("ok", -0.0), ("error", -1e6)):
        job = Job(n=1)
        core = Core(job, Scheduler(batch_size=1, max_attempts=2))
        _fail(core, "q0", "only", 0.0)
        (evaluate,) = [i for i in core.handle(LeaseRequested("q1", request("only")), 1.0) if isinstance(i, Evaluate)]
        out = core.handle(Evaluated(result(evaluate.task, "coordinator", status=status)), 1.5)
        assert kinds(out)[0] == "EpisodeRecorded" and out[0].reward == recorded
        assert core.counters["evaluated_here"] == 1 and job.rewards[0][1] == ("coordinator" if status == "ok" else "")


@pytest.mark.parametrize("verify", [-0.1, 1.5])
def test_verify_share_outside_0_1_is_refused(verify):
    with pytest.raises(ValueError, match=r"--verify in \[0, 1\]"):
        Core(Job(), verify=verify)


def test_the_core_keeps_one_set_of_counters():
    core = Core(Job(), Scheduler())
    counters = core.summary_counters()
    assert {"accepted", "retries", "freezes", "isolated", "requeued", "speculated", "refunded"} <= set(counters)
    assert all(v == 0 for v in counters.values())


def test_held_requests_wait_for_the_successors_of_a_completed_generation():
    # served in the same step they would find the queue empty: the successor's tasks come with the next event
    job = Job(n=3)
    job.more = True
    core = Core(job, Scheduler(batch_size=8))
    (lease,) = core.handle(LeaseRequested("a", request("w1")), 0.0)
    assert core.handle(LeaseRequested("b", request("w2")), 0.0) == []
    batch = protocol.ResultBatch("w1", lease.lease.lease_id, [result(t, "w1") for t in lease.lease.tasks],
                                 lease.lease.token)
    out = core.handle(ResultsArrived("r", batch), 0.1)
    assert "Tell" in kinds(out) and not any(isinstance(i, (ReplyLease, ReplyWait)) for i in out)
    successors = tuple(protocol.Task("job", "joint", 0, 1, i, 0, {}, "k", [0.0]) for i in range(3))
    (reply,) = core.handle(TasksReady(successors), 0.1)
    assert isinstance(reply, ReplyLease) and reply.query == "b" and len(reply.lease.tasks) == 3


def test_the_checked_episodes_follow_from_the_jobs_secret_alone():
    keys = [protocol.EpisodeKey("joint", run, gen, i) for run in range(10) for gen in range(50) for i in range(21)]
    a = Core(Job(), Scheduler(), verify=0.1, verify_secret=b"k" * 32)
    b = Core(Job(), Scheduler(), verify=0.1, verify_secret=b"k" * 32)
    other = Core(Job(), Scheduler(), verify=0.1, verify_secret=b"x" * 32)
    chosen = [k for k in keys if a.checked(k)]
    # the same episodes in any order and in any process of the job (a resume reads the secret from the journal)
    assert chosen == [k for k in reversed(keys) if b.checked(k)][::-1]
    assert 0.08 * len(keys) < len(chosen) < 0.12 * len(keys)
    # another secret, other episodes: nothing a worker sees (episode, job id) predicts the choice
    assert len(set(chosen) & {k for k in keys if other.checked(k)}) < 0.2 * len(chosen)
    a.verify = 1.0
    assert all(a.checked(k) for k in keys[:100])


def test_the_journal_keeps_the_verification_secret_and_a_resume_reads_it(tmp_path):
    from coordinator.experiment import ExperimentConfig
    from coordinator.folder import OutputFolder

    cfg = ExperimentConfig(problem="viapoint", spaces=["joint"], runs=1, episodes=21)
    first = OutputFolder(str(tmp_path), "job-1", cfg)
    first.open_journal()
    secret = first.verify_secret
    first.journal.close()
    first.release()
    again = OutputFolder(str(tmp_path), "job-1", cfg, resume=True)
    assert again.verify_secret == secret and len(secret) == 32
    again.release()
    fresh = OutputFolder(str(tmp_path / "other"), "job-1", cfg)
    assert fresh.verify_secret != secret  # drawn per experiment, not derived from anything a worker knows
    fresh.abandon()


def test_a_flood_of_malformed_messages_is_logged_once_per_thousand(caplog):
    core = Core(Job(), Scheduler())
    with caplog.at_level("WARNING", logger="approxik.coordinator"):
        for i in range(2500):
            out = core.handle(MessageMalformed(f"q{i}", "lease request", "bad key"), 0.0)
            assert out == [ReplyError(f"q{i}", "malformed lease request: bad key")]  # every one is answered
    assert core.counters["malformed"] == 2500
    assert len([r for r in caplog.records if "malformed" in r.getMessage()]) == 3


def test_a_made_up_name_in_a_lease_request_is_no_live_worker():
    # with one real worker and --verify, a request under a made-up name must not become the worker that second
    # opinions wait for: the coordinator gives them itself
    job = Job()
    core = Core(job, Scheduler(batch_size=3), verify=1.0, verify_secret=b"s" * 32)
    core.handle(WorkerAppeared("w1"), 0.0)
    (granted,) = [i for i in core.handle(LeaseRequested("q", request("w1")), 0.0) if isinstance(i, ReplyLease)]
    lease = granted.lease
    assert core.handle(LeaseRequested("ghost", request("made-up-name")), 0.1) == []  # held: no work now
    assert core.handle(Tick(), 1.2) == [ReplyWait("ghost", protocol.Wait(0.0))]  # and it never asks again
    assert core.live_workers == {"w1"}
    batch = protocol.ResultBatch("w1", lease.lease_id, [result(t, "w1") for t in lease.tasks], lease.token)
    core.handle(ResultsArrived("r", batch), 1.3)
    out = core.handle(LeaseRequested("q2", request("w1")), 1.4)
    assert any(isinstance(i, Evaluate) for i in out)  # nobody else alive: the coordinator checks them itself
