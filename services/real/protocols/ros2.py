"""ROS 2 on the wire, sans-IO: CDR payloads of the messages a lab meets, rmw_zenoh's keys, attachments and graph tokens.

Two transports carry the same CDR payloads:

- **rmw_zenoh** (ROS 2's Zenoh middleware; its ``docs/design.md`` is the specification): a topic's data key
  is ``<domain>/<topic without its leading slash>/<DDS type name>/<RIHS01 type hash>`` (exact: a sample of
  the right type with another hash is never delivered); each sample carries a 33-byte attachment
  (sequence number, source timestamp [ns], the publisher's 16-byte GID); a node and each of its publishers
  and subscriptions is a liveliness token under ``@ros2_lv/<domain>/...`` (the ROS 2 graph), names with
  ``/`` mangled to ``%``.
- **DDS through zenoh-plugin-ros2dds** (robots on Fast DDS or Cyclone DDS): the plugin routes a ROS 2
  topic to the Zenoh key named after it (``/r0/cmd_vel`` -> ``r0/cmd_vel``), CDR payloads, no attachment.

The message types, their CDR serialisation and their type hashes come from ``rosbags`` (its ``ros2_jazzy``
store: the definitions a Jazzy robot was built with), not from code of ours. Decoding is strict: a payload
that is not the type's CDR, or that carries a non-finite number, raises :class:`CdrError` (one exception
type, whatever went wrong inside the deserialiser), so a gateway counts it and carries on.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from functools import cache
from typing import Any, Literal

TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_WITH_COVARIANCE_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
TYPES = (TWIST, TWIST_STAMPED, ODOMETRY, POSE_STAMPED, POSE_WITH_COVARIANCE_STAMPED)
# [rad^2] the heading variance of an estimate that has none (a neighbour's position only): "unknown" in ROS 2's
# convention of a large variance for a variable not estimated (robot_localization's; RViz draws the position's
# ellipse either way)
UNKNOWN_VARIANCE = 1e6
Transport = Literal["rmw_zenoh", "dds"]
TRANSPORTS: tuple[Transport, ...] = ("rmw_zenoh", "dds")
# rmw_zenoh's default for a publisher or subscription of the ROS 2 default profile (reliable, volatile, keep
# last 10): the fields it leaves empty are its defaults (reliability:durability:history:deadline:lifespan:liveliness)
DEFAULT_QOS = "::,10:,:,:,,"
ATTACHMENT = struct.Struct("<qqB16s")  # sequence number, source timestamp [ns], GID length (16), GID
GID_SIZE = 16
LIVELINESS = "@ros2_lv"
# [m, m/s, rad/s] a finite value beyond this is no robot's (1e308 is finite, and two of them overflow a sum on the
# consumer's side, e.g. the fast finiteness test of schemas.messages): refused here as malformed
LARGEST = 1e9


class CdrError(ValueError):
    """A payload that is not the CDR of its type, or carries a non-finite number."""


@cache
def typestore() -> Any:
    """rosbags' type store of ROS 2 Jazzy (loaded once: ~0.1 s)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


@cache
def type_hash(ros_type: str) -> str:
    """``RIHS01_<64 hex digits>``: the type's hash as Jazzy computes it (rmw_zenoh puts it in every key)."""
    return str(typestore().hash_rihs01(ros_type))


