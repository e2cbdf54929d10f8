"""Messages between the coordinator and the workers: plain dataclasses, msgpack on the wire, strict decoding.

Every message is a msgpack map with the protocol version ``v`` and a ``kind``. Weight vectors travel as raw
little-endian float64 bytes together with their length.

Flow (pull with leases)::

    worker  --WorkRequest-->  coordinator        (a Zenoh get on keys.lease)
    worker  <--Lease / Wait--  coordinator        (the reply; a lease carries one or more Tasks)
    worker  --ResultBatch-->  coordinator        (a get on keys.results)
    worker  <--Ack----------  coordinator

Decoding raises a :class:`ProtocolError` subclass naming what is wrong; nothing is half-decoded.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import msgpack
import numpy as np

__all__ = [
    "PROTOCOL_VERSION",
    "ProtocolError",
    "VersionMismatch",
    "MalformedMessage",
    "InvalidTask",
    "Task",
    "Lease",
    "Wait",
    "WorkRequest",
    "Result",
    "ResultBatch",
    "Ack",
    "encode",
    "decode",
    "encode_weights",
    "decode_weights",
]

PROTOCOL_VERSION = 1
STATUS_OK = "ok"
STATUS_ERROR = "error"


class ProtocolError(ValueError):
    """A message could not be decoded or is not valid."""


class VersionMismatch(ProtocolError):
    """The message was written with another protocol version."""


class MalformedMessage(ProtocolError):
    """Not msgpack, not a map, a missing field or a field of the wrong type."""


class InvalidTask(ProtocolError):
    """A well-formed task that cannot be run: unknown problem, weights not matching the problem, non-finite
    weights. ``key`` holds the task's identifying fields when they could be read, so an error result can be sent."""

    def __init__(self, message, key=None):
        super().__init__(message)
        self.key = key


def encode_weights(weights):
    """float64 little-endian bytes of a 1-D weight vector."""
    return np.ascontiguousarray(weights, dtype="<f8").tobytes()


def decode_weights(data, n):
    """Weight vector (n,) from raw little-endian float64 bytes; raises MalformedMessage on a length mismatch."""
    if not isinstance(data, (bytes, bytearray)):
        raise MalformedMessage(f"Expected weights as bytes, got {type(data).__name__}")
    if len(data) != 8 * n:
        raise MalformedMessage(f"Expected {n} float64 weights ({8 * n} bytes), got {len(data)} bytes")
    return np.frombuffer(data, dtype="<f8").astype(np.float64)


@dataclass
class Task:
    """One episode to evaluate: candidate ``index`` of ``generation`` of CMA-ES run ``run`` in ``space``.

    ``spec`` is the complete problem spec (see :func:`approxik.problem_from_spec`); ``spec_key`` a short digest of
    it that workers use to cache built problems.
    """

    experiment: str
    space: str
    run: int
    generation: int
    index: int
    attempt: int
    spec: dict
    spec_key: str
    weights: np.ndarray

    @property
    def key(self):
        """(space, run, generation, index): what identifies the episode (the attempt does not)."""
        return (self.space, self.run, self.generation, self.index)


@dataclass
class Lease:
    """Tasks leased to one worker until ``deadline_s`` seconds from now."""

    lease_id: int
    deadline_s: float
    tasks: list


@dataclass
class Wait:
    """No work now; ask again after ``retry_s`` seconds."""

    retry_s: float


@dataclass
class WorkRequest:
    """A free worker asks for work. ``seconds_per_task`` is its recent average (0 when unknown)."""

    worker: str
    max_tasks: int = 64
    seconds_per_task: float = 0.0


@dataclass
class Result:
    """The outcome of one task. ``trajectory`` optionally holds compact arrays (name -> float32 bytes + shape)."""

    experiment: str
    space: str
    run: int
    generation: int
    index: int
    attempt: int
    status: str
    reward: float
    error: str
    worker: str
    eval_seconds: float
    trajectory: dict = field(default_factory=dict)

    @property
    def key(self):
        return (self.space, self.run, self.generation, self.index)


@dataclass
class ResultBatch:
    """The results of one lease."""

    worker: str
    lease_id: int
    results: list


@dataclass
class Ack:
    """The coordinator's answer to a :class:`ResultBatch`."""

    accepted: int
    duplicates: int


# --- encoding --------------------------------------------------------------------------------------------------------
def _task_fields(t, with_spec):
    d = {
        "experiment": t.experiment, "space": t.space, "run": t.run, "generation": t.generation, "index": t.index,
        "attempt": t.attempt, "spec_key": t.spec_key, "n_weights": int(len(t.weights)),
        "weights": encode_weights(t.weights),
    }
    if with_spec:
        d["spec"] = t.spec
    return d


