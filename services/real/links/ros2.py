"""The Zenoh link for ROS 2: a ROS 2 node on one of our Zenoh sessions, over rmw_zenoh or the DDS bridge.

A :class:`RosNode` declares, on ``stack``, what a ROS 2 node of that transport declares:

- ``rmw_zenoh``: the node's liveliness token and one per publisher and subscription (so ``ros2 node list``
  and ``ros2 topic list`` on the ROS 2 side show it), data keys with the type's name and hash, and the
  33-byte attachment (sequence number, source timestamp, GID) on every sample it publishes;
- ``dds`` (``zenoh-plugin-ros2dds`` in the router): the plugin's keys (the topic's name), plain CDR; the
  plugin itself announces the DDS side's entities, so there are no tokens of ours to declare.

Payloads are bytes both ways; what they mean is :mod:`services.real.protocols.ros2`'s.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack

import zenoh

from services.real.protocols.ros2 import NodeId, Transport, attachment, data_key, gid

_node_ids: dict[str, itertools.count] = {}  # per session (zid): rmw_zenoh numbers a session's nodes and entities
_ids_lock = threading.Lock()


def _next_id(zid: str) -> int:
    with _ids_lock:
        return next(_node_ids.setdefault(zid, itertools.count()))


class RosPublisher:
    """Publishes CDR payloads on one topic; :meth:`publish` is thread-safe."""

    def __init__(self, pub: zenoh.Publisher, gid_: bytes | None) -> None:
        self._pub = pub
        self._gid = gid_
        self._seq = 0
        self._lock = threading.Lock()

    def wait_matched(self, timeout: float) -> bool:
        """True once a subscriber of this topic is known to the session (the robot's, or the DDS bridge's route)."""
        deadline = time.monotonic() + timeout
        while not self._pub.matching_status.matching:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True

    def publish(self, payload: bytes) -> None:
        with self._lock:
            self._seq += 1
            att = None if self._gid is None else attachment(self._seq, time.time_ns(), self._gid)
            self._pub.put(payload, attachment=att)


class RosNode:
    """One ROS 2 node (``namespace`` "" or "/r0", ``name``) of ``session`` in ``domain``, undeclared with ``stack``."""

    def __init__(self, session: zenoh.Session, stack: ExitStack, transport: Transport, domain: int, namespace: str, name: str) -> None:
        self.session = session
        self.stack = stack
        self.transport = transport
        self.domain = domain
        zid = str(session.zid())
        self.id = NodeId(domain, zid, _next_id(zid), namespace, name)
        if transport == "rmw_zenoh":
            stack.enter_context(session.liveliness().declare_token(self.id.token()))

    def key(self, topic: str, ros_type: str) -> str:
        return data_key(self.transport, self.domain, topic, ros_type)

    def publisher(self, topic: str, ros_type: str) -> RosPublisher:
        """A publisher of ``ros_type`` on ``topic`` (fully qualified)."""
        entity = _next_id(self.id.zid)
        pub = self.stack.enter_context(self.session.declare_publisher(self.key(topic, ros_type), congestion_control=zenoh.CongestionControl.BLOCK))
        if self.transport != "rmw_zenoh":
            return RosPublisher(pub, None)
        self.stack.enter_context(self.session.liveliness().declare_token(self.id.endpoint_token(entity, "MP", topic, ros_type)))
        return RosPublisher(pub, gid(self.id.zid, self.id.node, entity))

    def subscription(self, topic: str, ros_type: str, on_payload: Callable[[bytes, str], None]) -> None:
        """``on_payload(cdr bytes, key)`` for every sample of ``ros_type`` on ``topic``, on Zenoh's callback thread."""
        entity = _next_id(self.id.zid)
        key = self.key(topic, ros_type)
        self.stack.enter_context(self.session.declare_subscriber(key, lambda s: on_payload(s.payload.to_bytes(), key)))
        if self.transport == "rmw_zenoh":
            self.stack.enter_context(self.session.liveliness().declare_token(self.id.endpoint_token(entity, "MS", topic, ros_type)))
