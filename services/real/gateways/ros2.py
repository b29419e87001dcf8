"""``swarm ros2 robot``: one ROS 2 robot behind its robot's keys: our ``cmd_vel`` -> its ``cmd_vel``, its ``odom`` -> our ``odom``.

A gateway is a protocol, a link and the drive model, as the Khepera III's: the ROS 2 messages in CDR
(:mod:`services.real.protocols.ros2`, sans-IO), a ROS 2 node on our Zenoh session
(:class:`~services.real.links.ros2.RosNode`: rmw_zenoh natively, or DDS through zenoh-plugin-ros2dds),
and every command from the one :class:`~services.real.drive.DriveModel`. A ROS 2 base takes a twist, not
wheel speeds, so the drive model's wheel command (deadman, per-wheel velocity limit with the curvature
kept, acceleration limit on the command's own clock) goes out as the twist of those wheels:
``u = (l + r) / 2``, ``omega = (r - l) / axle``. A twist is sent as it arrives; every ``1 / rate`` seconds,
twists or none, the drive model's command is sent again (the deadman is looked at there: a lost agent's robot
gets zero within a period of ``cmd_timeout``); never two commands closer than ``min_period`` (the
:class:`~services.real.drive.CommandClock`, the Khepera III gateway's rule). Zero on every
exit it can catch; :func:`stop_robot` is the launcher's last resort for a gateway that died without one.

The robot's ``nav_msgs/Odometry`` becomes our ``Odometry``: the measured body twist and the pose in its
odometry frame, stamped with our clock on arrival (a ROS 2 robot may stamp in its own time base, e.g. a
simulator's). A payload that is not the type's CDR, or holds NaN, is counted (``malformed_odometry``) and
dropped, never a crash.
"""

from __future__ import annotations

import logging
import threading
import time
from contextlib import ExitStack
from typing import Annotated, Literal

import msgspec
import zenoh

from schemas.codec import Publication, Rejections
from schemas.keys import Keys
from services.config.settings import Name, Seconds
from services.real.drive import CommandClock, DriveModel, DriveSettings
from services.real.gateways.commands import Commands
from services.real.links.ros2 import RosNode, RosPublisher
from services.real.protocols.ros2 import ODOMETRY, TWIST, TWIST_STAMPED, CdrError, Transport, decode_odometry, encode_twist, qualify

log = logging.getLogger("swarm.ros2")
COUNTERS = ("periods", "late_periods", "twist_commands", "arrival_commands", "odometry", "malformed_odometry")
Domain = Annotated[int, msgspec.Meta(ge=0, le=232, description="ROS_DOMAIN_ID")]


