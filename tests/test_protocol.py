import json
import os

import msgpack
import numpy as np
import pytest

import approxik
import protocol
from protocol import (
    Ack,
    EpisodeKey,
    InvalidTask,
    Keys,
    Lease,
    MalformedMessage,
    Result,
    ResultBatch,
    Status,
    Task,
    VersionMismatch,
    Wait,
    WorkRequest,
    decode,
    encode,
)

SPEC = approxik.make_problem("viapoint", "joint").spec
TOKEN = protocol.new_token()


def _task(n=350, **kw):
    fields = dict(experiment="e1", space="joint", run=3, generation=7, index=5, attempt=1, spec=SPEC, spec_key="k1",
                  weights=np.arange(n, dtype=float) * 0.5)
    fields.update(kw)
    return Task(**fields)


def _result(**kw):
    fields = dict(experiment="e1", space="joint", run=3, generation=7, index=5, attempt=1, status="ok",
                  reward=-12.5, error="", worker="w0", eval_seconds=0.001)
    fields.update(kw)
    return Result(**fields)


def test_round_trips():
    t = _task()
    back = decode(encode(t))
    assert back.key == t.key and back.spec == SPEC and back.attempt == 1
    np.testing.assert_array_equal(back.weights, t.weights)
    lease = Lease(9, 30.0, [_task(index=i) for i in range(3)], TOKEN)
    data = encode(lease)
    assert data.count(b"penalty_via_point") == 1  # the spec travels once per lease
    back = decode(data)
    assert [x.index for x in back.tasks] == [0, 1, 2] and back.tasks[2].spec == SPEC and back.token == TOKEN
    for msg in (Wait(0.5), WorkRequest("w0", 8, 0.01), _result(), Ack(3, 1, 2),
                ResultBatch("w0", 9, [_result(), _result(index=6, status="error", reward=0.0, error="boom")], TOKEN)):
        assert decode(encode(msg)) == msg


def test_tasks_ask_for_trajectories_only_when_set():
    assert "trajectory" not in msgpack.unpackb(encode(_task()), raw=False)  # off: as before on the wire
    assert decode(encode(_task())).trajectory is False
    assert decode(encode(_task(trajectory=True))).trajectory is True
    lease = decode(encode(Lease(1, 30.0, [_task(trajectory=True), _task(index=6)], TOKEN)))
    assert [t.trajectory for t in lease.tasks] == [True, False]
    raw = msgpack.unpackb(encode(_task()), raw=False)
    raw["trajectory"] = 1
    with pytest.raises(MalformedMessage, match="'trajectory' must be bool"):
        decode(msgpack.packb(raw, use_bin_type=True))


def test_result_trajectories_round_trip_and_are_bounded():
    joints = np.linspace(0, 1, 101 * 7).reshape(101, 7)
    r = _result(trajectory={"joints": joints, "positions": joints[:, :3].copy()})
    back = decode(encode(r))
    assert set(back.trajectory) == {"joints", "positions"}
    np.testing.assert_array_equal(back.trajectory["joints"], joints)  # float64, bit for bit
    assert back.trajectory["positions"].shape == (101, 3) and decode(encode(_result())).trajectory == {}
    good = msgpack.unpackb(encode(r), raw=False)
    for bad, match in [({"joints": {"shape": [101, 7], "data": b"\0" * 8}}, "expected 707 float64 values"),
                       ({"joints": {"shape": [-1], "data": b""}}, "shape must be"),
                       ({"joints": {"shape": [1 << 11, 1 << 10], "data": b""}}, "more than"),
                       ({"joints": [1, 2]}, "expected a map"),
                       ({f"a{i}": {"shape": [0], "data": b""} for i in range(17)}, "at most 16 arrays")]:
        data = dict(good, trajectory=bad)
        with pytest.raises(MalformedMessage, match=match):
            decode(msgpack.packb(data, use_bin_type=True))


