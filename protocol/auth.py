"""Authenticated identities: a cluster key the coordinator keeps, one credential per worker.

The **cluster key** is 32 random bytes. The **credential** of a worker identity ``I`` is ``I`` with the key
``K_I = HMAC-SHA256(cluster key, "approxik worker" || I)``; the coordinator derives it from the cluster key, so it
needs no table of workers, and a worker holds only its own. A worker wraps each request in a :class:`protocol.Sealed`
message (its identity, a fresh random nonce, its clock, the request's bytes, the MAC under ``K_I``); the
coordinator opens it, which proves who sent it, and answers with a reply sealed under the same key that repeats the
request's nonce, which proves to the worker that the reply comes from a holder of the cluster key and answers this
very request. So:

* identities cannot be made up: a name in a message is a label, the identity is the credential's;
* a worker follows only coordinators that hold the cluster key (an impostor's replies do not open);
* a sealed request is taken once (the coordinator remembers its nonce while its clock is within
  :attr:`Keyring.window_s` of the coordinator's, and refuses requests whose clock is further off than that).

Files: :func:`write_cluster_key` writes a key file (64 hex digits, mode 0600), :func:`read_cluster_key` reads one;
a credential travels as the text ``identity:hexkey`` (:meth:`Credential.text`, :func:`read_credential`), e.g. in
the environment variable ``APPROXIK_CREDENTIAL``.
"""
from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import struct
import time as _time
from collections import deque
from dataclasses import dataclass

from .messages import NONCE_BYTES, MalformedMessage, ProtocolError, Sealed, _check_worker_name, decode, encode

__all__ = ["AuthenticationError", "Credential", "Keyring", "hello_proof", "new_cluster_key", "open_reply",
           "read_cluster_key", "read_credential", "seal_request", "write_cluster_key", "write_credential",
           "write_private"]

KEY_BYTES = 32


class AuthenticationError(ProtocolError):
    """A sealed message that does not open: another key, altered bytes, a replay, or a clock too far off."""


def new_cluster_key() -> bytes:
    """32 random bytes."""
    return secrets.token_bytes(KEY_BYTES)


def write_cluster_key(path, key=None) -> bytes:
    """Write ``key`` (default: a new one) to ``path`` as 64 hex digits, readable by its owner only; returns it.
    Refuses to overwrite an existing file.
    """
    key = new_cluster_key() if key is None else bytes(key)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    return key


def _hex_key(text, where):
    text = text.strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != KEY_BYTES:
        raise ValueError(f"{where}: expected {2 * KEY_BYTES} hex digits")
    return key


def read_cluster_key(path) -> bytes:
    """The cluster key in the file ``path`` (ValueError naming the file when it is not one)."""
    try:
        with open(path) as f:
            return _hex_key(f.read(4096), f"cluster key file {path}")
    except OSError as exc:
        raise ValueError(f"cannot read the cluster key file {path}: {exc.strerror}") from None


def _derive(cluster_key, identity):
    return hmac.new(cluster_key, b"approxik worker\0" + identity.encode(), hashlib.sha256).digest()


@dataclass(frozen=True)
class Credential:
    """A worker's identity and key (see the module docstring)."""

    identity: str
    key: bytes

    def __post_init__(self):
        try:
            _check_worker_name(self.identity, "a credential's identity")
        except MalformedMessage as exc:
            raise ValueError(str(exc)) from None
        if len(self.key) != KEY_BYTES:
            raise ValueError(f"a credential's key must be {KEY_BYTES} bytes, got {len(self.key)}")

    def __repr__(self):  # never the key in a log or a traceback
        return f"Credential({self.identity!r})"

    @classmethod
    def issue(cls, cluster_key, identity):
        """The credential of ``identity`` under ``cluster_key``."""
        return cls(identity, _derive(cluster_key, identity))

    @classmethod
    def parse(cls, text, where="credential"):
        """A credential from its text ``identity:hexkey``."""
        identity, sep, key = str(text).strip().rpartition(":")
        if not sep:
            raise ValueError(f"{where}: expected 'identity:{2 * KEY_BYTES} hex digits'")
        return cls(identity, _hex_key(key, where))

    def text(self):
        """``identity:hexkey``."""
        return f"{self.identity}:{self.key.hex()}"


def write_private(path, text):
    """Write ``text`` to ``path`` readable by its owner only (0600), atomically, never through a symlink."""
    tmp = f"{path}.tmp-{os.getpid()}"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_NOFOLLOW", 0), 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def write_credential(path, credential):
    """Write ``credential`` to the file ``path`` (its text, mode 0600; see :func:`read_credential`)."""
    write_private(path, credential.text() + "\n")


def read_credential(path):
    """The credential in the file ``path`` (its text, see :meth:`Credential.parse`)."""
    try:
        with open(path) as f:
            return Credential.parse(f.read(4096), f"credential file {path}")
    except OSError as exc:
        raise ValueError(f"cannot read the credential file {path}: {exc.strerror}") from None