class Ros2RobotOptions(DriveSettings, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Everything about driving a ROS 2 robot but its name: the lab file's ``[gateway]`` of a ``kind = "ros2"`` robot.

    The drive's limits (:class:`DriveSettings`: axle [m], max_speed [m/s per wheel], max_accel, cmd_timeout);
    ``namespace`` the robot's ROS 2 namespace ("" -> ``/<robot>``); ``cmd_vel``, ``odom`` its topics (relative to
    the namespace unless they start with ``/``); ``twist``: ``plain`` (``geometry_msgs/Twist``: TurtleBot, e-puck2)
    or ``stamped`` (``TwistStamped``: ros2_control's diff_drive_controller from Jazzy on); ``transport``; ``domain``
    (ROS_DOMAIN_ID); ``rate`` [Hz] periodic commands; ``min_period`` [s] the shortest time between two commands."""

    namespace: str = ""
    cmd_vel: str = "cmd_vel"
    odom: str = "odom"
    twist: Literal["plain", "stamped"] = "plain"
    frame_id: str = "base_link"
    transport: Transport = "rmw_zenoh"
    domain: Domain = 0
    rate: Annotated[float, msgspec.Meta(ge=1.0, le=500.0)] = 20.0
    min_period: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.0
    status_every: Seconds = 10.0

    def __post_init__(self) -> None:
        if self.rate * self.cmd_timeout < 2.0:
            raise ValueError(f"rate {self.rate:g} Hz looks at the {self.cmd_timeout:g} s deadman less than twice within it: "
                             f"give rate >= {2.0 / self.cmd_timeout:g} Hz or a longer cmd_timeout")  # fmt: skip
        if self.min_period > 1.0 / self.rate:
            raise ValueError(f"min_period {self.min_period:g} s is longer than the command period of {1.0 / self.rate:g} s")
        if self.namespace:
            if not self.namespace.startswith("/"):
                raise ValueError(f"namespace {self.namespace!r}: a ROS 2 namespace starts with / (/{self.namespace})")
            qualify(self.namespace, "x")  # a bad namespace is refused here, not at the first command


class Ros2GatewaySettings(Ros2RobotOptions, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``swarm ros2 robot``'s settings: the robot's bus name, the swarm, the options."""

    robot: Name
    swarm: Name = "demo"

    def __post_init__(self) -> None:
        super().__post_init__()
        try:
            self.topics()
        except ValueError as exc:
            raise ValueError(f"robot {self.robot}: {exc} (give its ROS 2 namespace: namespace = \"/r_0\")") from None

    def topics(self) -> tuple[str, str]:
        """The robot's fully qualified ``cmd_vel`` and ``odom`` topics."""
        ns = self.namespace or f"/{self.robot}"
        return qualify(ns, self.cmd_vel), qualify(ns, self.odom)

    @property
    def twist_type(self) -> str:
        return TWIST_STAMPED if self.twist == "stamped" else TWIST


def twist_of(s: DriveSettings, wheels: tuple[float, float]) -> tuple[float, float]:
    """Wheel speeds (left, right) [m/s] -> the body twist (u [m/s], omega [rad/s]) a ROS 2 base is sent."""
    left, right = wheels
    return 0.5 * (left + right), (right - left) / s.axle


class Ros2Gateway:
    """The ``swarm ros2 robot`` service on an open Zenoh session."""

    def __init__(self, session: zenoh.Session, s: Ros2GatewaySettings) -> None:
        self.session = session
        self.s = s
        self.keys = Keys(s.swarm)
        self.stats = {k: 0 for k in COUNTERS}
        self.commands = Commands(DriveModel(s, 1.0 / s.rate), s.robot)
        self._odom: Publication | None = None
        self._malformed = Rejections(logger=log)  # the robot's CDR refused (not the twists': those are self.commands.rejections)

    def counters(self) -> dict[str, int]:
        """The gateway's counters, its drive model's, and the twists refused (bad payloads and non-finite values)."""
        return {**self.stats, **self.commands.counters()}

    def _on_odom(self, payload: bytes, key: str) -> None:
        try:
            o = decode_odometry(payload)
        except CdrError as exc:
            self.stats["malformed_odometry"] += 1
            self._malformed.add(key, "malformed", str(exc))  # one warning line per key at most every 5 s, with the count
            return
        pub = self._odom  # (None from the exit on: a sample arriving then is dropped, not sent on an undeclared key)
        if pub is None:
            return
        try:
            pub.send(robot=self.s.robot, t=time.time(), u=o.u, omega=o.omega, x=o.x, y=o.y, theta=o.theta)
        except ValueError as exc:  # what the wire contract refuses (the decoder should have): counted, never raised here
            self.stats["malformed_odometry"] += 1
            log.warning("%s: odometry not sent: %s", self.s.robot, exc)
            return
        self.stats["odometry"] += 1

    def _send(self, pub: RosPublisher, wheels: tuple[float, float]) -> None:
        u, omega = twist_of(self.s, wheels)
        pub.publish(encode_twist(u, omega, stamped=self.s.twist == "stamped", t=time.time(), frame_id=self.s.frame_id))

    def run(self, stop: threading.Event) -> dict[str, int]:
        cmd_topic, odom_topic = self.s.topics()
        with ExitStack() as stack:
            odom_pub = stack.enter_context(self.session.declare_publisher(self.keys.odom(self.s.robot), congestion_control=zenoh.CongestionControl.BLOCK))
            self._odom = Publication("odom", odom_pub.put)
            node = RosNode(self.session, stack, self.s.transport, self.s.domain, self.s.namespace or f"/{self.s.robot}", f"swarm_gateway_{self.s.robot.replace('-', '_')}")
            twist_pub = node.publisher(cmd_topic, self.s.twist_type)
            node.subscription(odom_topic, ODOMETRY, self._on_odom)
            stack.enter_context(self.session.declare_subscriber(self.keys.cmd_vel(self.s.robot), self.commands.on_sample))
            stack.enter_context(self.session.liveliness().declare_token(self.keys.alive(self.s.robot, "gateway")))
            try:
                self._drive(twist_pub, stop)
            finally:
                self._send(twist_pub, self.commands.stop())  # whatever ended the loop, the robot is told to stop
            self._odom = None
        counters = self.counters()
        log.info("%s: ros2 gateway final: %s", self.s.robot, counters)
        return counters

    def _drive(self, pub: RosPublisher, stop: threading.Event) -> None:
        period = 1.0 / self.s.rate
        self._send(pub, self.commands.stop())  # a robot may still have an old command: zero first (sent outside the lock, as every command)
        clock = CommandClock(period, self.s.min_period, time.monotonic() + period)
        status_at = time.monotonic() + self.s.status_every
        while not stop.is_set():
            if time.monotonic() >= status_at:
                status_at = time.monotonic() + self.s.status_every
                log.info("%s: ros2 gateway status: %s", self.s.robot, self.counters())
            due = self.commands.due(clock, stop)
            if due is None:
                continue
            action, now = due
            if action == "period":
                if clock.period_begins(now):
                    self.stats["late_periods"] += 1
                self.stats["periods"] += 1
            wheels = self.commands.command()
            clock.sent(time.monotonic())
            self._send(pub, wheels)
            self.stats["twist_commands"] += 1
            if action == "arrival":
                self.stats["arrival_commands"] += 1


def stop_robot(session: zenoh.Session, s: Ros2GatewaySettings, repeats: int = 3, timeout: float = 2.0) -> bool:
    """The last resort for a robot whose gateway died without its exit (SIGKILL, a crash): zero twists on its
    ``cmd_vel``, taken from the drive model like every command, from a node of ``session`` (a few times). True when a
    subscriber of that topic (the robot's, or the DDS bridge's route to it) matched within ``timeout`` [s] and so was
    sent them; False: nobody heard them (the router or the robot is gone), the robot may still be driving."""
    cmd_topic, _ = s.topics()
    with ExitStack() as stack:
        node = RosNode(session, stack, s.transport, s.domain, s.namespace or f"/{s.robot}", f"swarm_stop_{s.robot.replace('-', '_')}")
        pub = node.publisher(cmd_topic, s.twist_type)
        heard = pub.wait_matched(timeout)
        zero = DriveModel(s, 1.0 / s.rate).stop(time.monotonic())
        for _ in range(repeats):
            u, omega = twist_of(s, zero)
            pub.publish(encode_twist(u, omega, stamped=s.twist == "stamped", t=time.time(), frame_id=s.frame_id))
            time.sleep(0.05)
    return heard