def _result_fields(r):
    return {
        "experiment": r.experiment, "space": r.space, "run": r.run, "generation": r.generation, "index": r.index,
        "attempt": r.attempt, "status": r.status, "reward": float(r.reward), "error": r.error, "worker": r.worker,
        "eval_seconds": float(r.eval_seconds), "trajectory": r.trajectory,
    }


def encode(message):
    """msgpack bytes of a message dataclass."""
    v = {"v": PROTOCOL_VERSION}
    if isinstance(message, Task):
        v.update(kind="task", **_task_fields(message, True))
    elif isinstance(message, Lease):
        specs = {}
        for t in message.tasks:
            specs.setdefault(t.spec_key, t.spec)
        v.update(kind="lease", lease_id=message.lease_id, deadline_s=float(message.deadline_s), specs=specs,
                 tasks=[_task_fields(t, False) for t in message.tasks])
    elif isinstance(message, Wait):
        v.update(kind="wait", retry_s=float(message.retry_s))
    elif isinstance(message, WorkRequest):
        v.update(kind="request", worker=message.worker, max_tasks=int(message.max_tasks),
                 seconds_per_task=float(message.seconds_per_task))
    elif isinstance(message, Result):
        v.update(kind="result", **_result_fields(message))
    elif isinstance(message, ResultBatch):
        v.update(kind="results", worker=message.worker, lease_id=message.lease_id,
                 results=[_result_fields(r) for r in message.results])
    elif isinstance(message, Ack):
        v.update(kind="ack", accepted=int(message.accepted), duplicates=int(message.duplicates))
    else:
        raise TypeError(f"Not a protocol message: {type(message).__name__}")
    return msgpack.packb(v, use_bin_type=True)


