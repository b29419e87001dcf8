"""ROS 2 on the wire (sans-IO): CDR of the lab's messages through rosbags, rmw_zenoh's keys, tokens and attachments."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.real.protocols import ros2
from services.real.protocols.ros2 import CdrError


def test_type_hashes_are_jazzys() -> None:
    # the prefixes observed on the wire from a Jazzy node (the protocol facts this was built from): a wrong hash is never delivered
    seen = {ros2.TWIST: "9c45bf16fe09", ros2.TWIST_STAMPED: "5f0fcd4f81d5", ros2.ODOMETRY: "3cc97dc7fb75", ros2.POSE_STAMPED: "10f3786d7d40"}
    for t, prefix in seen.items():
        h = ros2.type_hash(t)
        assert h.startswith("RIHS01_" + prefix) and len(h) == 7 + 64, (t, h)


def test_keys_tokens_and_names_are_rmw_zenohs() -> None:
    h = ros2.type_hash(ros2.TWIST)
    assert ros2.data_key("rmw_zenoh", 0, "/r0/cmd_vel", ros2.TWIST) == f"0/r0/cmd_vel/geometry_msgs::msg::dds_::Twist_/{h}"
    assert ros2.data_key("rmw_zenoh", 7, "/cmd_vel", ros2.TWIST).startswith("7/cmd_vel/")
    assert ros2.data_key("dds", 0, "/r0/cmd_vel", ros2.TWIST) == "r0/cmd_vel"
    node = ros2.NodeId(0, "1f2e", 3, "/r0", "swarm_gateway_r0")
    assert node.token() == "@ros2_lv/0/1f2e/3/3/NN/%/%r0/swarm_gateway_r0"
    assert ros2.NodeId(0, "1f2e", 0, "", "swarm_view").token() == "@ros2_lv/0/1f2e/0/0/NN/%/%/swarm_view"
    assert node.endpoint_token(5, "MP", "/r0/cmd_vel", ros2.TWIST) == (
        f"@ros2_lv/0/1f2e/3/5/MP/%/%r0/swarm_gateway_r0/%r0%cmd_vel/geometry_msgs::msg::dds_::Twist_/{h}/::,10:,:,:,,"
    )
    assert ros2.qualify("/r0", "cmd_vel") == "/r0/cmd_vel"
    assert ros2.qualify("r0", "odom") == "/r0/odom"
    assert ros2.qualify("/r0", "/vrpn_mocap/r0/pose") == "/vrpn_mocap/r0/pose"
    for bad in ("r0/cmd_vel", "/r0/", "/r-0/cmd_vel", "/r0//x", "/0r/x"):
        with pytest.raises(ValueError):
            ros2.check_topic(bad)


def test_attachment_is_33_bytes_and_reads_back() -> None:
    g = ros2.gid("0123456789abcdef0123456789abcdef", 1, 2)
    assert len(g) == 16 and g != ros2.gid("0123456789abcdef0123456789abcdef", 1, 3)
    a = ros2.attachment(41, 1_700_000_000_123_456_789, g)
    assert len(a) == 33 and a[16] == 16
    assert struct.unpack_from("<qq", a) == (41, 1_700_000_000_123_456_789)
    assert ros2.read_attachment(a) == (41, 1_700_000_000_123_456_789, g)
    with pytest.raises(CdrError):
        ros2.read_attachment(a[:-1])


def test_messages_round_trip_in_cdr_little_endian() -> None:
    b = ros2.encode_twist(0.12, -0.5)
    assert b[:4] == b"\x00\x01\x00\x00" and len(b) == 4 + 6 * 8
    assert ros2.decode_twist(b) == (0.12, -0.5)
    s = ros2.encode_twist(0.12, -0.5, stamped=True, t=1700000000.25, frame_id="base_link")
    assert ros2.decode_twist(s, stamped=True) == (0.12, -0.5)
    with pytest.raises(CdrError):  # a TwistStamped is not a Twist: too long a header, fields misread as a string
        ros2.decode_twist(b, stamped=True)
    p = ros2.decode_pose_stamped(ros2.encode_pose_stamped(1.5, -2.0, 3.0, 1700000000.5, "world"))
    assert (p.x, p.y, p.t, p.frame_id) == (1.5, -2.0, 1700000000.5, "world") and math.isclose(p.theta, 3.0, abs_tol=1e-12)
    o = ros2.decode_odometry(ros2.encode_odometry(12.75, 0.3, 0.4, -1.0, 0.05, 0.2))
    assert (o.t, o.x, o.y, o.u, o.omega) == (12.75, 0.3, 0.4, 0.05, 0.2) and math.isclose(o.theta, -1.0, abs_tol=1e-12)


def test_yaw_of_any_quaternion_of_a_heading() -> None:
    for th in (-3.1, -1.0, 0.0, 0.7, 3.1):
        x, y, z, w = ros2.yaw_quaternion(th)
        assert math.isclose(ros2.quaternion_yaw(x, y, z, w), th, abs_tol=1e-12)
        assert math.isclose(ros2.quaternion_yaw(-x, -y, -z, -w), th, abs_tol=1e-12)  # q and -q: one rotation
        assert math.isclose(ros2.quaternion_yaw(2 * x, 2 * y, 2 * z, 2 * w), th, abs_tol=1e-12)  # a driver's quaternion need not be unit
    with pytest.raises(CdrError):
        ros2.quaternion_yaw(0.0, 0.0, 0.0, 0.0)


def test_a_non_finite_number_is_refused() -> None:
    for u, w in ((math.nan, 0.0), (0.0, math.inf)):
        with pytest.raises(CdrError, match="non-finite"):
            ros2.decode_twist(ros2.encode_twist(u, w))
    with pytest.raises(CdrError, match="non-finite"):
        ros2.decode_pose_stamped(ros2.encode_pose_stamped(math.nan, 0.0, 0.0, 1.0))
    with pytest.raises(CdrError, match="non-finite"):
        ros2.decode_odometry(ros2.encode_odometry(1.0, 0.0, 0.0, 0.0, math.inf, 0.0))


def test_huge_and_opposite_infinities_and_huge_quaternions_are_cdr_errors() -> None:
    # each of these raised OverflowError, ValueError or gave a NaN heading before (math.fsum, unscaled products)
    for args in ((1e308, 1e308, 0.0), (math.inf, -math.inf, 0.0), (2e9, 0.0, 0.0)):
        with pytest.raises(CdrError):
            ros2.decode_pose_stamped(ros2.encode_pose_stamped(*args, 1.0))
    with pytest.raises(CdrError):
        ros2.decode_odometry(ros2.encode_odometry(1.0, math.inf, -math.inf, 0.0, 0.0, 0.0))
    with pytest.raises(CdrError):
        ros2.decode_twist(ros2.encode_twist(1e308, 1e308))
    assert math.isclose(ros2.quaternion_yaw(0.0, 0.0, 1e200 * math.sin(0.6), 1e200 * math.cos(0.6)), 1.2, abs_tol=1e-12)
    assert math.isclose(ros2.quaternion_yaw(0.0, 0.0, 1e-5 * math.sin(0.6), 1e-5 * math.cos(0.6)), 1.2, abs_tol=1e-12)


VALID = [ros2.encode_odometry(1.0, 0.5, 0.25, 0.5, 0.1, 0.2), ros2.encode_pose_stamped(1.0, 2.0, 0.3, 5.0), ros2.encode_twist(0.1, 0.2)]
DECODERS = [ros2.decode_odometry, ros2.decode_pose_stamped, ros2.decode_twist, lambda b: ros2.decode_twist(b, stamped=True)]


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=800), st.sampled_from(DECODERS))
def test_any_bytes_decode_or_raise_cdr_error(data: bytes, decode) -> None:  # type: ignore[no-untyped-def]
    try:
        out = decode(data)
    except CdrError:
        return
    values = out if isinstance(out, tuple) else [v for v in vars(out).values() if isinstance(v, float)]
    assert all(math.isfinite(v) for v in values)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(range(len(VALID))), st.data())
def test_a_damaged_payload_decodes_or_raises_cdr_error(which: int, data: st.DataObject) -> None:
    payload = bytearray(VALID[which])
    cut = data.draw(st.integers(0, len(payload)))
    flips = data.draw(st.lists(st.tuples(st.integers(0, len(payload) - 1), st.integers(0, 255)), max_size=6))
    for i, v in flips:
        payload[i] = v
    try:
        DECODERS[which](bytes(payload[:cut]))
    except CdrError:
        pass
