"""ROS 2 topics on Zenoh keys as ROS 2's own Zenoh middleware puts them (ros2/rmw_zenoh,
docs/design.md), so ``ros2 topic list`` / ``ros2 topic echo`` on a machine with
``RMW_IMPLEMENTATION=rmw_zenoh_cpp`` (and the same router) see what this project publishes:

* a topic's key expression: ``<domain id>/<topic without its leading slash>/<package>::msg::dds_::<Type>_/<RIHS01 hash>``
  (``topic_key``);
* every sample's attachment: the publisher's sequence number (int64) and source timestamp (int64,
  ns), then its GID (16 bytes, length-prefixed), in Zenoh's serialization, little-endian
  (``attachment``: 33 bytes);
* liveliness tokens that put the node and its publishers and subscriptions in the ROS graph:
  ``@ros2_lv/<domain>/<session zid>/<node id>/<entity id>/<NN|MP|MS>/<enclave>/<namespace>/<node>``
  and, for a topic, ``/<mangled topic>/<type>/<hash>/<qos>``, where a name's ``/`` is written ``%``
  and an empty one is ``%`` (``node_token``, ``entity_token``).

A subscription takes only samples of its topic and type (its key expression's type and hash);
each one it cannot use is counted by reason (``refused``: wrong_type, malformed, attachment,
out_of_order, stale) and dropped, its first one of each reason said once.
"""

from __future__ import annotations

import hashlib
import struct
import sys
import threading
import time
from collections.abc import Callable

from . import msgs as ros_types
from .msgs import CellError

ADMIN_SPACE = "@ros2_lv"
DEFAULT_QOS = "::,10:,:,:,,"        # reliable, volatile, keep last 10: rmw_zenoh's own defaults but the depth
STALE_S = 2.0                       # a sample whose source stamp is older than this is stale


def mangle(name: str) -> str:
    """A name as a token carries it: every ``/`` as ``%`` (an empty name: ``%``)."""
    return name.replace("/", "%") or "%"


def dds_type(typename: str) -> str:
    package, kind, name = typename.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def topic_key(domain_id: int, topic: str, typename: str) -> str:
    return f"{domain_id}/{topic.strip('/')}/{dds_type(typename)}/{ros_types.type_hash(typename)}"


def node_token(domain_id: int, zid: str, node_id: int, namespace: str, node: str) -> str:
    return f"{ADMIN_SPACE}/{domain_id}/{zid}/{node_id}/{node_id}/NN/%/{mangle(namespace.strip('/'))}/{node}"


def entity_token(domain_id: int, zid: str, node_id: int, entity_id: int, kind: str, namespace: str, node: str,
                 topic: str, typename: str, qos: str = DEFAULT_QOS) -> str:
    return (f"{ADMIN_SPACE}/{domain_id}/{zid}/{node_id}/{entity_id}/{kind}/%/{mangle(namespace.strip('/'))}/{node}/"
            f"{mangle('/' + topic.strip('/'))}/{dds_type(typename)}/{ros_types.type_hash(typename)}/{qos}")


def gid_of(token: str) -> bytes:
    """A publisher's 16-byte GID: a hash of its liveliness token, so it stays the same for the
    same entity (rmw_zenoh hashes the token too)."""
    return hashlib.blake2b(token.encode(), digest_size=16).digest()


def attachment(sequence: int, source_ns: int, gid: bytes) -> bytes:
    return struct.pack("<qq", sequence, source_ns) + bytes([len(gid)]) + gid