def test_weights_travel_as_raw_little_endian_float64():
    t = _task()
    raw = msgpack.unpackb(encode(t), raw=False)
    assert raw["n_weights"] == 350 and len(raw["weights"]) == 350 * 8
    np.testing.assert_array_equal(np.frombuffer(raw["weights"], "<f8"), t.weights)
    assert raw["v"] == protocol.PROTOCOL_VERSION


def _tamper(message, **changes):
    d = msgpack.unpackb(encode(message), raw=False)
    for k, v in changes.items():
        if v is KeyError:
            del d[k]
        else:
            d[k] = v
    return msgpack.packb(d, use_bin_type=True)


def test_strict_validation():
    t = _task()
    with pytest.raises(MalformedMessage, match="Not a msgpack"):
        decode(b"\xc1garbage")
    with pytest.raises(MalformedMessage, match="map"):
        decode(msgpack.packb([1, 2, 3]))
    with pytest.raises(VersionMismatch, match="version 99"):
        decode(_tamper(t, v=99))
    for old in (2, 3, 4):  # the per-task maps of version 2; version 3 without seals; version 4 with one lease key
        with pytest.raises(VersionMismatch, match=f"Protocol version {old}, expected 5"):
            decode(_tamper(Lease(1, 5.0, [t], TOKEN), v=old))
    with pytest.raises(MalformedMessage, match="missing field 'run'"):
        decode(_tamper(t, run=KeyError))
    with pytest.raises(MalformedMessage, match="'run' must be int, got str"):
        decode(_tamper(t, run="3"))
    with pytest.raises(MalformedMessage, match="'generation' must be int, got bool"):
        decode(_tamper(t, generation=True))
    with pytest.raises(MalformedMessage, match=r"in \[0, 2147483647\]"):
        decode(_tamper(t, index=-1))
    with pytest.raises(MalformedMessage, match=r"in \[0, 2147483647\]"):
        decode(_tamper(t, attempt=2**31))
    with pytest.raises(MalformedMessage, match="2800 bytes"):
        decode(_tamper(t, weights=b"\x00" * 16))
    with pytest.raises(MalformedMessage, match="Unknown message kind"):
        decode(_tamper(t, kind="teleport"))
    with pytest.raises(InvalidTask, match="does not match the problem"):
        decode(encode(_task(n=300)))
    bad = _task()
    bad.weights[4] = np.nan
    with pytest.raises(InvalidTask, match="Non-finite"):
        decode(encode(bad))
    with pytest.raises(InvalidTask, match="Unknown problem"):
        decode(encode(_task(spec=dict(SPEC, problem="juggling"))))
    with pytest.raises(InvalidTask, match="does not match its spec's space"):
        decode(encode(_task(space="cartesian-exact")))
    with pytest.raises(MalformedMessage, match="must be finite"):
        decode(encode(_result(reward=float("nan"))))
    with pytest.raises(MalformedMessage, match="status"):
        decode(encode(_result(status="maybe")))
    with pytest.raises(MalformedMessage, match="Expected a Lease"):
        decode(encode(Wait(1.0)), expect=Lease)


def test_lease_with_an_invalid_task_keeps_the_valid_ones():
    lease = Lease(4, 10.0, [_task(index=0), _task(index=1, n=349), _task(index=2)], TOKEN)
    with pytest.raises(ProtocolErrorAlias):
        decode(encode(lease))
    message, errors = protocol.decode_lease_tolerant(encode(lease))
    assert [t.index for t in message.tasks] == [0, 2]
    exc, = errors
    assert isinstance(exc, InvalidTask) and exc.key == EpisodeKey("joint", 3, 7, 1)
    assert (exc.experiment, exc.attempt) == ("e1", 1)


def test_a_malformed_task_in_a_lease_keeps_what_identifies_it():
    tasks = [_task(index=0), _task(index=1), _task(index=2, spec_key="k2")]  # two blocks: two spec keys
    lease = msgpack.unpackb(encode(Lease(4, 10.0, tasks, TOKEN)), raw=False)
    assert [b["n_tasks"] for b in lease["tasks"]] == [2, 1]
    lease["tasks"][0]["weights"] = b"\x00" * 8  # readable identities, unreadable weights
    lease["tasks"][1]["run"] = "three"  # the episodes are not identifiable
    message, errors = protocol.decode_lease_tolerant(msgpack.packb(lease, use_bin_type=True))
    assert message.tasks == [] and all(isinstance(e, InvalidTask) for e in errors)
    assert "block 0: field 'weights'" in str(errors[0]) and errors[0].key == EpisodeKey("joint", 3, 7, 0)
    assert errors[1].key == EpisodeKey("joint", 3, 7, 1) and errors[1].attempt == 1
    assert errors[2].key is None and errors[2].experiment == "e1"


