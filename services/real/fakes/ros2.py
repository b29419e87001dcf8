"""``swarm fake-ros2``: fake ROS 2 robots on the swarm's Zenoh network, for ``swarm lab --fake`` and dry runs.

Each fake is a ROS 2 node (:class:`~services.real.links.ros2.RosNode`, rmw_zenoh or the DDS bridge's keys, as
its robot's settings say) that does what a ROS 2 base with a motion-capture body does: subscribes its
``cmd_vel`` (``Twist`` or ``TwistStamped``), moves as a unicycle whose wheels are limited to ``max_speed`` (both
scaled, curvature kept: :func:`agents.core.kinematics.wheel_speeds`), and every ``1 / rate`` s publishes its
``nav_msgs/Odometry`` (in the odometry frame that starts at its first pose) and its mocap ``PoseStamped`` (arena
frame) on its body's topic. Like a real base it keeps its last command while no new one comes: stopping it is
the gateway's job (the tests of the gateway's deadman read that). It is our own code on both sides of the wire;
the tests put hiroz and Cyclone DDS robots there instead (tests/ros2_rs, tests/dds_robot.py).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from contextlib import ExitStack
from typing import Annotated

import msgspec
import numpy as np
import zenoh

from agents.core.kinematics import KHEPERA3_AXLE, KHEPERA3_MAX_WHEEL_SPEED, euler_step, wheel_speeds
from services.config.settings import Finite, Settings
from services.real.gateways.ros2 import Domain, Ros2GatewaySettings
from services.real.links.ros2 import RosNode
from services.real.protocols.ros2 import ODOMETRY, POSE_STAMPED, CdrError, Transport, check_topic, decode_twist, encode_odometry, encode_pose_stamped

log = logging.getLogger("swarm.fake-ros2")


class FakeRos2Robot(Settings, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """One fake: its gateway's view of it (namespace, topics, twist flavour, transport, domain), its start pose
    [m, m, rad], its body's PoseStamped topic and the motion-capture system's transport and domain (the mocap
    driver's middleware, which need not be the robot's)."""

    robot: Ros2GatewaySettings
    pose: tuple[Finite, Finite, Finite] = (0.0, 0.0, 0.0)
    body: str
    body_transport: Transport = "rmw_zenoh"
    body_domain: Domain = 0

    def __post_init__(self) -> None:
        check_topic(self.body)


class FakeRos2Settings(Settings, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``swarm fake-ros2``: the robots, the wheel limit [m/s] and axle [m] of their bases, publications per second."""

    robots: list[FakeRos2Robot]
    max_speed: Annotated[float, msgspec.Meta(gt=0, le=5.0)] = KHEPERA3_MAX_WHEEL_SPEED
    axle: Annotated[float, msgspec.Meta(gt=0.01, le=2.0)] = KHEPERA3_AXLE
    rate: Annotated[float, msgspec.Meta(gt=0, le=500.0)] = 30.0

    def __post_init__(self) -> None:
        names = [r.robot.robot for r in self.robots]
        if not names or len(set(names)) != len(names):
            raise ValueError(f"give one or more distinct robots, not {names}")


class _Base:
    def __init__(self, node: RosNode, mocap: RosNode, f: FakeRos2Robot, s: FakeRos2Settings) -> None:
        cmd, odom = f.robot.topics()
        self.f, self.s = f, s
        self.stamped = f.robot.twist == "stamped"
        self.pose = f.pose
        self.twist = (0.0, 0.0)
        self.commands = 0
        self.malformed = 0
        self._lock = threading.Lock()
        self.odom = node.publisher(odom, ODOMETRY)
        self.body = mocap.publisher(f.body, POSE_STAMPED)
        node.subscription(cmd, f.robot.twist_type, self._on_cmd)

    def _on_cmd(self, payload: bytes, key: str) -> None:
        try:
            u, omega = decode_twist(payload, stamped=self.stamped)
        except CdrError:
            self.malformed += 1
            return
        left, right = wheel_speeds(u, omega, self.s.axle, self.s.max_speed)
        with self._lock:
            self.twist = (0.5 * (left + right), (right - left) / self.s.axle)
            self.commands += 1

    def step(self, dt: float, t: float) -> None:
        with self._lock:
            u, omega = self.twist
        x, y, th = (float(v) for v in euler_step(np.array(self.pose), np.float64(u), np.float64(omega), dt))
        self.pose = (x, y, th)
        x0, y0, th0 = self.f.pose
        c, s = math.cos(th0), math.sin(th0)
        ox, oy = c * (x - x0) + s * (y - y0), -s * (x - x0) + c * (y - y0)
        self.odom.publish(encode_odometry(t, ox, oy, math.remainder(self.pose[2] - th0, 2 * math.pi), u, omega))
        self.body.publish(encode_pose_stamped(x, y, self.pose[2], t))


class FakeRos2:
    """The ``swarm fake-ros2`` service on an open Zenoh session."""

    def __init__(self, session: zenoh.Session, s: FakeRos2Settings) -> None:
        self.session = session
        self.s = s
        self.bases: list[_Base] = []

    def counters(self) -> dict[str, int]:
        return {f"{b.f.robot.robot}_commands": b.commands for b in self.bases} | {"malformed": sum(b.malformed for b in self.bases)}

    def run(self, stop: threading.Event) -> dict[str, int]:
        with ExitStack() as stack:
            mocap: dict[tuple[str, int], RosNode] = {}  # one motion-capture driver's node per transport and domain
            for f in self.s.robots:
                r = f.robot
                node = RosNode(self.session, stack, r.transport, r.domain, r.namespace or f"/{r.robot}", "fake_base")
                where = (f.body_transport, f.body_domain)
                if where not in mocap:
                    mocap[where] = RosNode(self.session, stack, f.body_transport, f.body_domain, "", "fake_mocap")
                self.bases.append(_Base(node, mocap[where], f, self.s))
            period = 1.0 / self.s.rate
            last = time.monotonic()
            while not stop.wait(max(0.0, last + period - time.monotonic())):
                now = time.monotonic()
                dt, last = now - last, now
                t = time.time()
                for b in self.bases:
                    b.step(dt, t)
        counters = self.counters()
        log.info("fake ros2 final: %s", counters)
        return counters
