"""Zenoh key expressions, all under ``approxik/<namespace>/`` so several experiments can share one router.

A coordinator serves a namespace from one or more Zenoh sessions (its *serve processes*, each with the leases and
results of its own runs); the sessions of one coordinator form a *group*, named by the Zenoh id of the session
that started them (a coordinator with one session: that session's id).

* ``approxik/<ns>/lease/<zenoh id>``: a coordinator session's queryable; a worker's get with a WorkRequest
  receives a Lease or a Wait.
* ``approxik/<ns>/results/<zenoh id>``: the same session's queryable; a worker's get with a ResultBatch (of a
  lease of that session) receives an Ack.
* ``approxik/<ns>/alive/worker/<worker id>``: a worker's liveliness token (its disappearance re-queues its leases
  in every session).
* ``approxik/<ns>/alive/coordinator/<group>/<zenoh id>``: a coordinator session's liveliness token. Workers follow
  one group (the first they see, or ``--coordinator GROUP``), ask its sessions for work in turn and ignore replies
  from any other session; a second coordinator refuses to start while another group is alive. (With a cluster
  key, workers accept only replies sealed for them, and a token counts only for a session that answers the
  challenge on ``hello``.)
* ``approxik/<ns>/hello``: the coordinator sessions' queryable proving that they hold the cluster key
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
        self.workers_alive = f"{base}/alive/worker/*"
        self.coordinators_alive = f"{base}/alive/coordinator/*/*"
        self.hello = f"{base}/hello"
        #: The lease and results keys of every session (a get on them reaches all; for tools and tests).
        self.any_lease = f"{base}/lease/*"
        self.any_results = f"{base}/results/*"

    def lease(self, zid: object) -> str:
        """The lease key of the coordinator session whose Zenoh id is ``zid``."""
        return f"{ROOT}/{self.namespace}/lease/{check_namespace(str(zid))}"

    def results(self, zid: object) -> str:
        """The results key of the coordinator session whose Zenoh id is ``zid``."""
        return f"{ROOT}/{self.namespace}/results/{check_namespace(str(zid))}"

    def coordinator_alive(self, zid: object, group: object = None) -> str:
        """The liveliness key of the coordinator session ``zid`` of ``group`` (default: a group of its own)."""
        group = zid if group is None else group
        return (f"{ROOT}/{self.namespace}/alive/coordinator/{check_namespace(str(group))}/"
                f"{check_namespace(str(zid))}")

    @staticmethod
    def coordinator_of(key_expr: object) -> tuple[str, str]:
        """(group, Zenoh id) of a coordinator liveliness key."""
        group, zid = str(key_expr).rsplit("/", 2)[-2:]
        return group, zid

    def worker_alive(self, worker_id: str) -> str:
        """The liveliness key of one worker."""
        return f"{ROOT}/{self.namespace}/alive/worker/{check_namespace(worker_id)}"

    @staticmethod
    def worker_of(key_expr: object) -> str:
        """The worker id at the end of a worker liveliness key."""
        return str(key_expr).rsplit("/", 1)[-1]