def test_a_lease_is_columns():
    lease = Lease(4, 10.0, [_task(index=i, trajectory=i == 1) for i in range(3)], TOKEN)
    (block,) = msgpack.unpackb(encode(lease), raw=False)["tasks"]
    assert (block["n_tasks"], block["n_weights"], block["space"]) == (3, 350, "joint")
    assert np.frombuffer(block["index"], "<i4").tolist() == [0, 1, 2]
    assert np.frombuffer(block["trajectory"], "u1").tolist() == [0, 1, 0]
    np.testing.assert_array_equal(np.frombuffer(block["weights"], "<f8").reshape(3, 350),
                                  np.stack([t.weights for t in lease.tasks]))
    rows = msgpack.unpackb(encode(ResultBatch("w0", 4, [_result(index=i, reward=-i) for i in range(3)]
                                              + [_result(status="error", error="boom", reward=0.0)], TOKEN)),
                           raw=False)["results"]
    assert np.frombuffer(rows["reward"], "<f8").tolist() == [0.0, -1.0, -2.0, 0.0]
    assert np.frombuffer(rows["status"], "u1").tolist() == [0, 0, 0, 1] and rows["errors"] == ["boom"]
    assert np.frombuffer(rows["error_rows"], "<i4").tolist() == [3]
    assert rows["workers"] == ["w0"] and rows["spaces"] == ["joint"]


def test_columns_are_checked_whole():
    good = msgpack.unpackb(encode(ResultBatch("w0", 4, [_result(index=i) for i in range(3)], TOKEN)), raw=False)
    for field, value, match in [("reward", np.array([0.0, np.inf, 1.0]).tobytes(), "'reward' must be finite"),
                                ("reward", b"\x00" * 8, "must hold 3 values"),
                                ("eval_seconds", np.array([0.0, -1.0, 1.0]).tobytes(), "eval_seconds"),
                                ("status", bytes([0, 4, 0]), r"'status' must be in \[0, 3\]"),
                                ("run", np.array([0, -1, 0], "<i4").tobytes(), "'run' must be in"),
                                ("space", np.array([0, 1, 0], "<i4").tobytes(), "'space' must be in"),
                                ("n", 5000, "'n' must be in"),
                                ("errors", ["x"], "'error_rows'"),
                                ("workers", ["w"] * 4, "more than 3 entries")]:
        rows = dict(good["results"], **{field: value})
        with pytest.raises(MalformedMessage, match=match):
            decode(msgpack.packb(dict(good, results=rows), use_bin_type=True))


def test_one_episode_key_type():
    t, r = _task(), _result()
    assert type(t.key) is EpisodeKey and t.key == r.key == ("joint", 3, 7, 5)
    assert t.key._asdict() == dict(space="joint", run=3, generation=7, index=5)
    assert {t.key: 1}[("joint", 3, 7, 5)] == 1  # hashes like the plain tuple


def test_status_and_kind_are_enums_that_travel_as_strings():
    back = decode(encode(_result(status=protocol.STATUS_ERROR, reward=0.0, error="boom")))
    assert back.status is Status.ERROR and back.status == "error" and protocol.STATUS_OK is Status.OK
    assert msgpack.unpackb(encode(_result(status=Status.OK)), raw=False)["status"] == "ok"
    assert msgpack.unpackb(encode(Wait(1.0)), raw=False)["kind"] == protocol.Kind.WAIT == "wait"
    with pytest.raises(MalformedMessage,
                       match="field 'status' must be 'ok' or 'error' or 'unsupported' or 'released', got 'maybe'"):
        decode(encode(_result(status="maybe")))


