"""Zenoh key expressions, all under ``approxik/<namespace>/`` so several experiments can share one router.

* ``approxik/<ns>/lease``: the coordinator's queryable; a worker's get with a WorkRequest receives a Lease or a Wait.
* ``approxik/<ns>/results``: the coordinator's queryable; a worker's get with a ResultBatch receives an Ack.
* ``approxik/<ns>/alive/worker/<worker id>``: a worker's liveliness token (its disappearance re-queues its leases).
* ``approxik/<ns>/alive/coordinator/<zenoh id>``: the coordinator's liveliness token. Workers follow the
  coordinator it names and ignore replies from any other session; a second coordinator refuses to start while one
  is alive. (With a cluster key, workers accept only replies sealed for them, and a token counts only for a
  coordinator that answers the challenge on ``hello``.)
* ``approxik/<ns>/hello``: the coordinator's queryable proving that it holds the cluster key
  (:func:`protocol.auth.hello_proof` of the query's nonce).
"""
import re

__all__ = ["DEFAULT_NAMESPACE", "KEY_CHUNK", "Keys", "check_namespace"]

DEFAULT_NAMESPACE = "default"
ROOT = "approxik"
#: The characters of one key chunk (a namespace, a worker's name): letters, digits, ``_ . -``.
KEY_CHUNK = r"[A-Za-z0-9_.\-]"
_NAME = re.compile(rf"^{KEY_CHUNK}+$")


def check_namespace(namespace: object) -> str:
    """Return ``namespace`` if it is a valid single key chunk (letters, digits, ``_ . -``), else raise ValueError."""
    if not isinstance(namespace, str) or not _NAME.match(namespace):
        raise ValueError(f"Expected a namespace of letters, digits, '_', '.' or '-', got {namespace!r}")
    return namespace


class Keys:
    """The key expressions of one namespace."""

    def __init__(self, namespace: str = DEFAULT_NAMESPACE) -> None:
        self.namespace = check_namespace(namespace)
        base = f"{ROOT}/{self.namespace}"
        self.lease = f"{base}/lease"
        self.results = f"{base}/results"
        self.workers_alive = f"{base}/alive/worker/*"
        self.coordinators_alive = f"{base}/alive/coordinator/*"
        self.hello = f"{base}/hello"

    def coordinator_alive(self, zid: object) -> str:
        """The liveliness key of the coordinator whose Zenoh session id is ``zid``."""
        return f"{ROOT}/{self.namespace}/alive/coordinator/{check_namespace(str(zid))}"

    def worker_alive(self, worker_id: str) -> str:
        """The liveliness key of one worker."""
        return f"{ROOT}/{self.namespace}/alive/worker/{check_namespace(worker_id)}"

    @staticmethod
    def worker_of(key_expr: object) -> str:
        """The worker id at the end of a worker liveliness key."""
        return str(key_expr).rsplit("/", 1)[-1]