def dds_type_name(ros_type: str) -> str:
    """``geometry_msgs/msg/Twist`` -> ``geometry_msgs::msg::dds_::Twist_`` (the DDS name rmw_zenoh and DDS use)."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def check_topic(topic: str) -> str:
    """A fully qualified ROS 2 topic name (``/r0/cmd_vel``); ValueError says what is wrong with another."""
    if not topic.startswith("/") or topic.endswith("/") or "//" in topic:
        raise ValueError(f"a ROS 2 topic is a fully qualified name like /r0/cmd_vel, not {topic!r}")
    for part in topic[1:].split("/"):
        if not (part[0].isalpha() or part[0] == "_") or not all(c.isalnum() or c == "_" for c in part):
            raise ValueError(f"ROS 2 topic {topic!r}: each part starts with a letter and holds letters, digits and _ only")
    return topic


def qualify(namespace: str, topic: str) -> str:
    """A topic relative to ``namespace`` (``cmd_vel`` in ``/r0`` -> ``/r0/cmd_vel``); an absolute one unchanged."""
    if topic.startswith("/"):
        return check_topic(topic)
    ns = namespace.rstrip("/")
    return check_topic(f"{ns}/{topic}" if ns.startswith("/") else f"/{ns}/{topic}" if ns else f"/{topic}")


def data_key(transport: Transport, domain: int, topic: str, ros_type: str) -> str:
    """The Zenoh key a ROS 2 topic's samples travel on."""
    name = check_topic(topic)[1:]
    if transport == "dds":
        return name  # zenoh-plugin-ros2dds: the key is the topic's name
    return f"{domain}/{name}/{dds_type_name(ros_type)}/{type_hash(ros_type)}"


def mangle(name: str) -> str:
    """rmw_zenoh's liveliness tokens hold names with ``/`` as ``%`` (a name is one key chunk); empty is ``%``."""
    return name.replace("/", "%") if name else "%"


@dataclass(frozen=True)
class NodeId:
    """One ROS 2 node in rmw_zenoh's graph: its session's Zenoh id (hex), its node id in that session."""

    domain: int
    zid: str
    node: int
    namespace: str  # "" or "/r0"
    name: str

    def token(self) -> str:
        """The node's liveliness token (kind NN; the node's id twice, as rmw_zenoh writes it)."""
        return f"{LIVELINESS}/{self.domain}/{self.zid}/{self.node}/{self.node}/NN/%/{mangle(self.namespace)}/{mangle(self.name)}"

    def endpoint_token(self, entity: int, kind: Literal["MP", "MS"], topic: str, ros_type: str, qos: str = DEFAULT_QOS) -> str:
        """A publisher's (MP) or subscription's (MS) liveliness token: what ``ros2 topic list`` is made of."""
        return (
            f"{LIVELINESS}/{self.domain}/{self.zid}/{self.node}/{entity}/{kind}/%/{mangle(self.namespace)}/{mangle(self.name)}"
            f"/{mangle(check_topic(topic))}/{mangle(dds_type_name(ros_type))}/{type_hash(ros_type)}/{qos}"
        )


def gid(zid: str, node: int, entity: int) -> bytes:
    """A publisher's 16-byte GID, unique in the graph: derived from its session's id and its entity id."""
    z = bytes.fromhex(zid.rjust(32, "0"))[-GID_SIZE:]
    tail = struct.pack("<II", node, entity)
    return z[: GID_SIZE - len(tail)] + tail


def attachment(seq: int, stamp_ns: int, publisher_gid: bytes) -> bytes:
    """rmw_zenoh's per-sample attachment: sequence number, source timestamp [ns], GID (33 bytes)."""
    return ATTACHMENT.pack(seq, stamp_ns, GID_SIZE, publisher_gid)


def read_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp [ns], GID) of an attachment; CdrError for another layout."""
    if len(data) != ATTACHMENT.size or data[16] != GID_SIZE:
        raise CdrError(f"an rmw_zenoh attachment is {ATTACHMENT.size} bytes with a GID of {GID_SIZE}, got {len(data)} bytes")
    seq, t, _, g = ATTACHMENT.unpack(data)
    return seq, t, g


# -- messages ------------------------------------------------------------------------------------------------------


def _split(t: float) -> tuple[int, int]:
    sec = math.floor(t)
    return int(sec), min(int(round((t - sec) * 1e9)), 999_999_999)


def _header(t: float, frame_id: str) -> Any:
    ts = typestore().types
    sec, nanosec = _split(t)
    return ts["std_msgs/msg/Header"](stamp=ts["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id)


def yaw_quaternion(theta: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of the rotation by ``theta`` [rad] about z."""
    return 0.0, 0.0, math.sin(0.5 * theta), math.cos(0.5 * theta)