def test_a_flag_travels_only_when_set():
    from protocol.messages import Flag

    out = {}
    Flag().put(out, "record", False)
    assert out == {}
    Flag().put(out, "record", True)
    assert out == {"record": True} and Flag().take(out, "record", "task message") is True
    assert Flag().take({}, "record", "task message") is False
    with pytest.raises(MalformedMessage, match="field 'record' must be bool, got int"):
        Flag().take({"record": 1}, "record", "task message")


# --- the wire format, pinned -----------------------------------------------------------------------------------------
with open(os.path.join(os.path.dirname(__file__), "fixtures", "protocol_golden.json")) as _f:
    GOLDEN = json.load(_f)

_CLASSES = {"task": Task, "lease": Lease, "wait": Wait, "request": WorkRequest, "result": Result,
            "results": ResultBatch, "ack": Ack, "sealed": protocol.Sealed}


def _build(kind, example):
    """The message of a fixture example (JSON fields; weights as lists, nested tasks and results as maps)."""
    if kind == "task":
        return Task(**dict(example, weights=np.array(example["weights"], dtype=np.float64)))
    if kind == "lease":
        return Lease(**dict(example, tasks=[_build("task", t) for t in example["tasks"]]))
    if kind == "results":
        return ResultBatch(**dict(example, results=[_build("result", r) for r in example["results"]]))
    if kind == "sealed":  # its bytes fields as hex
        return protocol.Sealed(**{k: bytes.fromhex(v) if k in ("nonce", "body", "mac") else v
                                  for k, v in example.items()})
    return _CLASSES[kind](**example)


def _plain(message):
    """A message as JSON-like fields, for comparing with a fixture example."""
    out = {}
    for name, value in vars(message).items():
        if name.startswith("_"):  # a cache (the episode key), not a field
            continue
        if isinstance(value, np.ndarray):
            value = value.tolist()
        elif isinstance(value, list):
            value = [_plain(v) for v in value]
        elif isinstance(value, Status):
            value = value.value
        elif isinstance(value, bytes):
            value = value.hex()
        out[name] = value
    return out


def test_golden_bytes_pin_the_wire_format():
    assert GOLDEN["protocol_version"] == protocol.PROTOCOL_VERSION
    assert set(GOLDEN["messages"]) == set(_CLASSES) == {k.value for k in protocol.Kind}
    for kind, entry in GOLDEN["messages"].items():
        data = bytes.fromhex(entry["hex"])
        assert encode(_build(kind, entry["example"])) == data, kind
        back = decode(data)
        assert type(back) is _CLASSES[kind] and _plain(back) == entry["example"], kind


ProtocolErrorAlias = protocol.ProtocolError


def test_keys():
    k = Keys("exp-1")
    assert k.lease("z1") == "approxik/exp-1/lease/z1" and k.results("z1") == "approxik/exp-1/results/z1"
    assert k.coordinator_alive("z1") == "approxik/exp-1/alive/coordinator/z1/z1"
    assert Keys.coordinator_of(k.coordinator_alive("z2", "g")) == ("g", "z2")
    assert k.worker_alive("w_0") == "approxik/exp-1/alive/worker/w_0"
    assert Keys.worker_of(k.worker_alive("w_0")) == "w_0"
    for bad in ("a/b", "", "x*", "$"):
        with pytest.raises(ValueError, match="namespace"):
            Keys(bad)


# --- hostile input ---------------------------------------------------------------------------------------------------
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from protocol.messages import MAX_MESSAGE_BYTES, ProtocolError  # noqa: E402


