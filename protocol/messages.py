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
    "new_token",
    "rollout_trajectory",
    "MAX_MESSAGE_BYTES",
]

PROTOCOL_VERSION = 2
STATUS_OK = "ok"
STATUS_ERROR = "error"

#: Largest message accepted for decoding [bytes]; larger payloads are refused before they are parsed.
MAX_MESSAGE_BYTES = 16 * 1024 * 1024
#: Deepest nesting of maps and lists accepted (a problem spec needs 4).
MAX_DEPTH = 16
#: Most tasks in a lease and results in a batch.
MAX_TASKS = 4096
#: Largest integer of a run, generation, candidate index or attempt (they are stored as int32).
MAX_INT32 = 2**31 - 1
#: Largest lease id and message counters.
MAX_INT63 = 2**63 - 1
#: Longest lease a coordinator may grant and longest wait it may ask for [s].
MAX_LEASE_SECONDS = 7 * 24 * 3600.0
MAX_WAIT_SECONDS = 60.0
#: Longest string field (ids, error texts) [characters].
MAX_TEXT = 4096
#: Length of a lease token (hex characters).
TOKEN_HEX = 32
#: Most arrays in a result's trajectory, most dimensions and values of one array.
MAX_TRAJECTORY_ARRAYS = 16
MAX_TRAJECTORY_NDIM = 4
MAX_TRAJECTORY_VALUES = 1 << 20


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
    it that workers use to cache built problems. ``trajectory`` asks the worker to return what the recording of a
    best episode shows (see :func:`rollout_trajectory`) with the result; it is on the wire only when set.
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
    trajectory: bool = False

    @property
    def key(self):
        """(space, run, generation, index): what identifies the episode (the attempt does not)."""
        return (self.space, self.run, self.generation, self.index)


@dataclass
class Lease:
    """Tasks leased to one worker until ``deadline_s`` seconds from now.

    ``token`` is an unguessable secret of this lease; the coordinator accepts a result only in a
    :class:`ResultBatch` that carries the token of the lease holding that task.
    """

    lease_id: int
    deadline_s: float
    tasks: list
    token: str = ""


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
    """The outcome of one task. ``trajectory`` holds the arrays of :func:`rollout_trajectory` (name -> float64
    array) when the task asked for them, else nothing."""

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
    """The results of one lease, authenticated by the lease's ``token``."""

    worker: str
    lease_id: int
    results: list
    token: str = ""


@dataclass
class Ack:
    """The coordinator's answer to a :class:`ResultBatch`: results accepted, already known, and refused (not
    from the holder of the lease that contains the task)."""

    accepted: int
    duplicates: int
    rejected: int = 0


def rollout_trajectory(rollout):
    """What the recording of a best episode shows, from an executed episode (an :class:`approxik.Rollout`):
    ``joints`` (n_steps, 7) [rad], the end-effector ``positions`` (n_steps, 3) [m] and, for pouring, where the
    ``marbles`` ended (n_marbles, 3) [m]. Workers and the coordinator's own evaluations both use it, so that a
    recording does not depend on where an episode ran."""
    out = {"joints": np.asarray(rollout.joints, dtype=np.float64),
           "positions": np.asarray(rollout.poses, dtype=np.float64)[:, :3]}
    if "marbles" in rollout.info:
        out["marbles"] = np.asarray(rollout.info["marbles"], dtype=np.float64)
    return out


