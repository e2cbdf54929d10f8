"""Authenticated identities: cluster key, credentials, sealed requests and replies (protocol.auth)."""
import os
import stat

import pytest

import protocol
from protocol.auth import (
    AuthenticationError,
    Credential,
    Keyring,
    hello_proof,
    new_cluster_key,
    open_reply,
    read_cluster_key,
    read_credential,
    seal_request,
    write_cluster_key,
)

REQUEST = protocol.WorkRequest("label-of-w1", 8, 0.01, "w1-0123")


def test_a_sealed_request_proves_its_identity_and_its_reply_proves_the_coordinator():
    key = new_cluster_key()
    ring = Keyring(key)
    cred = Credential.issue(key, "w1")
    data, nonce = seal_request(cred, REQUEST, now=1000.0)
    sealed = protocol.decode(data, expect=protocol.Sealed)
    identity, body = ring.open_request(sealed, now=1000.5)
    assert identity == "w1" and protocol.decode(body) == REQUEST  # the name in the request is only a label
    reply = ring.seal_reply(identity, nonce, protocol.Wait(0.5), now=1000.6)
    assert protocol.decode(open_reply(cred, nonce, reply)) == protocol.Wait(0.5)
    # the reply to another request, or sealed for another identity, does not open
    with pytest.raises(AuthenticationError):
        open_reply(cred, os.urandom(16), reply)
    with pytest.raises(AuthenticationError):
        open_reply(Credential.issue(key, "w2"), nonce, reply)
    # nor a reply of a coordinator with another cluster key
    with pytest.raises(AuthenticationError):
        open_reply(cred, nonce, Keyring(new_cluster_key()).seal_reply("w1", nonce, protocol.Wait(0.5)))


def test_forged_altered_replayed_and_stale_requests_are_refused():
    key = new_cluster_key()
    ring = Keyring(key, window_s=60.0)
    cred = Credential.issue(key, "w1")
    data, _ = seal_request(cred, REQUEST, now=1000.0)
    sealed = protocol.decode(data)
    ring.open_request(sealed, now=1000.0)
    with pytest.raises(AuthenticationError, match="replayed"):
        ring.open_request(sealed, now=1001.0)
    # another identity's name on the seal: the MAC is checked with that identity's key
    forged = protocol.Sealed("w2", sealed.nonce, sealed.time, sealed.body, sealed.mac)
    with pytest.raises(AuthenticationError, match="does not open"):
        ring.open_request(forged, now=1000.0)
    # a credential made up without the cluster key
    made_up, _ = seal_request(Credential("w3", os.urandom(32)), REQUEST, now=1000.0)
    with pytest.raises(AuthenticationError, match="does not open"):
        ring.open_request(protocol.decode(made_up), now=1000.0)
    # one byte of the body changed
    data, _ = seal_request(cred, REQUEST, now=1000.0)
    sealed = protocol.decode(data)
    altered = protocol.Sealed("w1", sealed.nonce, sealed.time, sealed.body[:-1] + b"\x00", sealed.mac)
    with pytest.raises(AuthenticationError):
        ring.open_request(altered, now=1000.0)
    # a clock far off (or a request recorded long ago)
    data, _ = seal_request(cred, REQUEST, now=1000.0)
    with pytest.raises(AuthenticationError, match="clock"):
        ring.open_request(protocol.decode(data), now=1100.0)


def test_reserved_identities_cannot_be_issued_or_sealed():
    key = new_cluster_key()
    for name in ("coordinator", "in-process", "a/b", ""):
        with pytest.raises(ValueError, match="identity|reserved|worker name"):
            Credential.issue(key, name)
    data, _ = seal_request(Credential.issue(key, "w1"), REQUEST)
    raw = protocol.decode(data)
    bad = protocol.encode(protocol.Sealed("w1", raw.nonce, raw.time, raw.body, raw.mac)).replace(b"\xa2w1",
                                                                                                b"\xa2\x00\x01")
    with pytest.raises(protocol.MalformedMessage):
        protocol.decode(bad)


def test_key_and_credential_files(tmp_path):
    path = tmp_path / "cluster.key"
    key = write_cluster_key(path)
    assert read_cluster_key(path) == key and stat.S_IMODE(os.stat(path).st_mode) == 0o600
    with pytest.raises(FileExistsError):
        write_cluster_key(path)
    cred = Credential.issue(key, "w1")
    (tmp_path / "w1.credential").write_text(cred.text() + "\n")
    assert read_credential(tmp_path / "w1.credential") == cred and "w1" in repr(cred)
    assert cred.key.hex() not in repr(cred)  # never the key in a log
    (tmp_path / "bad.key").write_text("not hex\n")
    with pytest.raises(ValueError, match="bad.key: expected 64 hex digits"):
        read_cluster_key(tmp_path / "bad.key")
    with pytest.raises(ValueError, match="cannot read the credential file"):
        read_credential(tmp_path / "missing")
    with pytest.raises(ValueError, match="identity:"):
        Credential.parse("no-colon")


def test_the_hello_proof_binds_key_nonce_and_session():
    key = new_cluster_key()
    proof = hello_proof(key, b"n" * 16, "zid1")
    assert proof == hello_proof(key, b"n" * 16, "zid1")
    assert proof not in (hello_proof(key, b"m" * 16, "zid1"), hello_proof(key, b"n" * 16, "zid2"),
                         hello_proof(new_cluster_key(), b"n" * 16, "zid1"))


def test_the_credential_command_issues_and_refuses_what_it_should(tmp_path, capsys):
    from coordinator.cli import main

    key = tmp_path / "cluster.key"
    assert main(["credential", "--cluster-key", str(key), "--new", "w1", "--out", str(tmp_path / "creds")]) == 0
    cred = read_credential(tmp_path / "creds" / "w1.credential")
    assert cred == Credential.issue(read_cluster_key(key), "w1")
    assert stat.S_IMODE(os.stat(tmp_path / "creds" / "w1.credential").st_mode) == 0o600
    capsys.readouterr()
    assert main(["credential", "--cluster-key", str(key), "w2"]) == 0  # printed
    assert Credential.parse(capsys.readouterr().out) == Credential.issue(read_cluster_key(key), "w2")
    # a new key never overwrites one; identities must be key chunks; the key file must be one
    assert main(["credential", "--cluster-key", str(key), "--new"]) == 2
    assert "exists: a new cluster key goes to a new file" in capsys.readouterr().err
    assert main(["credential", "--cluster-key", str(key), "a/b"]) == 2
    assert "worker name" in capsys.readouterr().err
    (tmp_path / "bad.key").write_text("zz\n")
    assert main(["credential", "--cluster-key", str(tmp_path / "bad.key"), "w3"]) == 2
    assert "expected 64 hex digits" in capsys.readouterr().err