def test_hostile_messages_raise_protocol_errors_only():
    nested = b"\x81\xa1v\x02" + b"\x91" * 1000 + b"\xc0"  # a list nested 1000 deep inside a message
    with pytest.raises(MalformedMessage, match="nested deeper"):
        decode(msgpack.packb({"v": 2, "kind": "request", "worker": [[[[[[[[[[[[[[[[[[[1]]]]]]]]]]]]]]]]]]]}))
    with pytest.raises(ProtocolError):
        decode(nested)
    with pytest.raises(MalformedMessage, match="larger than the limit"):
        decode(b"\x00" * (MAX_MESSAGE_BYTES + 1))
    lease = msgpack.unpackb(encode(Lease(1, 5.0, [_task()], TOKEN)), raw=False)
    lease["tasks"][0]["spec_key"] = [1, 2]  # unhashable
    with pytest.raises(MalformedMessage, match="'spec_key' must be str, got list"):
        decode(msgpack.packb(lease, use_bin_type=True))
    lease["tasks"][0]["spec_key"] = "k9"
    with pytest.raises(MalformedMessage, match="block 0: refers to an unknown spec"):
        decode(msgpack.packb(lease, use_bin_type=True))
    for value in (float("inf"), float("nan"), -1.0, 1e9):
        with pytest.raises(MalformedMessage, match="seconds_per_task"):
            decode(_tamper(WorkRequest("w", 4, 0.1), seconds_per_task=value))
    assert decode(_tamper(WorkRequest("w", 4, 0.1), seconds_per_task=5e-324)).seconds_per_task == 5e-324
    with pytest.raises(MalformedMessage, match="max_tasks"):
        decode(_tamper(WorkRequest("w", 4, 0.1), max_tasks=10**9))
    with pytest.raises(MalformedMessage, match="token"):
        decode(_tamper(ResultBatch("w", 1, [], TOKEN), token="x" * 32))
    with pytest.raises(MalformedMessage, match="deadline_s"):
        decode(_tamper(Lease(1, 5.0, [_task()], TOKEN), deadline_s=float("inf")))
    with pytest.raises(MalformedMessage, match="longer than"):
        decode(_tamper(_result(), error="x" * 100000))


def _valid_messages():
    return [encode(m) for m in (_task(), Lease(3, 2.0, [_task(index=i) for i in range(2)], TOKEN), Wait(0.5),
                                WorkRequest("w0", 8, 0.01), _result(), Ack(1, 2, 3),
                                ResultBatch("w0", 9, [_result()], TOKEN))]


_leaf = st.one_of(st.none(), st.booleans(), st.integers(-2**64, 2**64), st.floats(allow_nan=True),
                  st.text(max_size=8), st.binary(max_size=16))
_values = st.recursive(_leaf, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                      st.dictionaries(st.text(max_size=6), inner, max_size=4)),
                       max_leaves=20)
_FIELDS = sorted({k for m in _valid_messages() for k in msgpack.unpackb(m, raw=False)})


#: Examples per fuzz test of the slow tier; a longer run:
#: APPROXIK_FUZZ_EXAMPLES=200000 pytest tests/test_protocol.py -k fuzz
FUZZ_EXAMPLES = int(os.environ.get("APPROXIK_FUZZ_EXAMPLES", "5000"))
#: Examples per fuzz test of the unit tier (a smoke test of the same properties, about a second each).
QUICK_FUZZ_EXAMPLES = 400
_VALID = _valid_messages()


def _mutate(base, field, value, cut, noise, mode):
    """A message derived from a valid one: a field replaced, truncated, bytes flipped, or random bytes."""
    data = _VALID[base]
    if mode == 0:  # a field replaced by an arbitrary value
        d = msgpack.unpackb(data, raw=False)
        d[field] = value
        try:
            data = msgpack.packb(d, use_bin_type=True)
        except (OverflowError, ValueError):
            return None
    elif mode == 1:  # truncated
        data = data[:cut]
    elif mode == 2:  # bytes flipped
        b = bytearray(data)
        for i, x in enumerate(noise[:8]):
            b[(cut + 7 * i) % len(b)] ^= x
        data = bytes(b)
    else:  # random bytes
        data = noise
    return data


_mutations = dict(base=st.sampled_from(range(7)), field=st.sampled_from(_FIELDS), value=_values,
                  cut=st.integers(0, 4000), noise=st.binary(max_size=64), mode=st.integers(0, 3))


def _fuzz(examples):
    """The decorators of a fuzz test with this many examples."""
    return lambda fn: settings(max_examples=examples, deadline=None,
                               suppress_health_check=list(HealthCheck))(given(**_mutations)(fn))


