"""Crash-safe files: an append-only journal of completed generations and atomic whole-file writes.

The journal starts with a header record (the experiment's configuration and id) followed by one record per
completed generation. Every record is framed as ``magic (4 bytes) | length (4 bytes, LE) | crc32 (4 bytes, LE) |
msgpack payload`` and flushed at once, so a crash of the process can only leave a torn last record, which reading
ignores and appending truncates. ``fsync`` (protection against a crash of the machine) runs at most every
``fsync_interval`` seconds and on close.
"""
import os
import shutil
import struct
import tempfile
import time
import zlib

import msgpack

__all__ = [
    "DiskError",
    "Journal",
    "JournalDamaged",
    "JournalUnrepairable",
    "atomic_write",
    "read_journal",
    "repair_journal",
    "scan_journal",
]


class DiskError(OSError):
    """Writing an output or the journal failed (disk full, read-only, gone); the message names the file."""


class JournalDamaged(ValueError):
    """A record before the end of the journal is damaged (not a torn last record): resuming would drop intact
    records after it.
    """

    def __init__(self, path, offset, intact_after, complete_last=False):
        self.path, self.offset, self.intact_after = path, offset, intact_after
        if complete_last:  # a write cut short leaves a short record; this one has its full length
            what = ("its last record is complete but its checksum does not match, so it was damaged after it was "
                    "written (not a torn write)")
        else:
            what = (f"{intact_after} intact record(s) follow the damaged one, so this is not a torn last record. "
                    "Resuming would lose them")
        super().__init__(f"{path} is damaged at byte {offset}: {what}; pass --repair-journal to keep a copy of the "
                         "file and continue from the last record before the damage")


class JournalUnrepairable(ValueError):
    """A journal whose header record is damaged: nothing can be kept, and nothing was changed."""

_MAGIC = b"AXJ1"
_HEADER = struct.Struct("<4sII")


#: Modes of what the coordinator writes, whatever the umask: results readable by everyone (also from outside a
#: container), folders listable, the journal (it holds the experiment's verification secret) its owner's only.
FILE_MODE = 0o644
FOLDER_MODE = 0o755
PRIVATE_MODE = 0o600


def atomic_write(path, data, mode=FILE_MODE):
    """Write ``data`` (bytes or str) to ``path`` atomically: a temporary file in the same folder, fsync, rename.

    The file gets ``mode`` (default 0644, whatever the umask), not the temporary file's private 0600, so that
    results written in a container are readable from the host. A symbolic link at ``path`` is replaced, never
    followed.
    """
    if isinstance(data, str):
        data = data.encode()
    folder = os.path.dirname(os.path.abspath(path))
    try:
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=folder)
    except OSError as exc:
        raise DiskError(exc.errno, f"cannot write {path}: {exc.strerror or exc}") from exc
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError) and not isinstance(exc, DiskError):
            raise DiskError(exc.errno, f"cannot write {path}: {exc.strerror or exc}") from exc
        raise


def _frame_at(data, pos):
    """The payload of a valid record at ``pos`` (None if there is none) and the offset after it."""
    if pos + _HEADER.size > len(data):
        return None, pos
    magic, length, crc = _HEADER.unpack_from(data, pos)
    start = pos + _HEADER.size
    payload = data[start:start + length]
    if magic != _MAGIC or len(payload) != length or zlib.crc32(payload) != crc:
        return None, pos
    return payload, start + length


def _scan(path):
    """(records of the valid prefix, the file's bytes, end of the valid prefix, valid records after it)."""
    records = []
    with open(path, "rb") as f:
        data = f.read()
    pos = 0
    while True:
        payload, end = _frame_at(data, pos)
        if payload is None:
            break
        try:
            records.append(msgpack.unpackb(payload, raw=False, strict_map_key=False))
        except Exception:  # a frame with a valid checksum but no record in it: treat as damage
            break
        pos = end
    intact = 0
    k = data.find(_MAGIC, pos + 1)
    while k != -1:
        payload, end = _frame_at(data, k)
        if payload is not None:
            intact += 1
            k = data.find(_MAGIC, end)
        else:
            k = data.find(_MAGIC, k + 1)
    return records, data, pos, intact


