"""Crash-safe files: an append-only journal of completed generations and atomic whole-file writes.

The journal starts with a header record (the experiment's configuration and id) followed by one record per
completed generation. Every record is framed as ``magic (4 bytes) | length (4 bytes, LE) | crc32 (4 bytes, LE) |
msgpack payload`` and flushed at once, so a crash of the process can only leave a torn last record, which reading
ignores and appending truncates. ``fsync`` (protection against a crash of the machine) runs at most every
``fsync_interval`` seconds and on close.
"""
import os
import struct
import tempfile
import time
import zlib

import msgpack

__all__ = ["Journal", "atomic_write", "read_journal"]

_MAGIC = b"AXJ1"
_HEADER = struct.Struct("<4sII")


def _file_mode():
    """The mode ``open()`` gives new files under the current umask (0644 with the usual 022)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def atomic_write(path, data):
    """Write ``data`` (bytes or str) to ``path`` atomically: a temporary file in the same folder, fsync, rename.

    The file gets the mode of any new file (0644 with the usual umask), not the temporary file's private 0600, so
    that results written in a container are readable from the host.
    """
    if isinstance(data, str):
        data = data.encode()
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=folder)
    try:
        os.fchmod(fd, _FILE_MODE)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


_FILE_MODE = _file_mode()


def read_journal(path):
    """Records of a journal file and the byte offset where the valid part ends."""
    records = []
    with open(path, "rb") as f:
        data = f.read()
    pos = 0
    while pos + _HEADER.size <= len(data):
        magic, length, crc = _HEADER.unpack_from(data, pos)
        start = pos + _HEADER.size
        payload = data[start:start + length]
        if magic != _MAGIC or len(payload) != length or zlib.crc32(payload) != crc:
            break
        records.append(msgpack.unpackb(payload, raw=False, strict_map_key=False))
        pos = start + length
    return records, pos


class Journal:
    """Append-only record file (see the module docstring)."""

    def __init__(self, path, valid_length=None, fsync_interval=1.0):
        self.path = path
        self.fsync_interval = fsync_interval
        self._last_sync = 0.0
        if valid_length is not None and os.path.exists(path) and os.path.getsize(path) > valid_length:
            with open(path, "r+b") as f:  # drop a torn last record before appending
                f.truncate(valid_length)
        self._f = open(path, "ab")

    def append(self, record):
        payload = msgpack.packb(record, use_bin_type=True)
        self._f.write(_HEADER.pack(_MAGIC, len(payload), zlib.crc32(payload)) + payload)
        self._f.flush()
        now = time.monotonic()
        if now - self._last_sync >= self.fsync_interval:
            os.fsync(self._f.fileno())
            self._last_sync = now

    def close(self):
        if not self._f.closed:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