def _decoders_raise_only_protocol_errors(base, field, value, cut, noise, mode):
    data = _mutate(base, field, value, cut, noise, mode)
    if data is None:
        return
    for fn in (decode, protocol.decode_lease_tolerant):
        try:
            fn(data)
        except ProtocolError:
            pass


test_fuzz_decoders_quick = _fuzz(QUICK_FUZZ_EXAMPLES)(_decoders_raise_only_protocol_errors)
test_fuzz_decoders_raise_only_protocol_errors = pytest.mark.slow(_fuzz(FUZZ_EXAMPLES)(
    _decoders_raise_only_protocol_errors))


class _full_checks_only:
    """Within this context every field is decoded by its full check (the fast paths are off)."""

    def __enter__(self):
        from protocol.messages import _CLASSES

        self.saved = {cls: cls._wire_plan for cls in _CLASSES.values()}
        for cls, plan in self.saved.items():
            cls._wire_plan = tuple((name, kind, None, form) for name, kind, _, form in plan)

    def __exit__(self, *exc):
        for cls, plan in self.saved.items():
            cls._wire_plan = plan


def _outcome(fn, data):
    """What a decoder makes of ``data``, comparable: the re-encoded message (and the invalid tasks' texts), or the
    error's type and text."""
    try:
        out = fn(data)
    except ProtocolError as exc:
        return type(exc).__name__, str(exc)
    if isinstance(out, tuple):  # decode_lease_tolerant
        return encode(out[0]), [(type(e).__name__, str(e), e.key) for e in out[1]]
    return encode(out)


def _fast_paths_decide_like_the_full_checks(base, field, value, cut, noise, mode):
    data = _mutate(base, field, value, cut, noise, mode)
    if data is None:
        return
    for fn in (decode, protocol.decode_lease_tolerant):
        fast = _outcome(fn, data)
        with _full_checks_only():
            full = _outcome(fn, data)
        assert fast == full


test_fuzz_fast_paths_quick = _fuzz(QUICK_FUZZ_EXAMPLES)(_fast_paths_decide_like_the_full_checks)
test_fuzz_fast_paths_decide_like_the_full_checks = pytest.mark.slow(_fuzz(FUZZ_EXAMPLES)(
    _fast_paths_decide_like_the_full_checks))


def test_every_field_with_tricky_values_decodes_alike_with_and_without_the_fast_paths():
    tricky = [True, False, None, 0, -1, 1, 2**31, 2**63, -2**63, 1.5, -0.0, float("inf"), float("nan"), "", "0" * 32,
              "ok", "x" * 5000, b"", b"\x00" * 16, [], [1], {}, {"a": 1}]
    for message in _VALID:
        for field in msgpack.unpackb(message, raw=False):
            for value in tricky + [KeyError]:
                d = msgpack.unpackb(message, raw=False)
                if value is KeyError:
                    del d[field]
                else:
                    d[field] = value
                data = msgpack.packb(d, use_bin_type=True)
                for fn in (decode, protocol.decode_lease_tolerant):
                    fast = _outcome(fn, data)
                    with _full_checks_only():
                        assert _outcome(fn, data) == fast, (field, value)


def test_valid_messages_decode_alike_with_and_without_the_fast_paths():
    batch = ResultBatch("w0", 9, [_result(index=i, reward=float(i) - 0.5) for i in range(3)]
                        + [_result(status="error", error="boom", trajectory={"joints": np.ones((2, 7))})], TOKEN)
    for message in _valid_messages() + [encode(batch), encode(_task(trajectory=True))]:
        fast = _outcome(decode, message)
        with _full_checks_only():
            assert _outcome(decode, message) == fast
        assert fast == message  # and decoding then encoding gives the same bytes


class _Query:
    """What the coordinator's handlers use of a Zenoh query."""

    def __init__(self, payload, key):
        self.payload = type("P", (), {"to_bytes": lambda _: payload})()
        self.key_expr = key
        self.replies = []

    def reply(self, key, data):
        self.replies.append(("ok", data))

    def reply_err(self, data):
        self.replies.append(("err", data))

    def drop(self):
        pass