def scan_journal(path):
    """Read a journal: (records, valid_length, intact_after).

    ``valid_length`` is where the valid prefix ends; ``intact_after`` counts the valid records found after it (0
    for a clean file or a torn last record, > 0 when a record in the middle is damaged).
    """
    records, _, pos, intact = _scan(path)
    return records, pos, intact


def _complete_but_damaged(data, pos):
    """Whether the bytes at ``pos`` are a whole record (its declared length is all there) that does not check out:
    damage, not a write that a crash cut short.
    """
    if pos + _HEADER.size > len(data):
        return False
    magic, length, _ = _HEADER.unpack_from(data, pos)
    return magic == _MAGIC and pos + _HEADER.size + length == len(data)


def read_journal(path):
    """Records of a journal file and the byte offset where the valid part ends.

    A torn last record (a crash while appending: shorter than its declared length) is ignored; a damaged record
    with intact records after it, or a complete last record whose checksum does not match, raises
    :class:`JournalDamaged`.
    """
    records, data, pos, intact = _scan(path)
    if intact:
        raise JournalDamaged(path, pos, intact)
    if _complete_but_damaged(data, pos):
        raise JournalDamaged(path, pos, 0, complete_last=True)
    return records, pos


def repair_journal(path):
    """Keep a copy of a damaged journal (``<path>.damaged-<n>``) and cut it back to its valid prefix.

    Returns (records, valid_length, copy path). Raises :class:`JournalUnrepairable`, changing nothing, when the
    header record itself is damaged (cutting back would leave an empty file).
    """
    records, pos, _ = scan_journal(path)
    if not records or not records[0].get("header"):
        raise JournalUnrepairable(f"{path} cannot be repaired: its header record (the experiment's options) is "
                                  "damaged, so no record can be kept. The file is left as it is; start the "
                                  "experiment again with another --out")
    n = 1
    while os.path.exists(f"{path}.damaged-{n}"):
        n += 1
    copy = f"{path}.damaged-{n}"
    shutil.copy2(path, copy)
    with open(path, "r+b") as f:
        f.truncate(pos)
    return records, pos, copy


class Journal:
    """Append-only record file (see the module docstring)."""

    def __init__(self, path, valid_length=None, fsync_interval=1.0):
        self.path = path
        self.fsync_interval = fsync_interval
        self._last_sync = 0.0
        if valid_length is not None and os.path.exists(path) and os.path.getsize(path) > valid_length:
            with open(path, "r+b") as f:  # drop a torn last record before appending
                f.truncate(valid_length)
        # the journal holds the verification secret: its owner's only (also a journal of an earlier version)
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW, PRIVATE_MODE)
        os.fchmod(fd, PRIVATE_MODE)
        self._f = os.fdopen(fd, "ab")

    def append(self, record):
        """Append one record (flushed at once); raises :class:`DiskError` naming the file when writing fails."""
        payload = msgpack.packb(record, use_bin_type=True)
        try:
            self._f.write(_HEADER.pack(_MAGIC, len(payload), zlib.crc32(payload)) + payload)
            self._f.flush()
            now = time.monotonic()
            if now - self._last_sync >= self.fsync_interval:
                os.fsync(self._f.fileno())
                self._last_sync = now
        except OSError as exc:
            raise DiskError(exc.errno, f"cannot write the journal {self.path}: {exc.strerror or exc}") from exc

    def close(self):
        """Flush and close the file (idempotent)."""
        if not self._f.closed:
            try:
                self._f.flush()
                os.fsync(self._f.fileno())
            except OSError:  # already reported by append; what reached the file stays valid
                pass
            finally:
                try:
                    self._f.close()
                except OSError:
                    pass
