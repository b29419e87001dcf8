"""``swarm ros2 tracker``: motion capture on ROS 2 (one ``PoseStamped`` per rigid body) -> each robot's ``pose``.

A tracker is a protocol, a link and a mapper, as SwisTrack's: ``geometry_msgs/PoseStamped`` in CDR
(:mod:`services.real.protocols.ros2`; heading = the orientation's yaw), a ROS 2 node on our Zenoh session
(:class:`~services.real.links.ros2.RosNode`; rmw_zenoh or DDS), the arena frame of
:class:`~services.real.trackers.mapper.FrameSettings` (origin, heading offset and sign) and the one
:class:`~services.real.trackers.publisher.PosePublisher` (source ``tracker``). A motion-capture driver names
its bodies, so there is no association: ``bodies`` maps each robot to its topic (``vrpn_mocap``:
``/vrpn_mocap/<body>/pose``), or ``template`` gives them all (``/vrpn_mocap/{robot}/pose``).

What it drops, it counts: ``malformed`` (not the type's CDR, a NaN, a zero quaternion), ``non_finite`` (a
pose the frame transform overflowed); ``lost_robots``: a body not heard for ``lost_after`` seconds, once per
loss (its robot's agent then runs on its own prediction until the body is seen again).
"""

from __future__ import annotations

import logging
import string
import threading
import time
from contextlib import ExitStack
from typing import Annotated

import msgspec
import zenoh

from schemas.codec import Rejections
from schemas.keys import Keys
from services.config.settings import Name, Seconds
from services.real.gateways.ros2 import Domain
from services.real.links.ros2 import RosNode
from services.real.protocols.ros2 import POSE_STAMPED, CdrError, Transport, check_topic, decode_pose_stamped
from services.real.trackers.mapper import FrameSettings, to_arena
from services.real.trackers.publisher import PosePublisher

log = logging.getLogger("swarm.tracker")
COUNTERS = ("samples", "poses", "malformed", "non_finite", "lost_robots")


class Ros2TrackerOptions(FrameSettings, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Everything about a ROS 2 motion-capture tracker but which bodies: the lab file's ``[tracker]`` of ``kind = "ros2"``.
    The frame's fields are :class:`FrameSettings`' (units: m, rad); ``lost_after`` [s]."""

    template: str = "/vrpn_mocap/{robot}/pose"
    transport: Transport = "rmw_zenoh"
    domain: Domain = 0
    lost_after: Annotated[float, msgspec.Meta(gt=0, le=60.0, description="[s]")] = 1.0
    status_every: Seconds = 10.0

    def __post_init__(self) -> None:
        try:
            fields = [f for _, f, _, _ in string.Formatter().parse(self.template) if f is not None]
        except ValueError:  # a lone brace
            fields = []
        if fields != ["robot"]:
            raise ValueError(f"the topic template {self.template!r} must hold {{robot}} once and nothing else in braces, e.g. /vrpn_mocap/{{robot}}/pose")
        check_topic(self.template.format(robot="r0"))

    def frame(self) -> FrameSettings:
        return FrameSettings(heading_offset=self.heading_offset, heading_sign=self.heading_sign, origin=self.origin)


class Ros2TrackerSettings(Ros2TrackerOptions, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``swarm ros2 tracker``'s settings: robot -> PoseStamped topic (given, or from ``template`` for ``robots``)."""

    swarm: Name = "demo"
    bodies: dict[Name, str] = msgspec.field(default_factory=dict)
    robots: list[Name] = msgspec.field(default_factory=list)

    def __post_init__(self) -> None:
        super().__post_init__()
        topics = self.topics()
        if not topics:
            raise ValueError("give the bodies (--body r0=/vrpn_mocap/r0/pose) or the robots of the template (--robots r0,r1)")
        seen: dict[str, str] = {}
        for robot, topic in topics.items():
            check_topic(topic)
            if topic in seen:
                raise ValueError(f"robots {seen[topic]} and {robot} both have the topic {topic}: give each robot its own body")
            seen[topic] = robot

    def topics(self) -> dict[str, str]:
        """robot -> its body's PoseStamped topic."""
        out = {r: self.template.format(robot=r) for r in self.robots}
        return out | dict(self.bodies)


class Ros2Tracker:
    """The ``swarm ros2 tracker`` service on an open Zenoh session."""

    def __init__(self, session: zenoh.Session, s: Ros2TrackerSettings) -> None:
        self.session = session
        self.s = s
        self.keys = Keys(s.swarm)
        self.frame = s.frame()
        self.stats = {k: 0 for k in COUNTERS}
        self.heard: dict[str, float] = {}  # robot -> when its body was last heard [monotonic s]
        self.lost: set[str] = set()
        self._lock = threading.Lock()
        self._malformed = Rejections(logger=log)

    def counters(self) -> dict[str, int]:
        return dict(self.stats)

    def _on_pose(self, robot: str, poses: PosePublisher, payload: bytes, key: str) -> None:
        with self._lock:
            self.stats["samples"] += 1
            try:
                p = decode_pose_stamped(payload)
            except CdrError as exc:
                self.stats["malformed"] += 1
                self._malformed.add(key, "malformed", str(exc))  # one warning line per key at most every 5 s, with the count
                return
            arena = to_arena(self.frame, p.x, p.y, p.theta)
            if arena is None:
                self.stats["non_finite"] += 1
                return
            self.heard[robot] = time.monotonic()
            if robot in self.lost:
                self.lost.discard(robot)
                log.info("robot %s seen again", robot)
            # our clock on arrival, as SwisTrack's frames: a mocap driver may stamp in its own time base
            if poses.publish([(robot, *arena)], poses.stamp(time.time())):
                self.stats["poses"] += 1

    def _look_for_lost(self, started: float) -> None:
        now = time.monotonic()
        with self._lock:
            for robot in self.s.topics():
                last = self.heard.get(robot, started)
                if now - last >= self.s.lost_after and robot not in self.lost:
                    self.lost.add(robot)
                    self.stats["lost_robots"] += 1
                    log.warning("robot %s: its body not heard for %.1f s: lost", robot, now - last)

    def run(self, stop: threading.Event) -> dict[str, int]:
        """Until ``stop``: subscribe every body's topic, publish poses; returns the counters."""
        with ExitStack() as stack:
            stack.enter_context(self.session.liveliness().declare_token(self.keys.world("tracker")))  # for swarm status
            poses = PosePublisher(self.session, self.keys, stack)
            node = RosNode(self.session, stack, self.s.transport, self.s.domain, "", "swarm_tracker")
            for robot, topic in self.s.topics().items():
                node.subscription(topic, POSE_STAMPED, lambda payload, key, r=robot: self._on_pose(r, poses, payload, key))
            started = time.monotonic()
            status_at = started + self.s.status_every
            while not stop.wait(min(0.1, self.s.lost_after / 4)):
                self._look_for_lost(started)
                if time.monotonic() >= status_at:
                    status_at += self.s.status_every
                    log.info("ros2 tracker status: %s", self.counters())
            self.stats["refused_poses"] = poses.refused
        counters = self.counters()
        log.info("ros2 tracker final: %s", counters)
        return counters
