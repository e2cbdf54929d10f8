"""Zenoh configurations for a secured cluster: TLS with mutual authentication, user/password, access control.

The router authenticates every client twice (its TLS certificate, signed by the cluster's CA, and a user name and
password from the router's dictionary) and then allows each role only what it needs:

* the **coordinator** (certificate common name and user ``coordinator``) may do anything under ``approxik/``;
* a **worker** (common name and user ``worker``) may query the lease and result keys, announce its own liveliness
  token under ``alive/worker/``, watch the coordinators' tokens and receive replies. It can neither serve leases nor
  announce itself as a coordinator, so valid worker credentials do not make an impostor.

The router authenticates roles; which *worker* sent a request is the business of the cluster key
(:mod:`protocol.auth`): every worker gets its own credential, so that a compromised worker is one identity the
coordinator stops trusting, not every worker of the role. :func:`write_configs` writes the key and the credentials
too (``workers=[...]``).

Write the files with :func:`write_configs` (or copy the dictionaries into your own JSON5 files) and start the
processes with ``--zenoh-config FILE`` (and ``--cluster-key`` / ``--credential``).
"""
from __future__ import annotations

import json
import os

from .auth import Credential, write_cluster_key, write_credential, write_private

__all__ = ["ROLES", "access_control", "client_config", "router_config", "write_configs"]

#: The two client roles and what the router allows them (see the module docstring).
ROLES = ("coordinator", "worker")

_ALL = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
        "declare_liveliness_subscriber", "liveliness_query"]


def access_control(root="approxik"):
    """The router's ``access_control`` section (default deny; rules per role)."""
    rules = [
        {"id": "coordinator-all", "permission": "allow", "flows": ["ingress", "egress"], "messages": _ALL,
         "key_exprs": [f"{root}/**"]},
        {"id": "worker-ask", "permission": "allow", "flows": ["ingress"], "messages": ["query"],
         "key_exprs": [f"{root}/*/lease/*", f"{root}/*/results/*"]},
        {"id": "worker-hear", "permission": "allow", "flows": ["egress"], "messages": ["reply", "liveliness_token"],
         "key_exprs": [f"{root}/**"]},
        {"id": "worker-announce", "permission": "allow", "flows": ["ingress"], "messages": ["liveliness_token"],
         "key_exprs": [f"{root}/*/alive/worker/*"]},
        {"id": "worker-watch", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_liveliness_subscriber", "liveliness_query"],
         "key_exprs": [f"{root}/*/alive/coordinator/*/*"]},
    ]
    subjects = [{"id": role, "cert_common_names": [role], "usernames": [role]} for role in ROLES]
    policies = [{"rules": ["coordinator-all"], "subjects": ["coordinator"]},
                {"rules": ["worker-ask", "worker-hear", "worker-announce", "worker-watch"], "subjects": ["worker"]}]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def router_config(listen, ca, certificate, private_key, users_file, acl=True):
    """The router's configuration.

    Parameters
    ----------
    listen : list of str
        Listen endpoints, e.g. ``["tls/0.0.0.0:7447"]``.
    ca, certificate, private_key : str
        Paths of the cluster CA's certificate and of the router's certificate and key (PEM).
    users_file : str
        The user/password dictionary, one ``user:password`` per line.
    acl : bool, optional (default: True)
        Include :func:`access_control`.
    """
    cfg = {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"tls": {"root_ca_certificate": ca, "listen_certificate": certificate,
                             "listen_private_key": private_key, "enable_mtls": True}},
            "auth": {"usrpwd": {"dictionary_file": users_file}},
            "shared_memory": {"enabled": False},
        },
    }
    if acl:
        cfg["access_control"] = access_control()
    return cfg


def client_config(connect, ca, certificate, private_key, user, password):
    """A coordinator's or worker's configuration (``connect``: e.g. ``["tls/router.example:7447"]``)."""
    return {
        "mode": "client",
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"tls": {"root_ca_certificate": ca, "connect_certificate": certificate,
                             "connect_private_key": private_key, "enable_mtls": True}},
            "auth": {"usrpwd": {"user": user, "password": password}},
            "shared_memory": {"enabled": False},
        },
    }


def write_configs(folder, endpoint, certs, passwords, workers=()):
    """Write ``router.json5``, ``coordinator.json5``, ``worker.json5`` and ``users.txt`` into ``folder``; with
    ``workers`` (identities), also a new ``cluster.key`` and ``credentials/<identity>.credential`` for each.

    Parameters
    ----------
    folder : str
    endpoint : str
        The router's TLS endpoint as clients reach it, e.g. ``tls/10.0.0.5:7447`` (the router listens on the same
        port of every interface of that host, ``tls/0.0.0.0:<port>``, unless the host part is 127.0.0.1).
    certs : dict
        ``{"ca": path, "router": (cert, key), "coordinator": (cert, key), "worker": (cert, key)}``; the
        certificates' common names must be ``coordinator`` and ``worker`` (the router's must match the host name or
        address clients connect to).
    passwords : dict
        ``{"coordinator": ..., "worker": ...}``.
    workers : sequence of str, optional
        Worker identities to issue credentials for.

    Returns
    -------
    dict
        Paths of the written files by role (and ``"users"``; with ``workers``: ``"cluster_key"`` and
        ``"credentials"``, identity -> path).
    """
    os.makedirs(folder, exist_ok=True)
    users = os.path.join(folder, "users.txt")
    write_private(users, "".join(f"{role}:{passwords[role]}\n" for role in ROLES))
    proto, address = endpoint.split("/", 1)
    host, port = address.rsplit(":", 1)
    listen = endpoint if host in ("127.0.0.1", "localhost") else f"{proto}/0.0.0.0:{port}"
    files: dict = {"users": users}  # role -> path, and "credentials": identity -> path
    cert, key = certs["router"]
    configs = {"router": router_config([listen], certs["ca"], cert, key, users)}
    for role in ROLES:
        cert, key = certs[role]
        configs[role] = client_config([endpoint], certs["ca"], cert, key, role, passwords[role])
    for name, cfg in configs.items():
        path = os.path.join(folder, f"{name}.json5")
        write_private(path, json.dumps(cfg, indent=2))  # they name keys and passwords
        files[name] = path
    if workers:
        files["cluster_key"] = os.path.join(folder, "cluster.key")
        key = write_cluster_key(files["cluster_key"])
        os.makedirs(os.path.join(folder, "credentials"), mode=0o700, exist_ok=True)
        credentials = {}
        for identity in workers:
            path = os.path.join(folder, "credentials", f"{identity}.credential")
            write_credential(path, Credential.issue(key, identity))
            credentials[identity] = path
        files["credentials"] = credentials
    return files