def quaternion_yaw(x: float, y: float, z: float, w: float) -> float:
    """Heading [rad] in (-pi, pi] of a quaternion (the rotation's yaw, ZYX convention), of any norm (the form
    ``w^2 + x^2 - y^2 - z^2`` rather than ``1 - 2 (y^2 + z^2)``: a driver's quaternion need not be unit);
    CdrError for a zero one, which is no rotation."""
    scale = max(abs(x), abs(y), abs(z), abs(w))
    if not scale > 1e-6:
        raise CdrError("a zero quaternion has no heading")
    x, y, z, w = x / scale, y / scale, z / scale, w / scale  # a quaternion of 1e200 would overflow the products
    return math.atan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


def encode_twist(u: float, omega: float, *, stamped: bool = False, t: float = 0.0, frame_id: str = "base_link") -> bytes:
    """``Twist`` (or ``TwistStamped`` stamped ``t`` [s, Unix time]) of forward speed ``u`` [m/s], turn rate ``omega`` [rad/s]."""
    ts = typestore().types
    v3 = ts["geometry_msgs/msg/Vector3"]
    twist = ts[TWIST](linear=v3(x=float(u), y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=float(omega)))
    if stamped:
        return bytes(typestore().serialize_cdr(ts[TWIST_STAMPED](header=_header(t, frame_id), twist=twist), TWIST_STAMPED))
    return bytes(typestore().serialize_cdr(twist, TWIST))


