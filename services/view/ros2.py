"""``swarm ros2 view``: the swarm seen from ROS 2: every robot's pose as ``geometry_msgs/PoseStamped`` and, with
``beliefs``, what every agent believes of its neighbours as ``geometry_msgs/PoseWithCovarianceStamped``.

Each robot's ``Pose`` on ``swarm/<swarm>/<robot>/pose`` (simulated, tracked or replayed) is published on the
ROS 2 topic ``<prefix>/<robot>/pose`` (default prefix ``/swarm/<swarm>``; frame ``arena``), by one ROS 2 node
(``swarm_view``) of our Zenoh session, so ``ros2 topic echo`` or RViz2/Foxglove on the ROS 2 side show the
swarm (over rmw_zenoh natively; over DDS through zenoh-plugin-ros2dds). With ``beliefs``, each agent's
``Belief`` (its neighbours' positions in its own frame, with their covariances) is moved into the arena frame with
the observer's latest pose (:func:`services.view.arena.belief_in_arena`, as the other views draw it) and each
neighbour's estimate published on ``<prefix>/<observer>/belief/<neighbour>``: the position and its x/y covariance,
the heading not estimated (its variance :data:`~services.real.protocols.ros2.UNKNOWN_VARIANCE`). A belief whose
observer's pose is not known yet is counted (``beliefs_without_pose``), not published; one is drawn from the
observer's latest pose however old (a robot the tracker lost keeps its last). One publisher (and one ROS 2 graph
entry) per observer and neighbour: N x K for N robots of K neighbours each, kept for the view's life.

A robot whose name is not a ROS 2 name is published with ``-`` as ``_`` (``r-0`` -> ``r_0``); one that still is
not (``3pi``), or that would share another's namespace (``r-0`` beside ``r_0``: the first to come keeps it), is
not published: counted (``unnamed`` for poses, ``unnamed_beliefs`` for a belief's neighbours) and named in one
warning. Bad payloads, and a pose or belief whose robot is not its key's, are counted (``rejected``), never a crash.
"""

from __future__ import annotations

import logging
import threading
from contextlib import ExitStack

import zenoh

from schemas.codec import Rejections, decode_data
from schemas.keys import Keys
from schemas.messages import Belief, Pose
from services.config.settings import Name, Seconds, Settings
from services.real.gateways.ros2 import Domain
from services.real.links.ros2 import RosNode, RosPublisher
from services.real.protocols.ros2 import POSE_STAMPED, POSE_WITH_COVARIANCE_STAMPED, Transport, check_topic, encode_pose_stamped, encode_pose_with_covariance
from services.view.arena import belief_in_arena

log = logging.getLogger("swarm.ros2")