# --- decoding --------------------------------------------------------------------------------------------------------
def _get(d, name, types, where):
    if name not in d:
        raise MalformedMessage(f"{where}: missing field {name!r}")
    value = d[name]
    if isinstance(value, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise MalformedMessage(f"{where}: field {name!r} must be {_type_names(types)}, got bool")
    if not isinstance(value, types):
        raise MalformedMessage(f"{where}: field {name!r} must be {_type_names(types)}, got {type(value).__name__}")
    return value


def _type_names(types):
    types = types if isinstance(types, tuple) else (types,)
    return " or ".join(t.__name__ for t in types)


def _count(d, name, where):
    value = _get(d, name, int, where)
    if value < 0:
        raise MalformedMessage(f"{where}: field {name!r} must be >= 0, got {value}")
    return value


def _number(d, name, where):
    return float(_get(d, name, (int, float), where))


def _task_key(d):
    try:
        return (d.get("experiment"), d.get("space"), d.get("run"), d.get("generation"), d.get("index"),
                d.get("attempt"))
    except AttributeError:
        return None


def _decode_task(d, spec, where):
    if not isinstance(d, dict):
        raise MalformedMessage(f"{where}: expected a map, got {type(d).__name__}")
    experiment = _get(d, "experiment", str, where)
    space = _get(d, "space", str, where)
    run = _count(d, "run", where)
    generation = _count(d, "generation", where)
    index = _count(d, "index", where)
    attempt = _count(d, "attempt", where)
    spec_key = _get(d, "spec_key", str, where)
    n = _count(d, "n_weights", where)
    weights = decode_weights(_get(d, "weights", bytes, where), n)
    if spec is None:
        spec = _get(d, "spec", dict, where)
    key = (experiment, space, run, generation, index, attempt)
    _check_task(spec, space, weights, key)
    return Task(experiment, space, run, generation, index, attempt, spec, spec_key, weights)


def _check_task(spec, space, weights, key):
    """Semantic checks of a task against its problem (needs no problem to be built)."""
    from approxik.problems import spec_n_weights

    if spec.get("space") != space:
        raise InvalidTask(f"Task space {space!r} does not match its spec's space {spec.get('space')!r}", key)
    try:
        n = spec_n_weights(spec)
    except ValueError as exc:
        raise InvalidTask(f"Invalid problem spec: {exc}", key) from exc
    if len(weights) != n:
        raise InvalidTask(f"Weight vector of length {len(weights)} does not match the problem "
                          f"({spec.get('problem')}/{space} needs {n})", key)
    if not np.all(np.isfinite(weights)):
        raise InvalidTask(f"Non-finite weights ({int(np.sum(~np.isfinite(weights)))} of {n})", key)


def _decode_result(d, where):
    if not isinstance(d, dict):
        raise MalformedMessage(f"{where}: expected a map, got {type(d).__name__}")
    status = _get(d, "status", str, where)
    if status not in (STATUS_OK, STATUS_ERROR):
        raise MalformedMessage(f"{where}: status must be 'ok' or 'error', got {status!r}")
    reward = _number(d, "reward", where)
    if status == STATUS_OK and not math.isfinite(reward):
        raise MalformedMessage(f"{where}: an ok result needs a finite reward, got {reward}")
    trajectory = d.get("trajectory", {})
    if not isinstance(trajectory, dict):
        raise MalformedMessage(f"{where}: trajectory must be a map")
    return Result(
        _get(d, "experiment", str, where), _get(d, "space", str, where), _count(d, "run", where),
        _count(d, "generation", where), _count(d, "index", where), _count(d, "attempt", where), status, reward,
        _get(d, "error", str, where), _get(d, "worker", str, where), _number(d, "eval_seconds", where), trajectory,
    )


def decode(data, expect=None):
    """Decode msgpack bytes into a message dataclass.

    Parameters
    ----------
    data : bytes
    expect : type or tuple of types, optional
        Raise :class:`MalformedMessage` unless the message is of one of these classes.

    Raises
    ------
    VersionMismatch, MalformedMessage, InvalidTask
    """
    try:
        d = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several unrelated exception types
        raise MalformedMessage(f"Not a msgpack message: {exc}") from exc
    if not isinstance(d, dict):
        raise MalformedMessage(f"Expected a msgpack map, got {type(d).__name__}")
    version = d.get("v")
    if version != PROTOCOL_VERSION:
        raise VersionMismatch(f"Protocol version {version!r}, expected {PROTOCOL_VERSION}")
    kind = d.get("kind")
    where = f"{kind} message"
    if kind == "task":
        msg = _decode_task(d, None, where)
    elif kind == "lease":
        specs = _get(d, "specs", dict, where)
        tasks = []
        for i, td in enumerate(_get(d, "tasks", list, where)):
            key = td.get("spec_key") if isinstance(td, dict) else None
            if key not in specs or not isinstance(specs[key], dict):
                raise MalformedMessage(f"{where}: task {i} refers to an unknown spec {key!r}")
            tasks.append(_decode_task(td, specs[key], f"{where}, task {i}"))
        msg = Lease(_count(d, "lease_id", where), _number(d, "deadline_s", where), tasks)
    elif kind == "wait":
        msg = Wait(_number(d, "retry_s", where))
    elif kind == "request":
        msg = WorkRequest(_get(d, "worker", str, where), _count(d, "max_tasks", where),
                          _number(d, "seconds_per_task", where))
    elif kind == "result":
        msg = _decode_result(d, where)
    elif kind == "results":
        msg = ResultBatch(_get(d, "worker", str, where), _count(d, "lease_id", where),
                          [_decode_result(r, f"{where}, result {i}")
                           for i, r in enumerate(_get(d, "results", list, where))])
    elif kind == "ack":
        msg = Ack(_count(d, "accepted", where), _count(d, "duplicates", where))
    else:
        raise MalformedMessage(f"Unknown message kind {kind!r}")
    if expect is not None and not isinstance(msg, expect):
        names = expect.__name__ if isinstance(expect, type) else " or ".join(t.__name__ for t in expect)
        raise MalformedMessage(f"Expected a {names} message, got {type(msg).__name__}")
    return msg


def decode_lease_tolerant(data):
    """Decode a lease, turning each invalid task into an ``(InvalidTask, fields)`` entry instead of failing.

    Returns (Lease, errors): the lease with its valid tasks, and a list of ``(error, key)`` where ``key`` is the
    invalid task's (experiment, space, run, generation, index, attempt) as far as readable. Raises for a message
    that is not a lease at all.
    """
    try:
        d = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as exc:
        raise MalformedMessage(f"Not a msgpack message: {exc}") from exc
    if not isinstance(d, dict):
        raise MalformedMessage(f"Expected a msgpack map, got {type(d).__name__}")
    if d.get("v") != PROTOCOL_VERSION:
        raise VersionMismatch(f"Protocol version {d.get('v')!r}, expected {PROTOCOL_VERSION}")
    if d.get("kind") != "lease":
        return decode(data), []
    where = "lease message"
    specs = _get(d, "specs", dict, where)
    tasks, errors = [], []
    for i, td in enumerate(_get(d, "tasks", list, where)):
        try:
            key = td.get("spec_key") if isinstance(td, dict) else None
            if key not in specs or not isinstance(specs[key], dict):
                raise MalformedMessage(f"{where}: task {i} refers to an unknown spec {key!r}")
            tasks.append(_decode_task(td, specs[key], f"{where}, task {i}"))
        except ProtocolError as exc:
            errors.append((exc, getattr(exc, "key", None) or _task_key(td)))
    return Lease(_count(d, "lease_id", where), _number(d, "deadline_s", where), tasks), errors
