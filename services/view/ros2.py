"""``swarm ros2 view``: the swarm seen from ROS 2: every robot's pose as ``geometry_msgs/PoseStamped``.

Each robot's ``Pose`` on ``swarm/<swarm>/<robot>/pose`` (simulated, tracked or replayed) is published on the
ROS 2 topic ``<prefix>/<robot>/pose`` (default prefix ``/swarm/<swarm>``; frame ``arena``), by one ROS 2 node
(``swarm_view``) of our Zenoh session, so ``ros2 topic echo`` or RViz2/Foxglove on the ROS 2 side show the
swarm (over rmw_zenoh natively; over DDS through zenoh-plugin-ros2dds). A robot whose name is not a ROS 2
name is published with ``-`` as ``_`` (``r-0`` -> ``r_0``); one that still is not (``3pi``), or that would share
another's topic (``r-0`` beside ``r_0``), is not published: counted (``unnamed``) and named in one warning.
Bad payloads are counted by the codec (``rejected``), never a crash.
"""

from __future__ import annotations

import logging
import threading
from contextlib import ExitStack

import zenoh

from schemas.codec import CODECS, Rejections
from schemas.keys import Keys
from services.config.settings import Name, Seconds, Settings
from services.real.gateways.ros2 import Domain
from services.real.links.ros2 import RosNode, RosPublisher
from services.real.protocols.ros2 import POSE_STAMPED, Transport, check_topic, encode_pose_stamped

log = logging.getLogger("swarm.ros2")


class Ros2ViewSettings(Settings, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``swarm ros2 view``'s settings: the swarm, the topics' prefix ("" -> ``/swarm/<swarm>``), transport, domain."""

    swarm: Name = "demo"
    prefix: str = ""
    frame_id: str = "arena"
    transport: Transport = "rmw_zenoh"
    domain: Domain = 0
    status_every: Seconds = 10.0

    def __post_init__(self) -> None:
        check_topic(self.topic_prefix)

    @property
    def topic_prefix(self) -> str:
        return self.prefix or f"/swarm/{self.swarm.replace('-', '_')}"


class Ros2View:
    """The ``swarm ros2 view`` service on an open Zenoh session."""

    def __init__(self, session: zenoh.Session, s: Ros2ViewSettings) -> None:
        self.session = session
        self.s = s
        self.keys = Keys(s.swarm)
        self.rejections = Rejections()
        self.stats = {"poses": 0, "unnamed": 0}
        self._pubs: dict[str, RosPublisher | None] = {}  # None: a robot ROS 2 cannot name (counted, warned once)
        self._topics: dict[str, str] = {}  # topic -> its robot
        self._lock = threading.Lock()
        self._closed = False

    def counters(self) -> dict[str, int]:
        return {**self.stats, "robots": sum(p is not None for p in self._pubs.values()), "rejected": self.rejections.total}

    def _publisher(self, node: RosNode, robot: str) -> RosPublisher | None:
        topic = f"{self.s.topic_prefix}/{robot.replace('-', '_')}/pose"
        try:
            check_topic(topic)
            if topic in self._topics:
                raise ValueError(f"{topic} is already {self._topics[topic]}'s")
        except ValueError as exc:
            log.warning("robot %s is not published to ROS 2: %s", robot, exc)
            return None
        self._topics[topic] = robot
        return node.publisher(topic, POSE_STAMPED)  # its tokens then show it in the ROS 2 graph

    def run(self, stop: threading.Event) -> dict[str, int]:
        with ExitStack() as stack:
            # the node and the publishers its callback declares live in their own stack, undeclared last: after the
            # subscriber (no new pose comes) and after closing (an in-flight callback has finished under the lock)
            pubs = stack.enter_context(ExitStack())
            node = RosNode(self.session, pubs, self.s.transport, self.s.domain, "", "swarm_view")

            def on_pose(sample: zenoh.Sample) -> None:
                pose = CODECS["pose"].decode(sample.payload.to_bytes(), str(sample.key_expr), self.rejections)
                if pose is None:
                    return
                with self._lock:  # the publishers are declared here, on the robot's first pose, and undeclared after closing
                    if self._closed:
                        return
                    if pose.robot not in self._pubs:
                        self._pubs[pose.robot] = self._publisher(node, pose.robot)
                    pub = self._pubs[pose.robot]
                    if pub is None:
                        self.stats["unnamed"] += 1
                        return
                    self.stats["poses"] += 1
                    pub.publish(encode_pose_stamped(pose.x, pose.y, pose.theta, pose.t, self.s.frame_id))

            def close() -> None:
                with self._lock:
                    self._closed = True

            stack.callback(close)
            stack.enter_context(self.session.declare_subscriber(self.keys.every("pose"), on_pose))
            while not stop.wait(self.s.status_every):
                log.info("ros2 view status: %s", self.counters())
        counters = self.counters()
        log.info("ros2 view final: %s", counters)
        return counters
