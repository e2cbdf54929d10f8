"""Messages between the coordinator and the workers: declared dataclasses, msgpack on the wire, strict decoding.

Every message is a msgpack map with the protocol version ``v`` and a ``kind``, followed by the message's fields in
the order they are declared (a task's spec last). The data plane is columnar: a :class:`Lease` carries its tasks as
blocks, one per problem spec, each a float64 weight matrix (tasks x weights) and int32 columns for run, generation,
candidate index and attempt (:class:`TaskBlocks`), with each distinct spec once in a table ``specs``; a
:class:`ResultBatch` carries its results as columns of rewards, evaluation times and status codes, with error
texts and trajectories only for the rows that have them (:class:`ResultColumns`). Decoding checks whole columns at
once. ``tests/fixtures/protocol_golden.json`` pins the exact bytes of one message of every kind.

Each message class declares its fields once, with :func:`wire` and a field kind (:class:`Text`, :class:`Count`,
:class:`Number`, ...) that holds the field's bounds. :func:`encode`, :func:`decode` and the validation of decoded
values are derived from these declarations; no message has an encoder or decoder of its own.

Flow (pull with leases)::

    worker  --WorkRequest-->  coordinator        (a Zenoh get on keys.lease(session))
    worker  <--Lease / Wait--  coordinator        (the reply; a lease carries one or more Tasks)
    worker  --ResultBatch-->  coordinator        (a get on keys.results(the lease's session))
    worker  <--Ack----------  coordinator

Decoding raises a :class:`ProtocolError` subclass naming what is wrong; nothing is half-decoded. A message of
another protocol version is refused with a :class:`VersionMismatch` naming both versions.
"""
from __future__ import annotations

import dataclasses
import enum
import math
import re
from dataclasses import dataclass
from typing import NamedTuple, dataclass_transform

import msgpack
import numpy as np

from .keys import KEY_CHUNK

__all__ = [
    "MAX_MESSAGE_BYTES",
    "PROTOCOL_VERSION",
    "RESERVED_WORKERS",
    "STATUS_ERROR",
    "STATUS_OK",
    "STATUS_RELEASED",
    "STATUS_UNSUPPORTED",
    "Ack",
    "EpisodeKey",
    "InvalidTask",
    "Kind",
    "Lease",
    "MalformedMessage",
    "ProtocolError",
    "Result",
    "ResultBatch",
    "ResultColumns",
    "Sealed",
    "Status",
    "Task",
    "TaskBlocks",
    "VersionMismatch",
    "Wait",
    "WorkRequest",
    "decode",
    "decode_lease_tolerant",
    "decode_weights",
    "encode",
    "encode_weights",
    "new_token",
]

PROTOCOL_VERSION = 5

#: Largest message accepted for decoding [bytes]; larger payloads are refused before they are parsed.
MAX_MESSAGE_BYTES = 16 * 1024 * 1024
#: Most array elements and map entries of one message, counted while it is decoded (a result batch carries
#: about 12 per trajectory, at most 2,000 trajectories fit in MAX_MESSAGE_BYTES; a lease holds a few thousand), so
#: that no message costs more than milliseconds to decode. Arrays and maps hold at most MAX_TASKS entries each.
MAX_ELEMENTS = 1 << 17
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
#: Longest experiment name, policy space and spec key [characters].
MAX_NAME = 64
#: Longest worker id [characters].
MAX_WORKER = 128
#: Length of a lease token (hex characters).
TOKEN_HEX = 32
#: Bytes of a sealed message's nonce and of its message authentication code.
NONCE_BYTES = 16
MAC_BYTES = 32
#: Most arrays in a result's trajectory, most dimensions and values of one array, longest array name.
MAX_TRAJECTORY_ARRAYS = 16
MAX_TRAJECTORY_NDIM = 4
MAX_TRAJECTORY_VALUES = 1 << 20
MAX_ARRAY_NAME = 64


class Kind(enum.StrEnum):
    """The ``kind`` of a message on the wire."""

    TASK = "task"
    LEASE = "lease"
    WAIT = "wait"
    REQUEST = "request"
    RESULT = "result"
    RESULTS = "results"
    ACK = "ack"
    SEALED = "sealed"


class Status(enum.StrEnum):
    """The status of a :class:`Result`: the episode was evaluated, the worker failed to evaluate it, the worker
    cannot run the task's problem at all (``unsupported``: a plug-in or robot it does not have installed; retrying
    elsewhere in the same cluster does not help, so the coordinator stops), or the worker hands the task back
    unevaluated (``released``: it was stopped in the middle of it).
    """

    OK = "ok"
    ERROR = "error"
    UNSUPPORTED = "unsupported"
    RELEASED = "released"


STATUS_OK = Status.OK
STATUS_ERROR = Status.ERROR
STATUS_UNSUPPORTED = Status.UNSUPPORTED
#: A task the worker hands back unevaluated (it was stopped while evaluating it): queued again, charged nothing.
STATUS_RELEASED = Status.RELEASED


class EpisodeKey(NamedTuple):
    """What identifies an episode: candidate ``index`` of ``generation`` of CMA-ES run ``run`` in ``space``.

    A tuple, so it hashes and compares like ``(space, run, generation, index)``. The attempt is not part of it: all
    attempts at an episode answer the same question.
    """

    space: str
    run: int
    generation: int
    index: int  # type: ignore[assignment]  # (shadows tuple.index, which an episode key never needs)


class ProtocolError(ValueError):
    """A message could not be decoded or is not valid."""


class VersionMismatch(ProtocolError):
    """The message was written with another protocol version."""