def _mac(key, domain, identity, nonce, time, body):
    h = hmac.new(key, domain, hashlib.sha256)
    ident = identity.encode()
    h.update(struct.pack("<H", len(ident)) + ident + nonce + struct.pack("<d", time))
    h.update(body)
    return h.digest()


def seal_request(credential, message, now=None):
    """``message`` (a protocol message) sealed by ``credential``: (sealed bytes, the nonce the reply repeats)."""
    nonce = secrets.token_bytes(NONCE_BYTES)
    t = _time.time() if now is None else float(now)
    body = encode(message)
    mac = _mac(credential.key, b"request", credential.identity, nonce, t, body)
    return encode(Sealed(credential.identity, nonce, t, body, mac)), nonce


def open_reply(credential, nonce, data):
    """The message bytes of a reply to the request sealed with ``nonce``; :class:`AuthenticationError` unless a
    holder of the cluster key sealed it for this credential and this request.
    """
    sealed = decode(data, expect=Sealed)
    mac = _mac(credential.key, b"reply", sealed.identity, sealed.nonce, sealed.time, sealed.body)
    if (sealed.identity != credential.identity or not hmac.compare_digest(sealed.nonce, nonce)
            or not hmac.compare_digest(mac, sealed.mac)):
        raise AuthenticationError("a reply not sealed by the coordinator for this request")
    return sealed.body


def hello_proof(cluster_key, nonce, zid):
    """A coordinator's proof that it holds ``cluster_key``: its answer to the challenge ``nonce`` (bytes), bound to
    its Zenoh session id ``zid``.
    """
    return hmac.new(cluster_key, b"approxik coordinator\0" + bytes(nonce) + str(zid).encode(), hashlib.sha256).digest()


class Keyring:
    """The coordinator's side: opens sealed requests and seals replies.

    Parameters
    ----------
    cluster_key : bytes
    window_s : float
        A request whose clock differs from the coordinator's by more than this [s] is refused; nonces are
        remembered this long, so a request is taken once.
    """

    def __init__(self, cluster_key, window_s=120.0):
        if len(cluster_key) != KEY_BYTES:
            raise ValueError(f"Expected a cluster key of {KEY_BYTES} bytes, got {len(cluster_key)}")
        self.cluster_key = bytes(cluster_key)
        self.window_s = float(window_s)
        self._keys = {}  # identity -> its key (derived once)
        # the nonces of requests that could still be taken (their clock within the window), oldest first
        self._seen = set()
        self._expiry: deque = deque()  # (time its request stops being acceptable, nonce), in arrival order

    def __repr__(self):
        return "Keyring(...)"

    def key_of(self, identity):
        """The key of the credential of ``identity``."""
        key = self._keys.get(identity)
        if key is None:
            if len(self._keys) > 100_000:  # only authenticated identities get here; still, bounded
                self._keys.clear()
            key = self._keys[identity] = _derive(self.cluster_key, identity)
        return key

    def credential(self, identity):
        """The credential of ``identity`` (for a worker this coordinator starts itself)."""
        return Credential(identity, self.key_of(identity))

    def open_request(self, sealed, now=None):
        """The authenticated identity and the message bytes of a decoded :class:`protocol.Sealed` request.

        Raises
        ------
        AuthenticationError
        """
        now = _time.time() if now is None else float(now)
        mac = _mac(self.key_of(sealed.identity), b"request", sealed.identity, sealed.nonce, sealed.time, sealed.body)
        if not hmac.compare_digest(mac, sealed.mac):
            raise AuthenticationError(f"a request sealed as {sealed.identity!r} that does not open with that "
                                      "identity's key (another cluster key, or altered)")
        if abs(now - sealed.time) > self.window_s:
            raise AuthenticationError(f"a request of {sealed.identity!r} whose clock is {now - sealed.time:+.0f} s "
                                      f"off this coordinator's (at most {self.window_s:g} s; is the clock synced?)")
        expiry = self._expiry
        while expiry and expiry[0][0] < now:  # (arrival order is nearly clock order: a few linger a little longer)
            self._seen.discard(expiry.popleft()[1])
        if sealed.nonce in self._seen:
            raise AuthenticationError(f"a replayed request of {sealed.identity!r}")
        self._seen.add(sealed.nonce)
        expiry.append((sealed.time + self.window_s, sealed.nonce))
        return sealed.identity, sealed.body

    def seal_reply(self, identity, nonce, message, now=None):
        """``message`` sealed for the worker ``identity``, answering its request sealed with ``nonce``."""
        t = _time.time() if now is None else float(now)
        body = encode(message)
        mac = _mac(self.key_of(identity), b"reply", identity, nonce, t, body)
        return encode(Sealed(identity, nonce, t, body, mac))