@pytest.fixture(scope="module")
def coordinator(tmp_path_factory):
    from coordinator.experiment import ExperimentConfig
    from coordinator.service import Coordinator

    cfg = ExperimentConfig(problem="viapoint", spaces=["joint"], runs=1, episodes=42)
    coord = Coordinator(cfg, str(tmp_path_factory.mktemp("fuzz")), progress=False)
    coord.server.engine.reply = coord.server._reply
    coord.server.engine.core.hold_s = 0.0  # a valid request gets a lease or a wait at once
    yield coord.server
    coord.release()


def _coordinator_handlers_answer_everything(coordinator, base, field, value, cut, noise, mode):
    data = _mutate(base, field, value, cut, noise, mode)
    if data is None:
        return
    q = _Query(data, "approxik/fuzz/lease")
    coordinator.engine.handle(coordinator._event("lease", q), 0.0)
    r = _Query(data, "approxik/fuzz/results")
    coordinator.engine.handle(coordinator._event("results", r), 0.0)
    assert len(q.replies) == 1 and len(r.replies) == 1  # every query is answered exactly once


test_fuzz_coordinator_handlers_quick = _fuzz(QUICK_FUZZ_EXAMPLES)(_coordinator_handlers_answer_everything)
test_fuzz_coordinator_handlers_answer_everything = pytest.mark.slow(_fuzz(FUZZ_EXAMPLES)(
    _coordinator_handlers_answer_everything))


@pytest.mark.parametrize("name, why", [("coordinator", "reserved for the coordinator"),
                                       ("in-process", "reserved for the coordinator"),
                                       ("w1\nERROR forged log line", "must be a worker name"),
                                       ("", "must be a worker name"), ("a/b", "must be a worker name")])
def test_worker_names_are_labels_of_a_plain_charset_and_never_the_coordinators(name, why):
    def raw(message):
        return msgpack.unpackb(encode(message), raw=False)

    request = raw(protocol.WorkRequest("w1", 4, 0.0))
    batch = raw(ResultBatch("w1", 1, [_result()], TOKEN))
    for message in (dict(request, worker=name), dict(batch, worker=name)):
        with pytest.raises(MalformedMessage, match=why):
            decode(msgpack.packb(message, use_bin_type=True))
    inner = dict(batch)
    inner["results"] = dict(batch["results"], workers=[name])
    with pytest.raises(MalformedMessage, match=why):
        decode(msgpack.packb(inner, use_bin_type=True))
    assert protocol.messages.RESERVED_WORKERS == {"coordinator", "in-process"}


def test_decoding_is_bounded_in_work_not_only_in_bytes():
    from protocol.messages import MAX_ELEMENTS

    request = msgpack.unpackb(encode(protocol.WorkRequest("w1", 4, 0.0)), raw=False)
    # 15 lists of 2^20 empty lists in a key nobody reads (15 MiB): refused at the first long array header
    wide = msgpack.packb(dict(request, junk=[[[]] * (1 << 20)] * 15), use_bin_type=True)
    assert len(wide) > 15 * (1 << 20)
    with pytest.raises(MalformedMessage, match="Not a msgpack message"):
        decode(wide)
    # the same bytes as many arrays of the longest accepted length: refused once the element budget is spent
    many = msgpack.packb(dict(request, junk=[[[]] * 4096] * 3800), use_bin_type=True)
    with pytest.raises(MalformedMessage, match=f"more than {MAX_ELEMENTS} array elements"):
        decode(many)
    # and a small unknown field is refused by name
    with pytest.raises(MalformedMessage, match=r"request message: unknown field\(s\) \['junk'\]"):
        decode(msgpack.packb(dict(request, junk=1), use_bin_type=True))
    # what the service sends stays well inside the budget: a lease of 4096 tasks
    lease = Lease(1, 30.0, [_task(index=i) for i in range(4096)], TOKEN)
    assert len(decode(encode(lease)).tasks) == 4096
