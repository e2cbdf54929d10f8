import msgpack
import numpy as np
import pytest

import approxik
import protocol
from protocol import (
    Ack,
    InvalidTask,
    Keys,
    Lease,
    MalformedMessage,
    Result,
    ResultBatch,
    Task,
    VersionMismatch,
    Wait,
    WorkRequest,
    decode,
    encode,
)

SPEC = approxik.make_problem("viapoint", "joint").spec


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
    lease = Lease(9, 30.0, [_task(index=i) for i in range(3)])
    data = encode(lease)
    assert data.count(b"penalty_via_point") == 1  # the spec travels once per lease
    back = decode(data)
    assert [x.index for x in back.tasks] == [0, 1, 2] and back.tasks[2].spec == SPEC
    for msg in (Wait(0.5), WorkRequest("w0", 8, 0.01), _result(), Ack(3, 1),
                ResultBatch("w0", 9, [_result(), _result(index=6, status="error", reward=0.0, error="boom")])):
        assert decode(encode(msg)) == msg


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
    with pytest.raises(MalformedMessage, match="missing field 'run'"):
        decode(_tamper(t, run=KeyError))
    with pytest.raises(MalformedMessage, match="'run' must be int, got str"):
        decode(_tamper(t, run="3"))
    with pytest.raises(MalformedMessage, match="'generation' must be int, got bool"):
        decode(_tamper(t, generation=True))
    with pytest.raises(MalformedMessage, match=">= 0"):
        decode(_tamper(t, index=-1))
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
    with pytest.raises(MalformedMessage, match="finite reward"):
        decode(encode(_result(reward=float("nan"))))
    with pytest.raises(MalformedMessage, match="status"):
        decode(encode(_result(status="maybe")))
    with pytest.raises(MalformedMessage, match="Expected a Lease"):
        decode(encode(Wait(1.0)), expect=Lease)


def test_lease_with_an_invalid_task_keeps_the_valid_ones():
    lease = Lease(4, 10.0, [_task(index=0), _task(index=1, n=349), _task(index=2)])
    with pytest.raises(ProtocolErrorAlias):
        decode(encode(lease))
    message, errors = protocol.decode_lease_tolerant(encode(lease))
    assert [t.index for t in message.tasks] == [0, 2]
    (exc, key), = errors
    assert isinstance(exc, InvalidTask) and key == ("e1", "joint", 3, 7, 1, 1)


ProtocolErrorAlias = protocol.ProtocolError


def test_keys():
    k = Keys("exp-1")
    assert k.lease == "approxik/exp-1/lease" and k.results == "approxik/exp-1/results"
    assert k.worker_alive("w_0") == "approxik/exp-1/alive/worker/w_0"
    assert Keys.worker_of(k.worker_alive("w_0")) == "w_0"
    for bad in ("a/b", "", "x*", "$"):
        with pytest.raises(ValueError, match="namespace"):
            Keys(bad)
