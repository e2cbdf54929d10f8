"""The coordinator's core as a state machine: lists of events in, lists of instructions out (no Zenoh, no clock)."""
import pytest

import protocol
from coordinator.core import (
    Closing,
    Core,
    Distrusted,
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


# -- identities: what a client can choose (names, tokens, claimed speeds) decides nothing ----------------------------
def _leased(out):
    return [i for i in out if isinstance(i, ReplyLease)]


def _answer(core, lease, identity, now, label=None, reward=None, status="ok"):
    """``identity`` answers ``lease`` (each result under ``label``, default: its own name)."""
    results = [result(t, label or identity, reward=reward, status=status) for t in lease.tasks]
    batch = protocol.ResultBatch(label or identity, lease.lease_id, results, lease.token)
    return core.handle(ResultsArrived("r", batch, identity), now)


def test_a_liar_under_many_names_is_one_identity_checked_by_another_and_distrusted_as_a_whole():
    job = Job(n=3)
    core = Core(job, Scheduler(batch_size=3), verify=1.0)
    core.handle(WorkerAppeared("liar-token"), 0.0)
    core.handle(WorkerAppeared("honest-token"), 0.0)
    (first,) = _leased(core.handle(LeaseRequested("a", protocol.WorkRequest("name-1", 8, 0.0, "liar-token"),
                                                  "liar"), 0.0))
    assert core.handle(LeaseRequested("c", protocol.WorkRequest("h", 8, 0.0, "honest-token"), "honest"), 0.0) == []
    # the liar's results (under another name) and its next request (under a third): the second opinions go to the
    # other identity, never back to the liar, whatever name it asks under
    (second,) = _leased(_answer(core, first.lease, "liar", 0.1, label="label-x", reward=5.0))
    assert second.query == "c"
    assert core.handle(LeaseRequested("b", protocol.WorkRequest("name-2", 8, 0.0, "liar-token"), "liar"),
                       0.2) == []
    out = _answer(core, second.lease, "honest", 0.4)
    assert kinds(out).count("Evaluate") == 3
    for instruction in [i for i in out if isinstance(i, Evaluate)]:
        core.handle(Evaluated(result(instruction.task, "coordinator")), 0.5)
    assert core.untrusted == {"liar"} and core.done
    assert {w for _, w in job.rewards.values()} == {"coordinator"} and all(r == -i for i, (r, _) in
                                                                          job.rewards.items())
    # distrust covers the identity, not a name: any name it asks under is refused
    assert core.handle(LeaseRequested("d", protocol.WorkRequest("brand-new-name", 8, 0.0), "liar"), 0.6) == [
        ReplyError("d", "this worker is not trusted by the coordinator")]


def test_a_result_under_another_identity_is_rejected_even_with_the_lease_token():
    job = Job(n=1)
    core = Core(job, Scheduler(batch_size=1))
    (lease,) = _leased(core.handle(LeaseRequested("a", request("w1"), "w1"), 0.0))
    out = _answer(core, lease.lease, "thief", 0.1, label="w1")  # the token leaked; the sender is not w1
    assert out[-1].ack == protocol.Ack(0, 0, 1) and not job.rewards
    assert kinds(_answer(core, lease.lease, "w1", 0.2))[0] == "EpisodeRecorded"


def test_token_churn_and_error_floods_of_one_identity_fail_no_episode():
    # --max-attempts 1: a single identity that reports errors and drops its token on every lease
    job = Job(n=3)
    core = Core(job, Scheduler(batch_size=1, max_attempts=1, min_delivered=0))
    core.handle(WorkerAppeared("w-token"), 0.0)
    now = 0.0
    evaluations = []
    for step in range(30):
        now += Scheduler.SETTLE_S + Scheduler.DEATH_WINDOW_S + 1.0
        core.handle(WorkerAppeared(f"churn-{step}"), now)
        out = core.handle(LeaseRequested(f"q{step}", protocol.WorkRequest("evil", 8, 0.0, f"churn-{step}"),
                                         "attacker"), now)
        evaluations += [i.task for i in out if isinstance(i, Evaluate)]
        for granted in _leased(out):
            if step % 2:
                out = _answer(core, granted.lease, "attacker", now + 0.1, status="error")
            else:
                out = core.handle(WorkerGone(f"churn-{step}"), now + 0.1)  # dies holding the lease
            evaluations += [i.task for i in out if isinstance(i, Evaluate)]
    assert core.counters["failed"] == 0 and core.scheduler.charged(job.tasks[0].key) == 0
    # what failed on the attacker alone, the coordinator tried itself (nobody else was there): it counts
    for task in evaluations:
        core.handle(Evaluated(result(task, "coordinator")), now + 1.0)
    # an honest identity does the rest; nothing was charged
    while not core.done:
        now += 1.0
        out = core.handle(LeaseRequested("h", protocol.WorkRequest("w", 8, 0.0, "w-token"), "honest"), now)
        out += core.handle(Tick(), now + 0.5)  # (a held request is served by a later event)
        for granted in _leased(out):
            _answer(core, granted.lease, "honest", now + 0.6)
    assert core.counters["failed"] == 0 and all(r == -i for i, (r, _) in job.rewards.items())
    assert core.counters["evaluated_here"] >= 1


def test_a_token_no_request_named_is_no_worker_and_stalls_no_second_opinion():
    job = Job(n=3)
    core = Core(job, Scheduler(batch_size=3), verify=1.0)
    for i in range(50):  # ghosts: tokens that never ask for work
        core.handle(WorkerAppeared(f"ghost-{i}"), 0.0)
    core.handle(WorkerAppeared("w1"), 0.0)
    (lease,) = _leased(core.handle(LeaseRequested("q", request("w1")), 0.0))
    assert core.live_workers == {"w1"}
    _answer(core, lease.lease, "w1", 0.1)
    out = core.handle(LeaseRequested("q2", request("w1")), 0.2)
    assert any(isinstance(i, Evaluate) for i in out)  # nobody else: the coordinator checks them itself
    core.handle(WorkerGone("ghost-3"), 0.3)  # a ghost's disappearance re-queues nothing
    assert core.counters["lost_leases"] == 0


def test_a_hoarder_claiming_any_speed_gets_small_leases_until_its_answers_are_measured():
    job = Job(n=200)
    core = Core(job, Scheduler(lease_timeout=10.0))
    core.handle(WorkerAppeared("hoarder"), 0.0)
    held = []
    for i in range(10):
        held += _leased(core.handle(LeaseRequested(f"h{i}", protocol.WorkRequest("hoarder", 4096, 1e-9)), 0.1 * i))
    assert len(held) == Scheduler.MAX_LEASES_PER_WORKER
    assert max(len(g.lease.tasks) for g in held) <= Scheduler.UNMEASURED_TASKS
    assert core.scheduler.queued >= 200 - Scheduler.MAX_LEASES_PER_WORKER * Scheduler.UNMEASURED_TASKS
    # a worker that answers at 1 s per task gets no more than 4x that speed allows, whatever it claims
    core.handle(WorkerAppeared("w"), 1.0)
    (first,) = _leased(core.handle(LeaseRequested("w0", protocol.WorkRequest("w", 4096, 0.1)), 1.0))
    _answer(core, first.lease, "w", 1.0 + 1.0 * len(first.lease.tasks))
    assert core.scheduler.measured_speed("w") == pytest.approx(1.0)
    (second,) = _leased(core.handle(LeaseRequested("w1", protocol.WorkRequest("w", 4096, 1e-9)), 9.0))
    assert len(second.lease.tasks) == 1  # 0.3 s of work at 0.25 s per task
    now = 9.0
    # an answer within a second says nothing against a claim (the messages may take that long): the claim counts
    core.handle(WorkerAppeared("fast"), now)
    (quick,) = _leased(core.handle(LeaseRequested("f0", protocol.WorkRequest("fast", 4096, 1e-3)), now))
    _answer(core, quick.lease, "fast", now + 0.5)
    assert core.scheduler.measured_speed("fast") == 0.0


def test_only_the_holder_can_hand_a_task_back_and_that_charges_nothing():
    job = Job(n=2)
    core = Core(job, Scheduler(batch_size=2, max_attempts=1))
    (lease,) = _leased(core.handle(LeaseRequested("a", request("w1")), 0.0))
    assert _answer(core, lease.lease, "other", 0.1, status="released")[-1].ack.rejected == 2
    _answer(core, lease.lease, "w1", 0.2, status="released")
    assert core.counters["released"] == 2 and core.scheduler.queued == 2 and core.counters["retries"] == 0
    (again,) = _leased(core.handle(LeaseRequested("b", request("w1")), 0.3))  # back in the queue, for anyone
    assert len(again.lease.tasks) == 2


def test_a_liar_replaying_the_old_verification_draws_is_caught_and_keeps_no_lie():
    # the choice of checked episodes once followed random.Random(job.id), which a worker can replay; now it is a
    # keyed hash under a secret the worker never sees, so lying where the replay says "unchecked" is caught
    import random

    job = Job(n=100)
    core = Core(job, Scheduler(batch_size=10), verify=0.1, verify_secret=b"k" * 32)
    replay = random.Random(job.id)
    predicted_checked = {t.key for t in job.tasks if replay.random() < 0.1}
    for chunk in ("liar", "honest"):
        core.handle(WorkerAppeared(chunk), 0.0)
    lies = 0
    pending = []  # instructions not carried out yet

    def carry_out(out, now):
        nonlocal lies
        for instruction in out:
            if isinstance(instruction, ReplyLease):
                who, lease = instruction.query.split("@")[0], instruction.lease
                lie = who == "liar"
                results = [result(t, who, reward=99.0 if lie and t.key not in predicted_checked else None)
                           for t in lease.tasks]
                lies += sum(r.reward == 99.0 for r in results)
                pending.append(ResultsArrived("r", protocol.ResultBatch(who, lease.lease_id, results, lease.token)))
            elif isinstance(instruction, Evaluate):  # the referee, or a second opinion only we can give
                pending.append(Evaluated(result(instruction.task, "coordinator")))

    now = 0.0
    while not core.done and now < 100.0:
        now += 0.1
        for who in ("liar", "honest"):
            carry_out(core.handle(LeaseRequested(f"{who}@{now}", request(who)), now), now)
        while pending:
            carry_out(core.handle(pending.pop(0), now), now)
    assert core.done and lies > 0 and core.untrusted == {"liar"} and core.counters["mismatches"] >= 1
    assert all(r == -i for i, (r, _) in job.rewards.items())  # every lie of the generation was evaluated again


def test_an_identity_distrusted_elsewhere_loses_its_results_and_leases_here():
    # another serve process of the same coordinator caught it: this core drops what it delivered, takes back its
    # leases and refuses it from then on
    job = Job(n=4)
    core = Core(job, Scheduler(batch_size=2))
    (first,) = _leased(core.handle(LeaseRequested("a", request("liar"), "liar"), 0.0))
    _answer(core, first.lease, "liar", 0.1)
    assert core.episodes_done == 2 and len(job.rewards) == 2
    (held,) = _leased(core.handle(LeaseRequested("b", request("liar"), "liar"), 0.2))
    core.handle(Distrusted("liar"), 0.3)
    assert core.untrusted == {"liar"} and core.episodes_done == 0 and not job.rewards  # evaluated again
    assert core.counters["lost_leases"] == 1 and "liar" not in core.scheduler.workers_with_leases()
    assert _answer(core, held.lease, "liar", 0.4)[-1].ack.accepted == 0  # its later results count for nothing
    assert core.handle(LeaseRequested("c", request("liar"), "liar"), 0.5) == [
        ReplyError("c", "this worker is not trusted by the coordinator")]
    (again,) = _leased(core.handle(LeaseRequested("d", request("honest"), "honest"), 0.6))
    assert len(again.lease.tasks) == 2


def _messy_run(whole_leases, seed):
    """A small real experiment served to three workers that answer in pieces, late, twice, with errors and forged
    tokens: every instruction (lease ids and tokens numbered by first appearance: they are random), the outcome,
    and how many result batches the one-step path took (none unless ``whole_leases``)."""
    import random

    import numpy as np

    from coordinator.engine import Engine
    from coordinator.experiment import ExperimentConfig, ExperimentJob

    rng = random.Random(seed)
    job = ExperimentJob(ExperimentConfig(problem="viapoint", spaces=["joint"], runs=2, episodes=84))
    engine = Engine(job, Scheduler(lease_timeout=3.0))
    taken = []  # batches the one-step path took
    one_step = engine.core._whole_lease

    def whole_lease(batch, who, now):
        statuses = one_step(batch, who, now) if whole_leases else None
        taken.append(statuses is not None)
        return statuses

    engine.core._whole_lease = whole_lease
    names = {}

    def n(x):
        return names.setdefault(x, len(names))

    def seen(instructions):
        out = []
        for i in instructions:
            if type(i) is ReplyLease:
                out.append(("lease", i.query, n(i.lease.lease_id), n(i.lease.token), i.lease.deadline_s,
                            [(t.key, t.attempt) for t in i.lease.tasks]))
            elif type(i) is ReplyAck:
                out.append(("ack", i.query, i.ack, tuple(i.statuses)))
            elif hasattr(i, "record"):
                out.append((type(i).__name__, timeless(i.record)))
            else:
                out.append(repr(i))
        return out

    def timeless(record):  # the coordinator's own evaluations take the time they take
        return {**record, "info": [{k: v for k, v in info.items() if k != "eval_seconds"} for info in record["info"]]}

    log, held, now, step = [], [], 0.0, 0
    workers = ["a", "b", "c"]
    while not engine.done and step < 3000:
        step += 1
        now += rng.choice([0.01, 0.05, 0.3, 1.0])
        who = rng.choice(workers)
        if held and rng.random() < 0.6:  # answer some tasks of a lease, sometimes a forged token or an error
            worker, lease = held.pop(rng.randrange(len(held)))
            tasks = list(lease.tasks)
            if len(tasks) > 1 and rng.random() < 0.3:
                cut = rng.randrange(1, len(tasks))
                held.append((worker, protocol.Lease(lease.lease_id, lease.deadline_s, tasks[cut:], lease.token)))
                tasks = tasks[:cut]
            results = [protocol.Result(job.id, t.space, t.run, t.generation, t.index, t.attempt,
                                       "error" if rng.random() < 0.03 else "ok",
                                       -float(np.dot(t.weights, t.weights)), "", worker, 0.001) for t in tasks]
            token = lease.token if rng.random() > 0.05 else protocol.new_token()
            sender = worker if rng.random() > 0.05 else who
            batch = protocol.ResultBatch(sender, lease.lease_id, results, token)
            out = engine.handle(ResultsArrived(f"r{step}", batch, sender), now)
            if rng.random() < 0.1:  # delivered twice
                out += engine.handle(ResultsArrived(f"d{step}", batch, sender), now)
        else:
            out = engine.handle(LeaseRequested(f"q{step}", protocol.WorkRequest(who, rng.choice([1, 5, 64]), 0.01),
                                               who), now)
            held += [(who, i.lease) for i in out if type(i) is ReplyLease and rng.random() > 0.05]  # some lost
        log.append(seen(out))
    summary = (engine.done, engine.core.summary_counters(), [timeless(r) for r in job.generation_records])
    job.close()
    return log, summary, sum(taken)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_whole_leases_taken_in_one_step_change_nothing(seed):
    # the scheduler's one-step path for a lease's ok results gives every instruction, count and record the
    # one-by-one path gives, through losses, copies, duplicates, errors and forged tokens
    one_by_one, whole = _messy_run(False, seed), _messy_run(True, seed)
    assert whole[1][0], "the experiment completes"
    assert whole[2] > 10 and one_by_one[2] == 0  # many batches took the one-step path (82-92 of 123-143 acks), the other run none
    assert len(whole[0]) == len(one_by_one[0])
    for k, (a, b) in enumerate(zip(one_by_one[0], whole[0])):
        assert a == b, f"step {k}"
    assert whole[1] == one_by_one[1]
