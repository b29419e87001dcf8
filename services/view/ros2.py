"""``swarm ros2 view``: the swarm seen from ROS 2: every robot's pose as ``geometry_msgs/PoseStamped``.

Each robot's ``Pose`` on ``swarm/<swarm>/<robot>/pose`` (simulated, tracked or replayed) is published on the
ROS 2 topic ``<prefix>/<robot>/pose`` (default prefix ``/swarm/<swarm>``; frame ``arena``), by one ROS 2 node
(``swarm_view``) of our Zenoh session, so ``ros2 topic echo`` or RViz2/Foxglove on the ROS 2 side show the
swarm (over rmw_zenoh natively; over DDS through zenoh-plugin-ros2dds). A robot whose name is not a ROS 2
name (``r-0``) is published as ``r_0``. Bad payloads are counted by the codec (``rejected``), never a crash.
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
        self.stats = {"poses": 0}
        self._pubs: dict[str, RosPublisher] = {}
        self._lock = threading.Lock()

    def counters(self) -> dict[str, int]:
        return {**self.stats, "robots": len(self._pubs), "rejected": self.rejections.total}

    def run(self, stop: threading.Event) -> dict[str, int]:
        with ExitStack() as stack:
            node = RosNode(self.session, stack, self.s.transport, self.s.domain, "", "swarm_view")

            def on_pose(sample: zenoh.Sample) -> None:
                pose = CODECS["pose"].decode(sample.payload.to_bytes(), str(sample.key_expr), self.rejections)
                if pose is None:
                    return
                with self._lock:
                    pub = self._pubs.get(pose.robot)
                    if pub is None:  # declared on the robot's first pose (its tokens then show it in the ROS 2 graph)
                        pub = self._pubs[pose.robot] = node.publisher(f"{self.s.topic_prefix}/{pose.robot.replace('-', '_')}/pose", POSE_STAMPED)
                    self.stats["poses"] += 1
                pub.publish(encode_pose_stamped(pose.x, pose.y, pose.theta, pose.t, self.s.frame_id))

            stack.enter_context(self.session.declare_subscriber(self.keys.every("pose"), on_pose))
            while not stop.wait(self.s.status_every):
                log.info("ros2 view status: %s", self.counters())
        counters = self.counters()
        log.info("ros2 view final: %s", counters)
        return counters