def parse_attachment(raw: bytes | None) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, GID); CellError("attachment") when it is not one."""
    if raw is None or len(raw) != 33 or raw[16] != 16:
        raise CellError("attachment", f"a sample whose attachment is not rmw_zenoh's (sequence, source "
                        f"timestamp, GID): {0 if raw is None else len(raw)} bytes")
    sequence, source_ns = struct.unpack_from("<qq", raw)
    return sequence, source_ns, bytes(raw[17:])


class RosPublisher:
    def __init__(self, node: "RosNode", topic: str, typename: str, entity_id: int):
        self.topic, self.typename = topic, typename
        self.key = topic_key(node.domain_id, topic, typename)
        token = entity_token(node.domain_id, node.zid, node.node_id, entity_id, "MP", node.namespace, node.name,
                             topic, typename)
        self.gid = gid_of(token)
        self._token = node.session.liveliness().declare_token(token)
        self._publisher = node.session.declare_publisher(self.key)
        self.sequence = 0

    def put(self, message) -> int:
        """Publish one message (CDR); returns its source timestamp (ns)."""
        self.sequence += 1
        now = time.time_ns()
        self._publisher.put(ros_types.serialize(message, self.typename),
                            attachment=attachment(self.sequence, now, self.gid))
        return now

    def close(self) -> None:
        self._publisher.undeclare()
        self._token.undeclare()


class RosSubscription:
    """Samples of one topic of one of ``typenames``, decoded, handed to ``callback(typename,
    message, source_ns)`` on Zenoh's thread; the rest counted in the node's ``refused``."""

    def __init__(self, node: "RosNode", topic: str, typenames: tuple[str, ...], callback: Callable,
                 entity_id: int):
        self.node, self.topic, self.callback = node, topic, callback
        self.prefix = f"{node.domain_id}/{topic.strip('/')}/"
        self.types = {f"{dds_type(t)}/{ros_types.type_hash(t)}": t for t in typenames}
        self._last: dict[bytes, int] = {}     # publisher GID -> its last sequence number
        self._tokens = [node.session.liveliness().declare_token(
            entity_token(node.domain_id, node.zid, node.node_id, entity_id + k, "MS", node.namespace, node.name,
                         topic, t)) for k, t in enumerate(typenames)]
        self._subscriber = node.session.declare_subscriber(f"{self.prefix}**", self._on_sample)

    def _on_sample(self, sample) -> None:
        key = str(sample.key_expr)
        rest = key[len(self.prefix):]
        if rest.count("/") != 1:         # a topic below this one (e.g. /image_raw/compressed)
            return
        try:
            typename = self.types.get(rest)
            if typename is None:
                raise CellError("wrong_type", f"{self.topic} carries {rest.split('/')[0]} (hash "
                                f"{rest.split('/')[1][:14]}...); this side takes "
                                f"{' or '.join(self.types.values())}")
            raw = sample.attachment.to_bytes() if sample.attachment is not None else None
            sequence, source_ns, gid = parse_attachment(raw)
            if sequence <= self._last.get(gid, 0):
                raise CellError("out_of_order", f"{self.topic}: sample {sequence} after {self._last[gid]}")
            if time.time_ns() - source_ns > STALE_S * 1e9:
                raise CellError("stale", f"{self.topic}: a sample stamped {(time.time_ns() - source_ns) / 1e9:.1f} s ago")
            message = ros_types.deserialize(sample.payload.to_bytes(), typename)
            self._last[gid] = sequence
        except CellError as exc:
            self.node.refuse(exc)
            return
        self.callback(typename, message, source_ns)

    def close(self) -> None:
        self._subscriber.undeclare()
        for token in self._tokens:
            token.undeclare()


class RosNode:
    """A ROS 2 node on a Zenoh session: its token, and its publishers and subscriptions'."""

    def __init__(self, session, name: str, domain_id: int = 0, namespace: str = ""):
        self.session, self.name, self.domain_id, self.namespace = session, name, int(domain_id), namespace
        self.zid = str(session.info.zid())
        self.node_id = 0
        self._next_entity = 1
        self._token = session.liveliness().declare_token(node_token(self.domain_id, self.zid, 0, namespace, name))
        self.entities: list = []
        self.refused: dict[str, int] = {}
        self._said: set[str] = set()
        self._lock = threading.Lock()

    def refuse(self, error: CellError) -> None:
        with self._lock:
            self.refused[error.reason] = self.refused.get(error.reason, 0) + 1
            first = error.reason not in self._said
            self._said.add(error.reason)
        if first:
            print(f"{self.name}: refused {error} (counted as {error.reason}; said once)", file=sys.stderr, flush=True)

    def publisher(self, topic: str, typename: str) -> RosPublisher:
        publisher = RosPublisher(self, topic, typename, self._next_entity)
        self._next_entity += 1
        self.entities.append(publisher)
        return publisher

    def subscription(self, topic: str, typenames, callback: Callable) -> RosSubscription:
        typenames = (typenames,) if isinstance(typenames, str) else tuple(typenames)
        subscription = RosSubscription(self, topic, typenames, callback, self._next_entity)
        self._next_entity += len(typenames)
        self.entities.append(subscription)
        return subscription

    def close(self) -> None:
        for entity in reversed(self.entities):
            entity.close()
        self._token.undeclare()