class MalformedMessage(ProtocolError):
    """Not msgpack, not a map, a missing field or a field of the wrong type."""


class InvalidTask(ProtocolError):
    """A task that cannot be run: unknown problem, weights not matching the problem, non-finite weights, or (from
    :func:`decode_lease_tolerant`) a malformed task inside an otherwise valid lease.

    The task's identity is kept as far as it could be read, so that an error result can be sent: ``key`` is its
    :class:`EpisodeKey` (None unless space, run, generation and index were all readable), ``experiment`` and
    ``attempt`` its other identifying fields (None where not readable). ``unsupported``: the task is valid, but
    this installation lacks its problem (:class:`approxik.problems.ProblemNotInstalled`).
    """

    def __init__(self, message, key=None, experiment=None, attempt=None, unsupported=False):
        super().__init__(message)
        self.key = key
        self.experiment = experiment
        self.attempt = attempt
        self.unsupported = unsupported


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


def new_token():
    """A fresh lease token: 128 random bits as 32 hex characters."""
    import secrets

    return secrets.token_hex(TOKEN_HEX // 2)


# --- field kinds -----------------------------------------------------------------------------------------------------
def _short(value, limit=40):
    """A bounded description of a value for error messages (never a full repr of attacker-sized data)."""
    text = str(value) if isinstance(value, (int, float, str)) else type(value).__name__
    return text if len(text) <= limit else text[:limit] + "..."


def _type_names(types):
    return " or ".join(t.__name__ for t in types)


def _typed(d, name, types, where):
    """The value of field ``name`` of map ``d`` if it is one of ``types`` (a bool is no int here)."""
    try:
        value = d[name]
    except KeyError:
        raise MalformedMessage(f"{where}: missing field {name!r}") from None
    if type(value) in types:  # what msgpack returns: exact built-in types
        return value
    if isinstance(value, bool) and bool not in types:
        raise MalformedMessage(f"{where}: field {name!r} must be {_type_names(types)}, got bool")
    if not isinstance(value, types):
        raise MalformedMessage(f"{where}: field {name!r} must be {_type_names(types)}, got {type(value).__name__}")
    return value


class _NotFast(Exception):
    """A value the fast path of a field does not take as it is; the field's full check decides (and names what is
    wrong).
    """


class _Field:
    """How one field travels: ``put`` writes it into the wire map, ``take`` reads and validates it.

    ``late`` fields are written after all others (the spec of a task, so the identifying fields come first).
    ``fast_take(name)`` may give a function of the wire map that returns what ``take`` returns for the common case
    (exact built-in types within the limits) and raises :class:`_NotFast` for anything else.
    """

    late = False
    #: The Python types the wire value may have (checked by ``take`` before ``check``).
    types: tuple = ()
    #: Other keys of the message's map the field writes and reads besides its own name.
    extra_keys: tuple = ()

    def fast_take(self, name):
        return None

    def put(self, out, name, value):
        out[name] = self.to_wire(value)

    def to_wire(self, value):
        return value

    def take(self, d, name, where):
        return self.check(_typed(d, name, self.types, where), name, where)

    def check(self, value, name, where):
        return value


class Text(_Field):
    """A string of at most ``limit`` characters."""

    types = (str,)

    def __init__(self, limit=MAX_TEXT):
        self.limit = limit

    def fast_take(self, name):
        limit = self.limit

        def take(d):
            value = d.get(name)
            if type(value) is str and len(value) <= limit:
                return value
            raise _NotFast
        return take

    def check(self, value, name, where):
        if len(value) > self.limit:
            raise MalformedMessage(f"{where}: field {name!r} is longer than {self.limit} characters")
        return value


#: Worker names the coordinator gives its own evaluations: no message may carry them.
RESERVED_WORKERS = frozenset({"in-process", "coordinator"})
_WORKER_NAME = re.compile(rf"{KEY_CHUNK}{{1,{MAX_WORKER}}}")


class WorkerName(Text):
    """A worker's name: 1 to :data:`MAX_WORKER` letters, digits, ``_ . -`` (what a key chunk may hold, so that it
    never carries a line break or a key separator into logs and keys), and none of :data:`RESERVED_WORKERS`.
    """

    def __init__(self, optional=False):
        super().__init__(MAX_WORKER)
        self.optional = optional  # "" allowed (a field that defaults to another one)

    def fast_take(self, name):
        optional = self.optional

        def take(d):
            value = d.get(name)
            if type(value) is str and (_WORKER_NAME.fullmatch(value) and value not in RESERVED_WORKERS
                                       or optional and not value):
                return value
            raise _NotFast
        return take

    def check(self, value, name, where):
        value = super().check(value, name, where)
        if value or not self.optional:
            _check_worker_name(value, f"{where}: field {name!r}")
        return value


def _check_worker_name(value, where):
    if not _WORKER_NAME.fullmatch(value):
        raise MalformedMessage(f"{where} must be a worker name of 1 to {MAX_WORKER} letters, digits, '_', '.' or "
                               f"'-', got {value[:40]!r}")
    if value in RESERVED_WORKERS:
        raise MalformedMessage(f"{where}: the worker name {value!r} is reserved for the coordinator")

class Count(_Field):
    """An integer in [lo, hi]."""

    types = (int,)

    def __init__(self, hi=MAX_INT32, lo=0):
        self.lo, self.hi = lo, hi

    def to_wire(self, value):
        return int(value)

    def fast_take(self, name):
        lo, hi = self.lo, self.hi

        def take(d):
            value = d.get(name)
            if type(value) is int and lo <= value <= hi:  # type(True) is bool: no bool gets through
                return value
            raise _NotFast
        return take

    def check(self, value, name, where):
        if not self.lo <= value <= self.hi:
            raise MalformedMessage(f"{where}: field {name!r} must be in [{self.lo}, {self.hi}], got {_short(value)}")
        return value


class Number(_Field):
    """A finite number in [lo, hi], a float once decoded (msgpack may carry a whole number as an integer)."""

    types = (int, float)

    def __init__(self, lo=-math.inf, hi=math.inf):
        self.lo, self.hi = lo, hi

    def to_wire(self, value):
        return float(value)

    def fast_take(self, name):
        lo, hi, isfinite = self.lo, self.hi, math.isfinite

        def take(d):
            value = d.get(name)
            if type(value) is float or type(value) is int:
                value = float(value)
                if isfinite(value) and lo <= value <= hi:
                    return value
            raise _NotFast
        return take

    def check(self, value, name, where):
        value = float(value)
        if not math.isfinite(value):
            raise MalformedMessage(f"{where}: field {name!r} must be finite, got {value}")
        if not self.lo <= value <= self.hi:
            raise MalformedMessage(f"{where}: field {name!r} must be in [{self.lo}, {self.hi}], got {value}")
        return value


class Flag(_Field):
    """A boolean that travels only when true (absent means false): adding one to a message keeps the bytes of the
    messages that do not set it, and messages written before it existed decode.
    """

    types = (bool,)

    def put(self, out, name, value):
        if value:
            out[name] = True

    def fast_take(self, name):
        def take(d):
            value = d.get(name, False)
            if value is False or value is True:
                return value
            raise _NotFast
        return take

    def take(self, d, name, where):
        return _typed(d, name, self.types, where) if name in d else False


_HEX = re.compile(r"[0-9a-f]*")


class Token(_Field):
    """A lease token: :data:`TOKEN_HEX` lowercase hex characters."""

    types = (str,)

    def fast_take(self, name):
        match = _HEX.fullmatch

        def take(d):
            value = d.get(name)
            if type(value) is str and len(value) == TOKEN_HEX and match(value):
                return value
            raise _NotFast
        return take

    def check(self, value, name, where):
        if len(value) != TOKEN_HEX or not _HEX.fullmatch(value):
            raise MalformedMessage(f"{where}: field {name!r} must be {TOKEN_HEX} lowercase hex characters")
        return value


class Blob(_Field):
    """Bytes, ``lo`` to ``hi`` of them."""

    types = (bytes,)

    def __init__(self, lo=0, hi=MAX_MESSAGE_BYTES):
        self.lo, self.hi = lo, hi

    def check(self, value, name, where):
        if not self.lo <= len(value) <= self.hi:
            size = f"{self.lo}" if self.lo == self.hi else f"{self.lo} to {self.hi}"
            raise MalformedMessage(f"{where}: field {name!r} must be {size} bytes, got {len(value)}")
        return value


class Choice(_Field):
    """One value of a string enum; decoded into the enum member."""

    types = (str,)

    def __init__(self, enum_type):
        self.enum = enum_type
        self._members = {m.value: m for m in enum_type}

    def fast_take(self, name):
        members = self._members

        def take(d):
            value = d.get(name)
            if type(value) is str:
                member = members.get(value)
                if member is not None:
                    return member
            raise _NotFast
        return take

    def to_wire(self, value):
        return value.value if isinstance(value, enum.Enum) else value

    def check(self, value, name, where):
        member = self._members.get(value)
        if member is None:
            allowed = " or ".join(repr(m.value) for m in self.enum)
            raise MalformedMessage(f"{where}: field {name!r} must be {allowed}, got {_short(value)!r}")
        return member


class Weights(_Field):
    """A float64 vector: its length in ``n_weights`` (at most ``limit``), then its raw little-endian bytes."""

    types = (bytes,)
    extra_keys = ("n_weights",)

    def __init__(self, limit=1 << 20):
        self.length = Count(hi=limit)

    def fast_take(self, name):
        limit = self.length.hi

        def take(d):
            n, data = d.get("n_weights"), d.get(name)
            if type(n) is int and 0 <= n <= limit and type(data) is bytes and len(data) == 8 * n:
                return decode_weights(data, n)
            raise _NotFast
        return take

    def put(self, out, name, value):
        out["n_weights"] = int(len(value))
        out[name] = encode_weights(value)

    def take(self, d, name, where):
        n = self.length.take(d, "n_weights", where)
        data = _typed(d, name, self.types, where)
        if len(data) != 8 * n:
            raise MalformedMessage(f"{where}: field {name!r} must hold {n} float64 weights ({8 * n} bytes), "
                                   f"got {len(data)} bytes")
        return decode_weights(data, n)


class Spec(_Field):
    """A problem spec (a map), carried last in its message (a :class:`Task` alone; in a lease, the distinct specs
    travel once each in a table, see :class:`TaskBlocks`).
    """

    types = (dict,)
    late = True


class Arrays(_Field):
    """A map of at most :data:`MAX_TRAJECTORY_ARRAYS` named float64 arrays, each ``{"shape": [...], "data":
    little-endian bytes}`` on the wire (at most :data:`MAX_TRAJECTORY_NDIM` dimensions and
    :data:`MAX_TRAJECTORY_VALUES` values); optional on the wire (missing means none).
    """

    types = (dict,)

    def fast_take(self, name):
        def take(d):
            if name not in d:  # no trajectory: the usual result
                return {}
            raise _NotFast
        return take

    def to_wire(self, value):
        out = {}
        for key, values in value.items():
            a = np.ascontiguousarray(values, dtype="<f8")
            out[str(key)] = {"shape": list(a.shape), "data": a.tobytes()}
        return out

    def take(self, d, name, where):
        value = d.get(name, {})
        if not isinstance(value, dict) or len(value) > MAX_TRAJECTORY_ARRAYS:
            raise MalformedMessage(f"{where}: field {name!r} must be a map of at most {MAX_TRAJECTORY_ARRAYS} "
                                   "arrays")
        out = {}
        for key, entry in value.items():
            if not isinstance(key, str) or len(key) > MAX_ARRAY_NAME:
                raise MalformedMessage(f"{where}: {name} names must be strings of at most {MAX_ARRAY_NAME} "
                                       "characters")
            at = f"{where}, {name} {_short(key)!r}"
            if not isinstance(entry, dict):
                raise MalformedMessage(f"{at}: expected a map, got {type(entry).__name__}")
            shape = _typed(entry, "shape", (list,), at)
            if len(shape) > MAX_TRAJECTORY_NDIM or not all(
                    isinstance(n, int) and not isinstance(n, bool) and 0 <= n <= MAX_TRAJECTORY_VALUES for n in shape):
                raise MalformedMessage(f"{at}: shape must be at most {MAX_TRAJECTORY_NDIM} sizes in "
                                       f"[0, {MAX_TRAJECTORY_VALUES}]")
            size = math.prod(shape)
            if size > MAX_TRAJECTORY_VALUES:
                raise MalformedMessage(f"{at}: more than {MAX_TRAJECTORY_VALUES} values")
            data = _typed(entry, "data", (bytes,), at)
            if len(data) != 8 * size:
                raise MalformedMessage(f"{at}: expected {size} float64 values ({8 * size} bytes), got "
                                       f"{len(data)} bytes")
            out[key] = np.frombuffer(data, dtype="<f8").astype(np.float64).reshape(shape)
        return out


def _column(d, name, dtype, k, where, lo=None, hi=None):
    """Column ``name`` of map ``d``: ``k`` little-endian values of ``dtype`` as raw bytes, within [lo, hi]."""
    data = _typed(d, name, (bytes,), where)
    size = np.dtype(dtype).itemsize
    if len(data) != size * k:
        raise MalformedMessage(f"{where}: column {name!r} must hold {k} values ({size * k} bytes), got "
                               f"{len(data)} bytes")
    values = np.frombuffer(data, dtype=dtype)
    if lo is not None and k and (values.min() < lo or values.max() > hi):
        raise MalformedMessage(f"{where}: column {name!r} must be in [{lo}, {hi}]")
    return values


def _names(d, name, limit, rows, where):
    """A table of distinct strings (at most ``rows`` of at most ``limit`` characters)."""
    table = _typed(d, name, (list,), where)
    if len(table) > max(1, rows):
        raise MalformedMessage(f"{where}: table {name!r} has more than {max(1, rows)} entries")
    for text in table:
        if type(text) is not str or len(text) > limit:
            raise MalformedMessage(f"{where}: table {name!r} must hold strings of at most {limit} characters")
    return table


_ID_COLUMNS = ("run", "generation", "index", "attempt")


class TaskBlocks(_Field):
    """The tasks of a lease as columns: one block per (experiment, space, spec) with ``n_tasks`` rows, each
    identity field a column of little-endian int32 (``run``, ``generation``, ``index``, ``attempt``), the weights
    one float64 matrix (``n_tasks`` x ``n_weights``, row-major) and, when any task asks for it, ``trajectory`` a
    column of uint8 flags; each distinct spec once, in the table ``specs``. Decoded into :class:`Task` objects.

    Validation is per block and per column (not per task): shapes, bounds, the spec's space and weight count;
    rows with non-finite weights are invalid tasks.
    """

    types = (list,)
    tolerant = True  # decode_lease_tolerant turns unrunnable tasks into InvalidTask errors

    def __init__(self, specs, limit=MAX_TASKS):
        self.specs, self.limit = specs, limit
        self.extra_keys = (specs,)

    def put(self, out, name, value):
        """Write the tasks ``value`` (a list of :class:`Task`) as blocks, grouped by experiment, space and spec."""
        specs: dict = {}
        groups: dict = {}
        for t in value:
            specs.setdefault(t.spec_key, t.spec)
            # the weight count too: a block's weights are one matrix (a task of another length is another block)
            groups.setdefault((t.experiment, t.space, t.spec_key, len(t.weights)), []).append(t)
        out[self.specs] = specs
        out[name] = [self._block(experiment, space, spec_key, tasks)
                     for (experiment, space, spec_key, _), tasks in groups.items()]

    @staticmethod
    def _block(experiment, space, spec_key, tasks):
        block = {"experiment": experiment, "space": space, "spec_key": spec_key, "n_tasks": len(tasks),
                 "n_weights": len(tasks[0].weights)}
        for col in _ID_COLUMNS:
            block[col] = np.array([getattr(t, col) for t in tasks], dtype="<i4").tobytes()
        block["weights"] = np.ascontiguousarray(np.stack([np.asarray(t.weights) for t in tasks]), "<f8").tobytes()
        if any(t.trajectory for t in tasks):
            block["trajectory"] = np.array([bool(t.trajectory) for t in tasks], dtype="u1").tobytes()
        return block

    def take(self, d, name, where, errors=None):
        """The valid tasks of the blocks; invalid ones raise, or with ``errors`` (a list) are appended to it."""
        raw = _typed(d, name, self.types, where)
        specs = _typed(d, self.specs, (dict,), where)
        out, total = [], 0
        for b, block in enumerate(raw):
            at = f"{where}, block {b}"
            try:
                tasks, bad = self._take_block(block, specs, at)
            except ProtocolError as exc:
                if errors is None:
                    raise
                errors.append(exc if isinstance(exc, InvalidTask) else InvalidTask(str(exc),
                                                                                    **_block_identity(block)))
                continue
            total += len(tasks) + len(bad)
            if total > self.limit:
                raise MalformedMessage(f"{where}: more than {self.limit} tasks")
            if bad and errors is None:
                raise bad[0]
            out += tasks
            if errors is not None:
                errors += bad
        return out

    def _take_block(self, block, specs, at):
        """(valid tasks, invalid ones as InvalidTask) of one block; raises for a block that is not readable."""
        if not isinstance(block, dict):
            raise MalformedMessage(f"{at}: expected a map, got {type(block).__name__}")
        experiment = Text(MAX_NAME).take(block, "experiment", at)
        space = Text(MAX_NAME).take(block, "space", at)
        spec_key = Text(MAX_NAME).take(block, "spec_key", at)
        k = Count(self.limit, lo=1).take(block, "n_tasks", at)
        n = Count(1 << 20).take(block, "n_weights", at)
        ids = [_column(block, c, "<i4", k, at, 0, MAX_INT32).tolist() for c in _ID_COLUMNS]
        flags: np.ndarray = (_column(block, "trajectory", "u1", k, at, 0, 1) if "trajectory" in block
                             else np.zeros(k, dtype=np.uint8))
        if spec_key not in specs or not isinstance(specs[spec_key], dict):
            raise MalformedMessage(f"{at}: refers to an unknown spec")
        spec = specs[spec_key]
        data = _typed(block, "weights", (bytes,), at)
        identities = [(EpisodeKey(space, r, g, i), a) for r, g, i, a in zip(*ids)]

        def all_invalid(text, unsupported=False):
            return [], [InvalidTask(text, key, experiment, a, unsupported) for key, a in identities]

        if len(data) != 8 * k * n:
            return all_invalid(f"{at}: field 'weights' must hold {k} x {n} float64 weights ({8 * k * n} bytes), got "
                               f"{len(data)} bytes")
        mismatch = _spec_mismatch(spec, space, n)
        if mismatch:
            return all_invalid(*mismatch)
        W = np.frombuffer(data, dtype="<f8").reshape(k, n).astype(np.float64)
        finite = np.asarray(np.isfinite(W).all(axis=1))
        tasks, bad = [], []
        for row, ((key, attempt), ok, flag) in enumerate(zip(identities, finite.tolist(), flags.tolist())):
            if not ok:
                bad.append(InvalidTask(_non_finite(W[row]), key, experiment, attempt))
                continue
            task = Task(experiment, space, key.run, key.generation, key.index, attempt, spec, spec_key, W[row],
                        flag == 1)
            task.__dict__["_key"] = key
            tasks.append(task)
        return tasks, bad


def _non_finite(weights):
    """The error text of a weight vector with non-finite values."""
    return f"Non-finite weights ({int(np.sum(~np.isfinite(weights)))} of {len(weights)})"


def _spec_mismatch(spec, space, n):
    """Why tasks in ``space`` with ``n`` weights cannot run under ``spec``: None (they can) or (text, whether only
    this installation lacks the spec's problem).
    """
    from approxik.problems import ProblemNotInstalled, spec_n_weights

    if spec.get("space") != space:
        return f"Task space {_short(space)!r} does not match its spec's space {_short(spec.get('space'))!r}", False
    try:
        expected = spec_n_weights(spec)
    except ProblemNotInstalled as exc:
        return str(exc), True
    except ValueError as exc:
        return f"Invalid problem spec: {exc}", False
    if n != expected:
        return (f"Weight vector of length {n} does not match the problem ({spec.get('problem')}/{space} needs "
                f"{expected})"), False
    return None


def _block_identity(block):
    """What identifies the tasks of an unreadable block: its experiment, if readable (no single episode)."""
    experiment = block.get("experiment") if isinstance(block, dict) else None
    return {"experiment": experiment if isinstance(experiment, str) and len(experiment) <= MAX_NAME else None}


class ResultColumns(_Field):
    """The results of a batch as columns: ``n`` rows; experiment, space and worker as indices (little-endian
    int32) into the string tables ``experiments``, ``spaces`` and ``workers``; ``run``, ``generation``,
    ``index``, ``attempt`` int32; ``status`` uint8 (0 ok, 1 error, 2 unsupported, 3 released); ``reward`` and
    ``eval_seconds`` float64; only for the rows that have them, the error texts (``error_rows``, int32, and the
    list ``errors``) and the trajectories (``trajectory_rows`` and the list ``trajectories`` of :class:`Arrays`
    maps). Decoded into :class:`Result` objects.
    """

    types = (dict,)
    _STATUSES = (Status.OK, Status.ERROR, Status.UNSUPPORTED, Status.RELEASED)

    def __init__(self, limit=MAX_TASKS):
        self.limit = limit

    def put(self, out, name, value):
        """Write the results ``value`` (a list of :class:`Result`) as columns."""
        rows: dict = {"n": len(value)}
        cols = list(zip(*[(r.experiment, r.space, r.worker, r.run, r.generation, r.index, r.attempt, r.status,
                           r.reward, r.eval_seconds) for r in value])) or [()] * 10
        for col, table, names in zip(("experiment", "space", "worker"), ("experiments", "spaces", "workers"), cols):
            index = {text: i for i, text in enumerate(dict.fromkeys(names))}
            rows[table] = list(index)
            rows[col] = np.array([index[text] for text in names], dtype="<i4").tobytes()
        for col, values in zip(_ID_COLUMNS, cols[3:7]):
            rows[col] = np.array(values, dtype="<i4").tobytes()
        codes = {status: code for code, status in enumerate(self._STATUSES)}
        rows["status"] = np.array([codes[status] for status in cols[7]], dtype="u1").tobytes()
        rows["reward"] = np.array(cols[8], dtype="<f8").tobytes()
        rows["eval_seconds"] = np.array(cols[9], dtype="<f8").tobytes()
        for rows_name, values_name, wire_form, attr in (("error_rows", "errors", str, "error"),
                                                        ("trajectory_rows", "trajectories", Arrays().to_wire,
                                                         "trajectory")):
            which = [i for i, r in enumerate(value) if getattr(r, attr)]
            if which:
                rows[rows_name] = np.array(which, dtype="<i4").tobytes()
                rows[values_name] = [wire_form(getattr(value[i], attr)) for i in which]
        out[name] = rows

    def take(self, d, name, where):
        """The results of the columns, every column checked at once."""
        rows = _typed(d, name, self.types, where)
        at = f"{where}, {name}"
        k = Count(self.limit).take(rows, "n", at)
        tables = {t: _names(rows, t, MAX_WORKER if t == "workers" else MAX_NAME, k, at)
                  for t in ("experiments", "spaces", "workers")}
        for worker in tables["workers"]:
            _check_worker_name(worker, f"{at}: table 'workers'")
        refs = {col: _column(rows, col, "<i4", k, at, 0, max(0, len(tables[table]) - 1)).tolist()
                for col, table in (("experiment", "experiments"), ("space", "spaces"), ("worker", "workers"))}
        if k and any(not tables[t] for t in tables):
            raise MalformedMessage(f"{at}: empty name table for {k} rows")
        ids = [_column(rows, c, "<i4", k, at, 0, MAX_INT32).tolist() for c in _ID_COLUMNS]
        status = _column(rows, "status", "u1", k, at, 0, len(self._STATUSES) - 1).tolist()
        reward = _column(rows, "reward", "<f8", k, at)
        seconds = _column(rows, "eval_seconds", "<f8", k, at)
        if not np.isfinite(reward).all():
            raise MalformedMessage(f"{at}: column 'reward' must be finite")
        if not (np.isfinite(seconds).all() and (k == 0 or (seconds.min() >= 0.0 and seconds.max() <= 1e7))):
            raise MalformedMessage(f"{at}: column 'eval_seconds' must be finite, in [0.0, 10000000.0]")
        errors = self._by_row(rows, "error_rows", "errors", k, at)
        for text in errors.values():
            if type(text) is not str or len(text) > MAX_TEXT:
                raise MalformedMessage(f"{at}: errors must be strings of at most {MAX_TEXT} characters")
        trajectories = {i: Arrays().take({"t": v}, "t", f"{at}, row {i}")
                        for i, v in self._by_row(rows, "trajectory_rows", "trajectories", k, at).items()}
        experiments, spaces, workers = tables["experiments"], tables["spaces"], tables["workers"]
        statuses = self._STATUSES
        out = []
        for i, (e, sp, w, run, gen, idx, att, st, rew, sec) in enumerate(zip(
                refs["experiment"], refs["space"], refs["worker"], *ids, status, reward.tolist(), seconds.tolist())):
            r = Result(experiments[e], spaces[sp], run, gen, idx, att, statuses[st], rew, errors.get(i, ""),
                       workers[w], sec, trajectories.get(i, {}))
            r.__dict__["_key"] = EpisodeKey(r.space, run, gen, idx)  # every receiver asks for it
            out.append(r)
        return out

    @staticmethod
    def _by_row(rows, rows_name, values_name, k, at):
        """Optional values of some rows: distinct increasing row numbers in column ``rows_name``, their values in
        the list ``values_name`` (both absent: none). Returns {row: value}.
        """
        if rows_name not in rows and values_name not in rows:
            return {}
        values = _typed(rows, values_name, (list,), at)
        if len(values) > k:
            raise MalformedMessage(f"{at}: {values_name!r} has more than {k} entries")
        which = _column(rows, rows_name, "<i4", len(values), at, 0, max(0, k - 1)).tolist()
        if any(b <= a for a, b in zip(which, which[1:])):
            raise MalformedMessage(f"{at}: {rows_name!r} must be increasing row numbers")
        return dict(zip(which, values))


def wire(kind, *, default=dataclasses.MISSING, default_factory=dataclasses.MISSING):
    """A dataclass field that travels as ``kind``; ``default`` and ``default_factory`` as for
    :func:`dataclasses.field`.
    """
    return dataclasses.field(metadata={"wire": kind}, default=default, default_factory=default_factory)


_CLASSES: dict = {}  # Kind -> message class


@dataclass_transform(field_specifiers=(wire,))
def message(kind):
    """Class decorator: a dataclass whose fields are all declared with :func:`wire` becomes the message ``kind``."""

    def register(cls):
        cls = dataclass(cls)
        fields = [(f.name, f.metadata["wire"]) for f in dataclasses.fields(cls)]
        # written in declaration order, late fields last (sorted() is stable)
        cls._wire_fields = tuple(sorted(fields, key=lambda nf: nf[1].late))
        # per field: its kind, its fast reader, and its wire conversion when it is written by the plain put
        # (None: the kind writes itself, e.g. a flag only when set or the weights with their length)
        cls._wire_plan = tuple((name, kind, kind.fast_take(name),
                                kind.to_wire if type(kind).put is _Field.put else None)
                               for name, kind in cls._wire_fields)
        cls._known_keys = frozenset([name for name, _ in cls._wire_fields] + ["v", "kind"]
                                    + [k for _, kind in cls._wire_fields for k in kind.extra_keys])
        cls._kind = Kind(kind)
        _CLASSES[cls._kind] = cls
        return cls

    return register


def _put_fields(msg, out):
    for name, kind, _, wire_form in type(msg)._wire_plan:
        if wire_form is None:
            kind.put(out, name, getattr(msg, name))
        else:
            out[name] = wire_form(getattr(msg, name))
    return out


def _take_fields(cls, d, where, errors=None):
    if not isinstance(d, dict):
        raise MalformedMessage(f"{where}: expected a map, got {type(d).__name__}")
    known = cls._known_keys
    if len(d) > len(known) or not known.issuperset(d):
        unknown = sorted(_short(k) for k in d if k not in known)[:5]
        raise MalformedMessage(f"{where}: unknown field(s) {unknown}")
    values = {}
    for name, kind, fast, _ in cls._wire_plan:
        if fast is not None:
            try:
                values[name] = fast(d)
                continue
            except _NotFast:  # not the common case: the full check takes it or names what is wrong
                pass
        if errors is not None and getattr(kind, "tolerant", False):
            values[name] = kind.take(d, name, where, errors)
        else:
            values[name] = kind.take(d, name, where)
    msg = cls(**values)
    check = getattr(msg, "check", None)
    if check is not None:
        check()
    return msg


# --- the messages ----------------------------------------------------------------------------------------------------
@dataclass_transform(field_specifiers=(wire,))
def _fields(cls):
    """A dataclass of :func:`wire` fields that is not a message itself (a base of messages)."""
    return dataclass(cls)


@_fields
class _Attempt:
    """The fields a task and its result begin with: which attempt at which episode of which experiment."""

    experiment: str = wire(Text(MAX_NAME))
    space: str = wire(Text(MAX_NAME))
    run: int = wire(Count())
    generation: int = wire(Count())
    index: int = wire(Count())
    attempt: int = wire(Count())

    @property
    def key(self):
        """The :class:`EpisodeKey` of this task, or of the task this result answers (the attempt is not part of it)."""
        # kept once made: the scheduler asks several times per task, and the fields it names never change
        # (functools.cached_property would cost more than it saves: it takes a lock)
        key = self.__dict__.get("_key")
        if key is None:
            key = self.__dict__["_key"] = EpisodeKey(self.space, self.run, self.generation, self.index)
        return key


@message(Kind.TASK)
class Task(_Attempt):
    """One episode to evaluate: candidate ``index`` of ``generation`` of CMA-ES run ``run`` in ``space``.

    ``spec`` is the complete problem spec (see :func:`approxik.problem_from_spec`); ``spec_key`` a short digest of
    it that workers use to cache built problems. ``trajectory`` asks the worker to return what the recording of a
    best episode shows (see :meth:`approxik.Problem.trajectory`) with the result; it is on the wire only when set.
    """

    spec: dict = wire(Spec())
    spec_key: str = wire(Text(MAX_NAME))
    weights: np.ndarray = wire(Weights())
    trajectory: bool = wire(Flag(), default=False)

    def check(self):
        """Semantic checks of a decoded task against its problem (needs no problem to be built).

        Raises
        ------
        InvalidTask
        """
        def invalid(text, unsupported=False):
            return InvalidTask(text, self.key, self.experiment, self.attempt, unsupported)

        mismatch = _spec_mismatch(self.spec, self.space, len(self.weights))
        if mismatch:
            raise invalid(*mismatch)
        if not np.isfinite(self.weights).all():
            raise invalid(_non_finite(self.weights))


@message(Kind.LEASE)
class Lease:
    """Tasks leased to one worker until ``deadline_s`` seconds from now.

    ``token`` is an unguessable secret of this lease; the coordinator accepts a result only in a
    :class:`ResultBatch` that carries the token of the lease holding that task.
    """

    lease_id: int = wire(Count(MAX_INT63))
    deadline_s: float = wire(Number(0.0, MAX_LEASE_SECONDS))
    tasks: list = wire(TaskBlocks(specs="specs"))
    token: str = wire(Token(), default="")


@message(Kind.WAIT)
class Wait:
    """No work now; ask again after ``retry_s`` seconds."""

    retry_s: float = wire(Number(0.0, MAX_WAIT_SECONDS))


@message(Kind.REQUEST)
class WorkRequest:
    """A free worker asks for work. ``seconds_per_task`` is its recent average (0 when unknown); ``alive`` the last
    chunk of its liveliness token (``""``: its name), by which the coordinator notices that it is gone;
    ``at_once``: answer with a wait at once when there is no work, instead of holding the request until there is
    (the worker has other coordinator sessions to ask).
    """

    worker: str = wire(WorkerName())
    max_tasks: int = wire(Count(MAX_TASKS, lo=1), default=64)
    seconds_per_task: float = wire(Number(0.0, 3600.0), default=0.0)
    alive: str = wire(WorkerName(optional=True), default="")
    at_once: bool = wire(Flag(), default=False)


@message(Kind.RESULT)
class Result(_Attempt):
    """The outcome of one task. ``trajectory`` holds the arrays of :meth:`approxik.Problem.trajectory` (name -> float64
    array) when the task asked for them, else nothing.

    ``reward`` is finite for every status (0 for an error result).
    """

    status: Status = wire(Choice(Status))
    reward: float = wire(Number())
    error: str = wire(Text())
    worker: str = wire(WorkerName())
    eval_seconds: float = wire(Number(0.0, 1e7))
    trajectory: dict = wire(Arrays(), default_factory=dict)


@message(Kind.RESULTS)
class ResultBatch:
    """The results of one lease, authenticated by the lease's ``token``."""

    worker: str = wire(WorkerName())
    lease_id: int = wire(Count(MAX_INT63))
    results: list = wire(ResultColumns())
    token: str = wire(Token(), default="")


@message(Kind.ACK)
class Ack:
    """The coordinator's answer to a :class:`ResultBatch`: results accepted, already known, and refused (not
    from the holder of the lease that contains the task).
    """

    accepted: int = wire(Count(MAX_INT63))
    duplicates: int = wire(Count(MAX_INT63))
    rejected: int = wire(Count(MAX_INT63), default=0)


@message(Kind.SEALED)
class Sealed:
    """Another message (``body``, its encoded bytes) authenticated by a key only its sender and receiver know: a
    worker's credential (see :mod:`protocol.auth`). ``identity`` is the worker's (the sender of a request, the
    addressee of a reply), ``nonce`` the request's random number (a reply repeats it), ``time`` the sender's clock
    (Unix seconds) and ``mac`` the HMAC-SHA256 over all of them.
    """

    identity: str = wire(WorkerName())
    nonce: bytes = wire(Blob(NONCE_BYTES, NONCE_BYTES))
    time: float = wire(Number(0.0, 1e11))
    body: bytes = wire(Blob())
    mac: bytes = wire(Blob(MAC_BYTES, MAC_BYTES))


# --- encoding and decoding -------------------------------------------------------------------------------------------
def encode(message):
    """Msgpack bytes of a message dataclass (not validated: decoding checks)."""
    kind = getattr(type(message), "_kind", None)
    if kind is None or _CLASSES.get(kind) is not type(message):
        raise TypeError(f"Not a protocol message: {type(message).__name__}")
    return msgpack.packb(_put_fields(message, {"v": PROTOCOL_VERSION, "kind": kind.value}), use_bin_type=True)


def _check_depth(obj, where="message"):
    """Refuse maps and lists nested deeper than MAX_DEPTH (iteratively: no recursion on hostile input)."""
    # msgpack map keys are never containers (a list is unhashable), so only values are walked
    stack = [(obj, 1)]
    while stack:
        value, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise MalformedMessage(f"{where}: nested deeper than {MAX_DEPTH} levels")
        for v in (value.values() if type(value) is dict else value):
            if type(v) is dict or type(v) is list:
                stack.append((v, depth + 1))


class _OverBudget(Exception):
    """A message with more elements than :data:`MAX_ELEMENTS`."""


def _unpack(data):
    """msgpack-decode a payload within the size, length and depth limits."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MalformedMessage(f"Expected message bytes, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise MalformedMessage(f"Message of {len(data)} bytes is larger than the limit of {MAX_MESSAGE_BYTES}")
    budget = [MAX_ELEMENTS]

    def counted(container):  # called for every array and map as it is decoded: the work stays bounded
        budget[0] -= len(container) + 1
        if budget[0] < 0:
            raise _OverBudget
        return container

    try:
        d = msgpack.unpackb(bytes(data), raw=False, strict_map_key=False, max_str_len=MAX_MESSAGE_BYTES,
                            max_bin_len=MAX_MESSAGE_BYTES, max_array_len=MAX_TASKS, max_map_len=MAX_TASKS,
                            max_ext_len=0, list_hook=counted, object_hook=counted)
    except _OverBudget:
        raise MalformedMessage(f"Message of more than {MAX_ELEMENTS} array elements and map entries") from None
    except Exception as exc:  # msgpack raises several unrelated exception types
        raise MalformedMessage(f"Not a msgpack message ({type(exc).__name__})") from None
    if not isinstance(d, dict):
        raise MalformedMessage(f"Expected a msgpack map, got {type(d).__name__}")
    _check_depth(d)
    if d.get("v") != PROTOCOL_VERSION:
        raise VersionMismatch(f"Protocol version {_short(d.get('v'))}, expected {PROTOCOL_VERSION}")
    return d


def _class_of(d):
    kind = d.get("kind")
    try:
        return _CLASSES[Kind(kind)]
    except (ValueError, TypeError):  # not a kind, or not even hashable
        raise MalformedMessage(f"Unknown message kind {_short(kind)!r}") from None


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
        d = _unpack(data)
        cls = _class_of(d)
        msg = _take_fields(cls, d, f"{cls._kind.value} message")
    except ProtocolError:
        raise
    except Exception as exc:  # a case the checks missed: still only a ProtocolError leaves decode()
        raise MalformedMessage(f"Malformed message ({type(exc).__name__})") from None
    if expect is not None and not isinstance(msg, expect):
        names = expect.__name__ if isinstance(expect, type) else " or ".join(t.__name__ for t in expect)
        raise MalformedMessage(f"Expected a {names} message, got {type(msg).__name__}")
    return msg


def decode_lease_tolerant(data):
    """Decode a lease, turning each task that cannot be run into an :class:`InvalidTask` instead of failing.

    Returns
    -------
    message : Lease or other message
        The lease with its valid tasks (any other message is decoded as by :func:`decode`).
    errors : list of InvalidTask
        One per task left out, with the task's identity as far as readable (``key``, ``experiment``,
        ``attempt``), so that the worker can answer it with an error result.

    Raises
    ------
    ProtocolError
        The message is not readable at all, or the lease's own fields are invalid.
    """
    errors: list = []
    try:
        d = _unpack(data)
        if _class_of(d) is not Lease:
            return decode(data), []
        message = _take_fields(Lease, d, "lease message", errors)
    except ProtocolError:
        raise
    except Exception as exc:
        raise MalformedMessage(f"Malformed lease ({type(exc).__name__})") from None
    return message, errors