class Ros2ViewSettings(Settings, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``swarm ros2 view``'s settings: the swarm, the topics' prefix ("" -> ``/swarm/<swarm>``), whether the agents'
    beliefs are published too, transport, domain."""

    swarm: Name = "demo"
    prefix: str = ""
    beliefs: bool = False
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
        self.stats = {"poses": 0, "beliefs": 0, "beliefs_without_pose": 0, "unnamed": 0, "unnamed_beliefs": 0}
        # per topic's owner ((robot,) for its pose, (observer, neighbour) for a belief): None for one ROS 2 cannot
        # name (counted, warned once)
        self._pubs: dict[tuple[str, ...], RosPublisher | None] = {}
        self._topics: dict[str, tuple[str, ...]] = {}  # topic -> its owner
        self._namespaces: dict[str, str] = {}  # <prefix>/<name> -> the one robot whose topics live under it
        self._poses: dict[str, Pose] = {}  # each robot's latest pose: where its beliefs are drawn from
        self._lock = threading.Lock()
        self._closed = False

    def counters(self) -> dict[str, int]:
        with self._lock:  # (the callbacks' threads add publishers)
            robots = sum(p is not None for owner, p in self._pubs.items() if len(owner) == 1)
            return {**self.stats, "robots": robots, "rejected": self.rejections.total}

    def _publisher(self, node: RosNode, owner: tuple[str, ...]) -> RosPublisher | None:
        """The publisher of ``owner``'s topic, declared on its first message (under the lock), or None (warned once).
        A robot's topics all live under one namespace of its own: ``r-0`` and ``r_0`` would share one, so the second
        to come gets none (its pose and its beliefs alike)."""
        if owner in self._pubs:
            return self._pubs[owner]
        names = [n.replace("-", "_") for n in owner]
        space = f"{self.s.topic_prefix}/{names[0]}"
        topic = f"{space}/pose" if len(owner) == 1 else f"{space}/belief/{names[1]}"
        pub = None
        try:
            check_topic(topic)
            if self._namespaces.get(space, owner[0]) != owner[0]:
                raise ValueError(f"{space} is robot {self._namespaces[space]}'s")
            if topic in self._topics:
                raise ValueError(f"{topic} is already {'/'.join(self._topics[topic])}'s")
        except ValueError as exc:
            what = f"robot {owner[0]}" if len(owner) == 1 else f"{owner[0]}'s belief of {owner[1]}"
            log.warning("%s is not published to ROS 2: %s", what, exc)
        else:
            self._namespaces[space] = owner[0]
            self._topics[topic] = owner
            pub = node.publisher(topic, POSE_STAMPED if len(owner) == 1 else POSE_WITH_COVARIANCE_STAMPED)  # its tokens show it in the graph
        self._pubs[owner] = pub
        return pub

    def _on_pose(self, node: RosNode, pose: Pose) -> None:
        with self._lock:  # the publishers are declared here, on a robot's first pose, and undeclared after closing
            if self._closed:
                return
            self._poses[pose.robot] = pose
            pub = self._publisher(node, (pose.robot,))
            if pub is None:
                self.stats["unnamed"] += 1
                return
            self.stats["poses"] += 1
            pub.publish(encode_pose_stamped(pose.x, pose.y, pose.theta, pose.t, self.s.frame_id))

    def _on_belief(self, node: RosNode, belief: Belief) -> None:
        with self._lock:
            if self._closed:
                return
            pose = self._poses.get(belief.robot)
            if pose is None:
                self.stats["beliefs_without_pose"] += 1
                return
            for nb in belief.neighbors:
                pub = self._publisher(node, (belief.robot, nb.neighbor))
                if pub is None:
                    self.stats["unnamed_beliefs"] += 1
                    continue
                mean, cov = belief_in_arena(pose, nb)
                pub.publish(encode_pose_with_covariance(float(mean[0]), float(mean[1]), cov, belief.t, self.s.frame_id))
                self.stats["beliefs"] += 1

    def run(self, stop: threading.Event) -> dict[str, int]:
        with ExitStack() as stack:
            # the node and the publishers its callback declares live in their own stack, undeclared last: after the
            # subscriber (no new pose comes) and after closing (an in-flight callback has finished under the lock)
            pubs = stack.enter_context(ExitStack())
            node = RosNode(self.session, pubs, self.s.transport, self.s.domain, "", "swarm_view")

            def on_sample(sample: zenoh.Sample) -> None:
                # (the robot's name in the key and in the message must agree: a belief is drawn from its observer's pose)
                got = decode_data(self.keys, str(sample.key_expr), sample.payload.to_bytes(), self.rejections)
                if got is not None and got[0] == "pose":
                    self._on_pose(node, got[1])  # type: ignore[arg-type]
                elif got is not None and got[0] == "belief":
                    self._on_belief(node, got[1])  # type: ignore[arg-type]

            def close() -> None:
                with self._lock:
                    self._closed = True

            stack.callback(close)
            stack.enter_context(self.session.declare_subscriber(self.keys.every("pose"), on_sample))
            if self.s.beliefs:
                stack.enter_context(self.session.declare_subscriber(self.keys.every("belief"), on_sample))
            while not stop.wait(self.s.status_every):
                log.info("ros2 view status: %s", self.counters())
        counters = self.counters()
        log.info("ros2 view final: %s", counters)
        return counters