def encode_pose_stamped(x: float, y: float, theta: float, t: float, frame_id: str = "world") -> bytes:
    """``PoseStamped`` of a planar pose [m, m, rad] stamped ``t`` [s, Unix time]."""
    ts = typestore().types
    qx, qy, qz, qw = yaw_quaternion(theta)
    pose = ts["geometry_msgs/msg/Pose"](
        position=ts["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
        orientation=ts["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
    )
    return bytes(typestore().serialize_cdr(ts[POSE_STAMPED](header=_header(t, frame_id), pose=pose), POSE_STAMPED))


def encode_pose_with_covariance(x: float, y: float, cov: Any, t: float, frame_id: str = "world") -> bytes:
    """``PoseWithCovarianceStamped`` of a planar position estimate: mean ``x``, ``y`` [m] and its covariance ``cov``
    (2, 2) [m^2] in the x/y block of the 6 x 6 (row-major x, y, z, roll, pitch, yaw); z, roll and pitch exact (a
    planar estimate: variance 0), the heading not estimated (identity orientation, variance
    :data:`UNKNOWN_VARIANCE`); stamped ``t`` [s]."""
    import numpy as np

    ts = typestore().types
    c = np.zeros((6, 6))
    c[:2, :2] = cov
    c[5, 5] = UNKNOWN_VARIANCE
    pose = ts["geometry_msgs/msg/Pose"](
        position=ts["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
        orientation=ts["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
    )
    msg = ts[POSE_WITH_COVARIANCE_STAMPED](header=_header(t, frame_id), pose=ts["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=c.ravel()))
    return bytes(typestore().serialize_cdr(msg, POSE_WITH_COVARIANCE_STAMPED))


def encode_odometry(t: float, x: float, y: float, theta: float, u: float, omega: float, frame_id: str = "odom") -> bytes:
    """``Odometry`` (a test's robot and the fakes): the pose in the odometry frame and the body twist."""
    import numpy as np

    ts = typestore().types
    qx, qy, qz, qw = yaw_quaternion(theta)
    v3 = ts["geometry_msgs/msg/Vector3"]
    msg = ts[ODOMETRY](
        header=_header(t, frame_id),
        child_frame_id="base_link",
        pose=ts["geometry_msgs/msg/PoseWithCovariance"](
            pose=ts["geometry_msgs/msg/Pose"](
                position=ts["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
                orientation=ts["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
            ),
            covariance=np.zeros(36),
        ),
        twist=ts["geometry_msgs/msg/TwistWithCovariance"](
            twist=ts[TWIST](linear=v3(x=float(u), y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=float(omega))), covariance=np.zeros(36)
        ),
    )
    return bytes(typestore().serialize_cdr(msg, ODOMETRY))


def _decode(data: bytes, ros_type: str) -> Any:
    if len(data) < 4 or data[0] != 0 or data[1] not in (0, 1):
        raise CdrError(f"not a {ros_type} CDR payload: its encapsulation header is {bytes(data[:4]).hex() or 'missing'}")
    try:
        return typestore().deserialize_cdr(data, ros_type)
    except Exception as exc:  # rosbags raises struct.error, IndexError, UnicodeDecodeError, ...: one kind here
        raise CdrError(f"not a {ros_type} CDR payload ({len(data)} bytes): {type(exc).__name__}: {exc}") from None


def _finite(what: str, *values: float) -> None:
    if not all(math.isfinite(v) for v in values):  # (not a sum: inf - inf and 1e308 + 1e308 raise in math.fsum)
        raise CdrError(f"{what} holds a non-finite number: {values}")


def _stamp(header: Any) -> float:
    return int(header.stamp.sec) + int(header.stamp.nanosec) * 1e-9


@dataclass(frozen=True)
class PlanarPose:
    """A decoded pose: stamp [s, Unix time], x, y [m], heading [rad], its frame."""

    t: float
    x: float
    y: float
    theta: float
    frame_id: str


@dataclass(frozen=True)
class PlanarOdometry:
    """A decoded ``Odometry``: stamp [s], the pose in the odometry frame [m, m, rad], body twist u [m/s], omega [rad/s]."""

    t: float
    x: float
    y: float
    theta: float
    u: float
    omega: float


def decode_twist(data: bytes, *, stamped: bool = False) -> tuple[float, float]:
    """(u [m/s], omega [rad/s]) of a ``Twist`` or ``TwistStamped``."""
    m = _decode(data, TWIST_STAMPED if stamped else TWIST)
    tw = m.twist if stamped else m
    u, omega = float(tw.linear.x), float(tw.angular.z)
    _finite("Twist", u, omega, tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y)
    if max(abs(u), abs(omega)) > LARGEST:
        raise CdrError(f"Twist out of any robot's range (|u|, |omega| > {LARGEST:g}): {(u, omega)}")
    return u, omega


def decode_pose_stamped(data: bytes) -> PlanarPose:
    """The planar pose of a ``PoseStamped`` (heading = the orientation's yaw)."""
    m = _decode(data, POSE_STAMPED)
    p, q = m.pose.position, m.pose.orientation
    _finite("PoseStamped", p.x, p.y, p.z, q.x, q.y, q.z, q.w)
    out = PlanarPose(_stamp(m.header), float(p.x), float(p.y), quaternion_yaw(q.x, q.y, q.z, q.w), str(m.header.frame_id))
    if max(abs(out.x), abs(out.y)) > LARGEST:
        raise CdrError(f"PoseStamped out of any arena (|x|, |y| > {LARGEST:g} m): {out}")
    return out


def decode_odometry(data: bytes) -> PlanarOdometry:
    """The planar pose and body twist of an ``Odometry``."""
    m = _decode(data, ODOMETRY)
    p, q, tw = m.pose.pose.position, m.pose.pose.orientation, m.twist.twist
    _finite("Odometry", p.x, p.y, q.x, q.y, q.z, q.w, tw.linear.x, tw.angular.z)
    out = PlanarOdometry(_stamp(m.header), float(p.x), float(p.y), quaternion_yaw(q.x, q.y, q.z, q.w), float(tw.linear.x), float(tw.angular.z))
    if max(abs(out.x), abs(out.y), abs(out.u), abs(out.omega)) > LARGEST:
        raise CdrError(f"Odometry out of any robot's range (|value| > {LARGEST:g}): {out}")
    return out
