"""A ROS 2 robot on DDS for the tests: a Cyclone DDS participant (the ``cyclonedds`` binding of Eclipse Cyclone DDS,
code we did not write) using ROS 2's DDS names, as a robot on Cyclone or Fast DDS appears to zenoh-plugin-ros2dds.

Topics are ``rt/<topic>``; types ``<pkg>::msg::dds_::<Type>_`` with the ROS 2 message's fields in order, so
the CDR on the wire is what a ROS 2 node sends. DDS discovery is unicast on loopback (``CYCLONEDDS_URI``,
:func:`loopback_config`): no multicast, nothing off this machine.
"""

# no `from __future__ import annotations`: cyclonedds reads the fields' types at class creation

import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.core import Policy, Qos
from cyclonedds.idl.types import array, float64, int32, sequence, uint8, uint32
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3 = field(default_factory=Vector3)
    angular: Vector3 = field(default_factory=Vector3)


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32 = 0
    nanosec: uint32 = 0


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0
    w: float64 = 1.0


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose = field(default_factory=Pose)
    covariance: array[float64, 36] = field(default_factory=lambda: [0.0] * 36)


@dataclass
class TwistWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::TwistWithCovariance_"):
    twist: Twist = field(default_factory=Twist)
    covariance: array[float64, 36] = field(default_factory=lambda: [0.0] * 36)


@dataclass
class Odometry(IdlStruct, typename="nav_msgs::msg::dds_::Odometry_"):
    header: Header = field(default_factory=Header)
    child_frame_id: str = ""
    pose: PoseWithCovariance = field(default_factory=PoseWithCovariance)
    twist: TwistWithCovariance = field(default_factory=TwistWithCovariance)


@dataclass
class PoseStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseStamped_"):
    header: Header = field(default_factory=Header)
    pose: Pose = field(default_factory=Pose)


@dataclass
class Gid(IdlStruct, typename="rmw_dds_common::msg::dds_::Gid_"):
    data: array[uint8, 16] = field(default_factory=lambda: [0] * 16)


@dataclass
class NodeEntitiesInfo(IdlStruct, typename="rmw_dds_common::msg::dds_::NodeEntitiesInfo_"):
    node_namespace: str = ""
    node_name: str = ""
    reader_gid_seq: sequence[Gid] = field(default_factory=list)
    writer_gid_seq: sequence[Gid] = field(default_factory=list)


@dataclass
class ParticipantEntitiesInfo(IdlStruct, typename="rmw_dds_common::msg::dds_::ParticipantEntitiesInfo_"):
    gid: Gid = field(default_factory=Gid)
    node_entities_info_seq: sequence[NodeEntitiesInfo] = field(default_factory=list)


def gid_of(entity) -> Gid:  # type: ignore[no-untyped-def]
    """A DDS entity's GUID as ROS 2 writes it in its graph (Iron on: the 16 bytes)."""
    return Gid(data=list(entity.guid.bytes))


def loopback_config(folder: Path) -> str:
    """A ``CYCLONEDDS_URI`` for DDS discovery by unicast on 127.0.0.1 only (set before a participant is made)."""
    path = folder / "cyclonedds.xml"
    path.write_text(
        "<CycloneDDS><Domain id=\"any\"><General><Interfaces><NetworkInterface address=\"127.0.0.1\"/></Interfaces>"
        "<AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex>"
        "<MaxAutoParticipantIndex>50</MaxAutoParticipantIndex><Peers><Peer address=\"127.0.0.1\"/></Peers></Discovery>"
        "</Domain></CycloneDDS>"
    )
    return path.as_uri()


class DdsRobot:
    """A ROS 2 base on DDS: ``rt/<ns>/cmd_vel`` (Twist) in, a unicycle integrated at ``rate`` Hz, ``rt/<ns>/odom``
    (Odometry) and the mocap ``rt/vrpn_mocap/<name>/pose`` (PoseStamped) out. ``commands``: (u, omega, when) of every
    twist it received, in order; ``odometry`` false stops its odometry (a driver that hangs)."""

    def __init__(self, domain: int, name: str = "r2", pose: tuple[float, float, float] = (0.0, 0.0, 0.0), rate: float = 20.0) -> None:
        self.dp = DomainParticipant(domain)
        self.cmd = DataReader(self.dp, Topic(self.dp, f"rt/{name}/cmd_vel", Twist))
        self.odom = DataWriter(self.dp, Topic(self.dp, f"rt/{name}/odom", Odometry))
        self.mocap = DataWriter(self.dp, Topic(self.dp, f"rt/vrpn_mocap/{name}/pose", PoseStamped))
        # what makes a participant a ROS 2 node (rmw's graph, which the bridge follows): its node and entities on
        # ros_discovery_info, reliable and transient-local as rmw publishes it
        graph_qos = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.Durability.TransientLocal, Policy.History.KeepLast(1))
        self.graph = DataWriter(self.dp, Topic(self.dp, "ros_discovery_info", ParticipantEntitiesInfo), qos=graph_qos)
        node = NodeEntitiesInfo(node_namespace="/" + name, node_name="base", reader_gid_seq=[gid_of(self.cmd)],
                                writer_gid_seq=[gid_of(self.odom), gid_of(self.mocap)])  # fmt: skip
        self.graph.write(ParticipantEntitiesInfo(gid=gid_of(self.dp), node_entities_info_seq=[node]))
        self.pose = pose
        self.start = pose
        self.rate = rate
        self.commands: list[tuple[float, float, float]] = []
        self.odometry = True
        self._twist = (0.0, 0.0)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> "DdsRobot":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)

    def _run(self) -> None:
        dt = 1.0 / self.rate
        while not self._stop.is_set():
            for t in self.cmd.take(N=100):
                self._twist = (t.linear.x, t.angular.z)
                self.commands.append((t.linear.x, t.angular.z, time.monotonic()))
            u, w = self._twist
            x, y, th = self.pose
            self.pose = (x + u * math.cos(th) * dt, y + u * math.sin(th) * dt, math.remainder(th + w * dt, 2 * math.pi))
            now = time.time()
            stamp = Time(sec=int(now), nanosec=int((now % 1) * 1e9))
            x, y, th = self.pose
            q = Quaternion(z=math.sin(th / 2), w=math.cos(th / 2))
            if self.odometry:
                x0, y0, th0 = self.start
                c, s = math.cos(th0), math.sin(th0)
                ox, oy = c * (x - x0) + s * (y - y0), -s * (x - x0) + c * (y - y0)
                oq = Quaternion(z=math.sin((th - th0) / 2), w=math.cos((th - th0) / 2))
                self.odom.write(Odometry(header=Header(stamp=stamp, frame_id="odom"), child_frame_id="base_link",
                                         pose=PoseWithCovariance(pose=Pose(position=Point(x=ox, y=oy), orientation=oq)),
                                         twist=TwistWithCovariance(twist=Twist(linear=Vector3(x=u), angular=Vector3(z=w)))))  # fmt: skip
            self.mocap.write(PoseStamped(header=Header(stamp=stamp, frame_id="world"), pose=Pose(position=Point(x=x, y=y), orientation=q)))
            self._stop.wait(dt)