def new_token():
    """A fresh lease token: 128 random bits as 32 hex characters."""
    import secrets

    return secrets.token_hex(TOKEN_HEX // 2)


# --- encoding --------------------------------------------------------------------------------------------------------
def _task_fields(t, with_spec):
    d = {
        "experiment": t.experiment, "space": t.space, "run": t.run, "generation": t.generation, "index": t.index,
        "attempt": t.attempt, "spec_key": t.spec_key, "n_weights": int(len(t.weights)),
        "weights": encode_weights(t.weights),
    }
    if t.trajectory:  # absent when off: tasks of runs without a recording are as before on the wire
        d["trajectory"] = True
    if with_spec:
        d["spec"] = t.spec
    return d


def _encode_trajectory(trajectory):
    """name -> {"shape": [...], "data": float64 little-endian bytes}."""
    out = {}
    for name, values in trajectory.items():
        a = np.asarray(values, dtype="<f8")
        out[str(name)] = {"shape": list(a.shape), "data": np.ascontiguousarray(a).tobytes()}
    return out


def _result_fields(r):
    return {
        "experiment": r.experiment, "space": r.space, "run": r.run, "generation": r.generation, "index": r.index,
        "attempt": r.attempt, "status": r.status, "reward": float(r.reward), "error": r.error, "worker": r.worker,
        "eval_seconds": float(r.eval_seconds), "trajectory": _encode_trajectory(r.trajectory),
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
                 tasks=[_task_fields(t, False) for t in message.tasks], token=message.token)
    elif isinstance(message, Wait):
        v.update(kind="wait", retry_s=float(message.retry_s))
    elif isinstance(message, WorkRequest):
        v.update(kind="request", worker=message.worker, max_tasks=int(message.max_tasks),
                 seconds_per_task=float(message.seconds_per_task))
    elif isinstance(message, Result):
        v.update(kind="result", **_result_fields(message))
    elif isinstance(message, ResultBatch):
        v.update(kind="results", worker=message.worker, lease_id=message.lease_id,
                 results=[_result_fields(r) for r in message.results], token=message.token)
    elif isinstance(message, Ack):
        v.update(kind="ack", accepted=int(message.accepted), duplicates=int(message.duplicates),
                 rejected=int(message.rejected))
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


def _text(d, name, where, limit=MAX_TEXT):
    value = _get(d, name, str, where)
    if len(value) > limit:
        raise MalformedMessage(f"{where}: field {name!r} is longer than {limit} characters")
    return value


def _count(d, name, where, hi=MAX_INT32, lo=0):
    value = _get(d, name, int, where)
    if not lo <= value <= hi:
        raise MalformedMessage(f"{where}: field {name!r} must be in [{lo}, {hi}], got {_short(value)}")
    return value


def _number(d, name, where, lo=-math.inf, hi=math.inf):
    """A finite number in [lo, hi]."""
    value = float(_get(d, name, (int, float), where))
    if not math.isfinite(value):
        raise MalformedMessage(f"{where}: field {name!r} must be finite, got {value}")
    if not lo <= value <= hi:
        raise MalformedMessage(f"{where}: field {name!r} must be in [{lo}, {hi}], got {value}")
    return value


def _token(d, where):
    value = _get(d, "token", str, where)
    if len(value) != TOKEN_HEX or any(c not in "0123456789abcdef" for c in value):
        raise MalformedMessage(f"{where}: field 'token' must be {TOKEN_HEX} lowercase hex characters")
    return value


def _short(value, limit=40):
    """A bounded description of a value for error messages (never a full repr of attacker-sized data)."""
    text = str(value) if isinstance(value, (int, float, str)) else type(value).__name__
    return text if len(text) <= limit else text[:limit] + "..."


def _check_depth(obj, where="message"):
    """Refuse maps and lists nested deeper than MAX_DEPTH (iteratively: no recursion on hostile input)."""
    stack = [(obj, 1)]
    while stack:
        value, depth = stack.pop()
        if isinstance(value, dict):
            items = list(value.keys()) + list(value.values())
        elif isinstance(value, list):
            items = value
        else:
            continue
        if depth > MAX_DEPTH:
            raise MalformedMessage(f"{where}: nested deeper than {MAX_DEPTH} levels")
        stack.extend((v, depth + 1) for v in items if isinstance(v, (dict, list)))


def _unpack(data):
    """msgpack-decode a payload within the size, length and depth limits."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MalformedMessage(f"Expected message bytes, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise MalformedMessage(f"Message of {len(data)} bytes is larger than the limit of {MAX_MESSAGE_BYTES}")
    try:
        d = msgpack.unpackb(bytes(data), raw=False, strict_map_key=False, max_str_len=MAX_MESSAGE_BYTES,
                            max_bin_len=MAX_MESSAGE_BYTES, max_array_len=1 << 20, max_map_len=1 << 16,
                            max_ext_len=0)
    except Exception as exc:  # msgpack raises several unrelated exception types
        raise MalformedMessage(f"Not a msgpack message ({type(exc).__name__})") from None
    if not isinstance(d, dict):
        raise MalformedMessage(f"Expected a msgpack map, got {type(d).__name__}")
    _check_depth(d)
    if d.get("v") != PROTOCOL_VERSION:
        raise VersionMismatch(f"Protocol version {_short(d.get('v'))}, expected {PROTOCOL_VERSION}")
    return d


def _task_key(d):
    """The identifying fields of a task map as far as they are well-typed (None where not)."""
    if not isinstance(d, dict):
        return None
    out = []
    for name, types in (("experiment", str), ("space", str), ("run", int), ("generation", int), ("index", int),
                        ("attempt", int)):
        v = d.get(name)
        ok = isinstance(v, types) and not isinstance(v, bool)
        ok = ok and (len(v) <= 64 if isinstance(v, str) else 0 <= v <= MAX_INT32)
        out.append(v if ok else None)
    return tuple(out)


def _decode_task(d, spec, where):
    if not isinstance(d, dict):
        raise MalformedMessage(f"{where}: expected a map, got {type(d).__name__}")
    experiment = _text(d, "experiment", where, 64)
    space = _text(d, "space", where, 64)
    run = _count(d, "run", where)
    generation = _count(d, "generation", where)
    index = _count(d, "index", where)
    attempt = _count(d, "attempt", where)
    spec_key = _text(d, "spec_key", where, 64)
    n = _count(d, "n_weights", where, hi=1 << 20)
    weights = decode_weights(_get(d, "weights", bytes, where), n)
    if spec is None:
        spec = _get(d, "spec", dict, where)
    trajectory = d.get("trajectory", False)
    if not isinstance(trajectory, bool):
        raise MalformedMessage(f"{where}: field 'trajectory' must be bool, got {type(trajectory).__name__}")
    key = (experiment, space, run, generation, index, attempt)
    _check_task(spec, space, weights, key)
    return Task(experiment, space, run, generation, index, attempt, spec, spec_key, weights, trajectory)


def _check_task(spec, space, weights, key):
    """Semantic checks of a task against its problem (needs no problem to be built)."""
    from approxik.problems import spec_n_weights

    if spec.get("space") != space:
        raise InvalidTask(f"Task space {_short(space)!r} does not match its spec's space "
                          f"{_short(spec.get('space'))!r}", key)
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
        raise MalformedMessage(f"{where}: status must be 'ok' or 'error', got {_short(status)!r}")
    reward = _number(d, "reward", where)  # finite for every status
    trajectory = _decode_trajectory(d.get("trajectory", {}), where)
    return Result(
        _text(d, "experiment", where, 64), _text(d, "space", where, 64), _count(d, "run", where),
        _count(d, "generation", where), _count(d, "index", where), _count(d, "attempt", where), status, reward,
        _text(d, "error", where), _text(d, "worker", where, 128), _number(d, "eval_seconds", where, 0.0, 1e7),
        trajectory,
    )


def _decode_trajectory(t, where):
    """name -> float64 array from a result's trajectory map, every array within the limits."""
    if not isinstance(t, dict) or len(t) > MAX_TRAJECTORY_ARRAYS:
        raise MalformedMessage(f"{where}: trajectory must be a map of at most {MAX_TRAJECTORY_ARRAYS} arrays")
    out = {}
    for name, entry in t.items():
        if not isinstance(name, str) or len(name) > 64:
            raise MalformedMessage(f"{where}: trajectory names must be strings of at most 64 characters")
        at = f"{where}, trajectory {name!r}"
        if not isinstance(entry, dict):
            raise MalformedMessage(f"{at}: expected a map, got {type(entry).__name__}")
        shape = _get(entry, "shape", list, at)
        if len(shape) > MAX_TRAJECTORY_NDIM or not all(isinstance(n, int) and not isinstance(n, bool) and
                                                       0 <= n <= MAX_TRAJECTORY_VALUES for n in shape):
            raise MalformedMessage(f"{at}: shape must be at most {MAX_TRAJECTORY_NDIM} sizes in "
                                   f"[0, {MAX_TRAJECTORY_VALUES}]")
        size = math.prod(shape)
        if size > MAX_TRAJECTORY_VALUES:
            raise MalformedMessage(f"{at}: more than {MAX_TRAJECTORY_VALUES} values")
        data = _get(entry, "data", bytes, at)
        if len(data) != 8 * size:
            raise MalformedMessage(f"{at}: expected {size} float64 values ({8 * size} bytes), got {len(data)} bytes")
        out[name] = np.frombuffer(data, dtype="<f8").astype(np.float64).reshape(shape)
    return out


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
        msg = _decode_map(_unpack(data))
    except ProtocolError:
        raise
    except Exception as exc:  # a case the checks above missed: still only a ProtocolError leaves decode()
        raise MalformedMessage(f"Malformed message ({type(exc).__name__})") from None
    if expect is not None and not isinstance(msg, expect):
        names = expect.__name__ if isinstance(expect, type) else " or ".join(t.__name__ for t in expect)
        raise MalformedMessage(f"Expected a {names} message, got {type(msg).__name__}")
    return msg


def _lease_spec(specs, td, where, i):
    key = td.get("spec_key") if isinstance(td, dict) else None
    if not isinstance(key, str) or key not in specs or not isinstance(specs[key], dict):
        raise MalformedMessage(f"{where}: task {i} refers to an unknown spec")
    return specs[key]


def _decode_map(d):
    kind = d.get("kind")
    where = f"{_short(kind)} message"
    if kind == "task":
        return _decode_task(d, None, where)
    if kind == "lease":
        specs = _get(d, "specs", dict, where)
        tasks = _get(d, "tasks", list, where)
        if len(tasks) > MAX_TASKS:
            raise MalformedMessage(f"{where}: more than {MAX_TASKS} tasks")
        tasks = [_decode_task(td, _lease_spec(specs, td, where, i), f"{where}, task {i}")
                 for i, td in enumerate(tasks)]
        return Lease(_count(d, "lease_id", where, MAX_INT63),
                     _number(d, "deadline_s", where, 0.0, MAX_LEASE_SECONDS), tasks, _token(d, where))
    if kind == "wait":
        return Wait(_number(d, "retry_s", where, 0.0, MAX_WAIT_SECONDS))
    if kind == "request":
        return WorkRequest(_text(d, "worker", where, 128), _count(d, "max_tasks", where, MAX_TASKS, 1),
                           _number(d, "seconds_per_task", where, 0.0, 3600.0))
    if kind == "result":
        return _decode_result(d, where)
    if kind == "results":
        results = _get(d, "results", list, where)
        if len(results) > MAX_TASKS:
            raise MalformedMessage(f"{where}: more than {MAX_TASKS} results")
        return ResultBatch(_text(d, "worker", where, 128), _count(d, "lease_id", where, MAX_INT63),
                           [_decode_result(r, f"{where}, result {i}") for i, r in enumerate(results)],
                           _token(d, where))
    if kind == "ack":
        return Ack(_count(d, "accepted", where, MAX_INT63), _count(d, "duplicates", where, MAX_INT63),
                   _count(d, "rejected", where, MAX_INT63))
    raise MalformedMessage(f"Unknown message kind {_short(kind)!r}")


def decode_lease_tolerant(data):
    """Decode a lease, turning each invalid task into an ``(InvalidTask, fields)`` entry instead of failing.

    Returns (Lease, errors): the lease with its valid tasks, and a list of ``(error, key)`` where ``key`` is the
    invalid task's (experiment, space, run, generation, index, attempt) as far as readable. Raises for a message
    that is not a lease at all.
    """
    try:
        d = _unpack(data)
        if d.get("kind") != "lease":
            return decode(data), []
        where = "lease message"
        specs = _get(d, "specs", dict, where)
        raw = _get(d, "tasks", list, where)
        if len(raw) > MAX_TASKS:
            raise MalformedMessage(f"{where}: more than {MAX_TASKS} tasks")
        lease = Lease(_count(d, "lease_id", where, MAX_INT63),
                      _number(d, "deadline_s", where, 0.0, MAX_LEASE_SECONDS), [], _token(d, where))
    except ProtocolError:
        raise
    except Exception as exc:
        raise MalformedMessage(f"Malformed lease ({type(exc).__name__})") from None
    errors = []
    for i, td in enumerate(raw):
        try:
            lease.tasks.append(_decode_task(td, _lease_spec(specs, td, where, i), f"{where}, task {i}"))
        except ProtocolError as exc:
            errors.append((exc, getattr(exc, "key", None) or _task_key(td)))
        except Exception as exc:  # never let one task end the worker
            errors.append((MalformedMessage(f"{where}, task {i}: {type(exc).__name__}"), _task_key(td)))
    return lease, errors
