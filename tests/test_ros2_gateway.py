"""The ROS 2 gateway, tracker and view on a real Zenoh router, read and written on rmw_zenoh's raw keys.

The far side here is plain Zenoh speaking the wire format (tests/test_ros2_hiroz.py puts a ROS 2 implementation
we did not write there): what the gateway publishes is decoded from the exact rmw_zenoh key, with its attachment
and graph tokens; what it reads is CDR put on the robot's key.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import msgspec
import pytest
import zenoh

from schemas.codec import CODECS
from schemas.messages import Belief, NeighborBelief, Odometry, Pose, Twist
from services.config.settings import SettingsError, convert
from services.real.gateways.ros2 import Ros2Gateway, Ros2GatewaySettings, stop_robot, twist_of
from services.real.protocols import ros2
from services.real.trackers.ros2 import Ros2Tracker, Ros2TrackerSettings
from services.view.ros2 import Ros2View, Ros2ViewSettings
from waiting import wait_for


@contextmanager
def serving(service) -> Iterator[dict[str, int]]:  # type: ignore[no-untyped-def]
    """Runs ``service.run`` on a thread; its final counters land in the dict yielded once it has stopped."""
    stop, result = threading.Event(), {}
    th = threading.Thread(target=lambda: result.update(service.run(stop)), daemon=True)
    th.start()
    try:
        yield result
    finally:
        stop.set()
        th.join(10)
        assert not th.is_alive(), "the service did not stop"


class RosSide:
    """What a ROS 2 robot r0 sees: the twists on its cmd_vel key (with their attachments), and its odom key to put on."""

    def __init__(self, session: zenoh.Session, stamped: bool = False, transport: ros2.Transport = "rmw_zenoh") -> None:
        t = ros2.TWIST_STAMPED if stamped else ros2.TWIST
        self.twists: list[tuple[float, float, float]] = []
        self.attachments: list[bytes | None] = []
        self.stamped = stamped

        def on(s: zenoh.Sample) -> None:
            self.attachments.append(None if s.attachment is None else s.attachment.to_bytes())
            self.twists.append((*ros2.decode_twist(s.payload.to_bytes(), stamped=stamped), time.monotonic()))

        self.sub = session.declare_subscriber(ros2.data_key(transport, 0, "/r0/cmd_vel", t), on)
        self.odom = session.declare_publisher(ros2.data_key(transport, 0, "/r0/odom", ros2.ODOMETRY))


def settings(**kw: object) -> Ros2GatewaySettings:
    return convert({"robot": "r0", "cmd_timeout": 0.5, "rate": 20.0, "max_accel": 50.0, **kw}, Ros2GatewaySettings)


def test_settings_refuse_what_would_fail_later() -> None:
    with pytest.raises(SettingsError, match="namespace"):
        convert({"robot": "r-0"}, Ros2GatewaySettings)
    assert convert({"robot": "r-0", "namespace": "/r_0"}, Ros2GatewaySettings).topics() == ("/r_0/cmd_vel", "/r_0/odom")
    with pytest.raises(SettingsError, match="deadman"):
        convert({"robot": "r0", "rate": 1.0}, Ros2GatewaySettings)
    with pytest.raises(SettingsError, match="unknown field"):
        convert({"robot": "r0", "cmdvel": "x"}, Ros2GatewaySettings)
    with pytest.raises(SettingsError, match="both have the topic"):
        convert({"bodies": {"r0": "/m/pose", "r1": "/m/pose"}}, Ros2TrackerSettings)
    with pytest.raises(SettingsError, match="bodies"):
        convert({}, Ros2TrackerSettings)
    s = convert({"robots": ["r0"], "bodies": {"r1": "/optitrack/body_7/pose"}}, Ros2TrackerSettings)
    assert s.topics() == {"r0": "/vrpn_mocap/r0/pose", "r1": "/optitrack/body_7/pose"}


def test_a_lab_file_refuses_shared_topics_bad_bodies_and_templates_with_the_key_named() -> None:
    from pathlib import Path

    from services.config.lab import LabError, decode_lab

    base = (Path(__file__).resolve().parent.parent / "deploy" / "labs" / "ros2-mixed.toml").read_text()
    decode_lab(base)
    cases = {
        'ros2 = { namespace = "/r0" }': r"robots\[2\]\.ros2: r2's /r0/cmd_vel \(rmw_zenoh\) is also r0's",  # two drive models on one base
        'ros2 = { namespace = "r2" }': r"robots\[2\]\.ros2: namespace 'r2': a ROS 2 namespace starts with /",
        'ros2 = { transport = "dds" }\nbody = "/m/1x"': r"robots\[2\]\.body: ROS 2 topic '/m/1x'",
    }
    for new, match in cases.items():
        with pytest.raises(LabError, match=match):
            decode_lab(base.replace('ros2 = { transport = "dds" }', new))
    with pytest.raises(LabError, match=r"must hold \{robot\} once"):
        decode_lab(base.replace('template = "/vrpn_mocap/{robot}/pose"', 'template = "/vrpn/{x}"'))
    with pytest.raises(LabError, match="also r0's"):  # the lab's [ros2] namespace would be every robot's
        decode_lab(base.replace('twist = "plain"', 'twist = "plain"\nnamespace = "/tb3"'))


@pytest.mark.realtime  # deadman and motion timed on the wall clock
@pytest.mark.parametrize("stamped", [False, True])
def test_the_gateway_drives_through_the_drive_model_and_stops_on_exit(bus, stamped: bool) -> None:  # type: ignore[no-untyped-def]
    gw_session, test_session, _ = bus
    s = settings(twist="stamped" if stamped else "plain", max_speed=0.2)
    side = RosSide(test_session, stamped)
    pub = test_session.declare_publisher("swarm/demo/r0/cmd_vel")
    with serving(Ros2Gateway(gw_session, s)) as final:
        wait_for(lambda: side.twists, 5.0, "the first (zero) twist")
        assert side.twists[0][:2] == (0.0, 0.0)  # a robot may hold an old command: zero first
        # 0.3 m/s and 0.5 rad/s asked, wheels limited to 0.2 m/s: the outer wheel (0.3 + 0.5 axle / 2) is brought to
        # 0.2 and the inner one by the same factor: the twist of those wheels, the curvature kept
        k = 0.2 / (0.3 + 0.5 * s.axle / 2)
        assert twist_of(s, (k * (0.3 - 0.5 * s.axle / 2), 0.2)) == pytest.approx((0.3 * k, 0.5 * k), rel=1e-12)
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and not (side.twists and math.isclose(side.twists[-1][0], 0.3 * k, rel_tol=1e-9)):
            pub.put(CODECS["cmd_vel"].encode(Twist(robot="r0", t=time.time(), seq=1, u=0.3, omega=0.5)))
            time.sleep(0.02)
        u, w, _ = side.twists[-1]
        assert (u, w) == pytest.approx((0.3 * k, 0.5 * k), rel=1e-9), side.twists[-3:]
        # deadman: the twists stop coming -> zero within cmd_timeout + a period
        t_last = time.monotonic()
        wait_for(lambda: side.twists[-1][:2] == (0.0, 0.0), 3.0, "the deadman's zero twist")
        assert side.twists[-1][2] - t_last <= 0.5 + 0.05 + 0.05
        # every twist carries rmw_zenoh's attachment, its sequence numbers increasing by one
        seqs = [ros2.read_attachment(a)[0] for a in side.attachments]  # type: ignore[arg-type]
        assert seqs == list(range(1, len(seqs) + 1))
        n = len(side.twists)
        pub.put(CODECS["cmd_vel"].encode(Twist(robot="r0", t=time.time(), seq=2, u=0.1, omega=0.0)))
        wait_for(lambda: any(t[0] > 0 for t in side.twists[n:]), 3.0, "driving again")
    # the last twist of a stopped gateway is zero (samples of one publisher arrive in order)
    wait_for(lambda: side.twists[-1][:2] == (0.0, 0.0), 3.0, lambda: f"the last twist zero (it is {side.twists[-1][:2]})")
    assert final["deadman_stops"] >= 1 and final["arrival_commands"] >= 1 and final["stops"] >= 2


def test_odometry_in_malformed_counted_and_twists_refused(bus) -> None:  # type: ignore[no-untyped-def]
    gw_session, test_session, _ = bus
    side = RosSide(test_session)
    odoms: list[Odometry] = []
    dec = msgspec.msgpack.Decoder(Odometry)
    test_session.declare_subscriber("swarm/demo/r0/odom", lambda s: odoms.append(dec.decode(s.payload.to_bytes())))
    gw = Ros2Gateway(gw_session, settings())
    with serving(gw) as final:
        wait_for(lambda: side.twists, 5.0, "the gateway")
        good = ros2.encode_odometry(5.0, 0.3, -0.2, 0.4, 0.05, -0.1)
        for bad in (b"", b"\x00\x01\x00\x00\x01", good[:-7], ros2.encode_odometry(5.0, math.nan, 0.0, 0.0, 0.0, 0.0), b"garbage" * 30):
            side.odom.put(bad)
        side.odom.put(good)
        wait_for(lambda: odoms, 5.0, "our odom")
        wait_for(lambda: gw.stats["malformed_odometry"] == 5, 5.0, lambda: f"{gw.stats['malformed_odometry']} of 5 malformed counted")
        o = odoms[-1]
        assert (o.robot, o.x, o.y, o.u, o.omega) == ("r0", 0.3, -0.2, 0.05, -0.1) and math.isclose(o.theta, 0.4, abs_tol=1e-12)
        assert abs(o.t - time.time()) < 5.0  # our clock on arrival, not the robot's stamp (5.0 s after 1970)
        test_session.put("swarm/demo/r0/cmd_vel", b"\xc1 not msgpack")
        wait_for(lambda: gw.counters()["rejected_twists"] == 1, 5.0, "the refused twist")
    assert final["odometry"] == 1 and final["malformed_odometry"] == 5


def test_graph_tokens_name_the_gateways_node_and_topics(bus) -> None:  # type: ignore[no-untyped-def]
    gw_session, test_session, _ = bus
    zid = str(gw_session.zid())
    with serving(Ros2Gateway(gw_session, settings())):
        def tokens() -> list[str]:
            return sorted(str(r.result.key_expr) for r in test_session.liveliness().get("@ros2_lv/0/**", timeout=2.0) if r.ok)

        wait_for(lambda: len([t for t in tokens() if f"/{zid}/" in t]) == 3, 5.0, lambda: f"tokens {tokens()}")
        mine = [t for t in tokens() if f"/{zid}/" in t]
        assert any(t.endswith("/NN/%/%r0/swarm_gateway_r0") for t in mine), mine
        assert any("/MP/%/%r0/swarm_gateway_r0/%r0%cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_" in t for t in mine), mine
        assert any("/MS/%/%r0/swarm_gateway_r0/%r0%odom/nav_msgs::msg::dds_::Odometry_/RIHS01_" in t for t in mine), mine
    wait_for(lambda: not [t for t in tokens() if f"/{zid}/" in t], 5.0, "the tokens undeclared at exit")


def test_dds_transport_uses_the_plugins_keys_without_tokens(bus) -> None:  # type: ignore[no-untyped-def]
    gw_session, test_session, _ = bus
    side = RosSide(test_session, transport="dds")
    with serving(Ros2Gateway(gw_session, settings(transport="dds"))):
        wait_for(lambda: side.twists, 5.0, "a twist on r0/cmd_vel")
        assert side.attachments[0] is None
        assert not [r for r in test_session.liveliness().get("@ros2_lv/**", timeout=1.0) if r.ok]


def test_stop_robot_sends_zero_twists(bus) -> None:  # type: ignore[no-untyped-def]
    a, b, _ = bus
    side = RosSide(b)
    time.sleep(0.2)  # the subscriber's declaration reaches the router before the publisher's first put
    assert stop_robot(a, settings())
    wait_for(lambda: len(side.twists) >= 1, 5.0, "a zero twist")
    assert all(t[:2] == (0.0, 0.0) for t in side.twists)
    assert not stop_robot(a, settings(namespace="/nobody"), timeout=0.3)  # no subscriber: said, not assumed


def test_tracker_maps_bodies_to_poses_counts_malformed_and_lost(bus) -> None:  # type: ignore[no-untyped-def]
    tr_session, test_session, _ = bus
    s = convert({"bodies": {"r0": "/vrpn_mocap/r0/pose", "r1": "/vrpn_mocap/r1/pose"}, "origin": (1.0, 2.0), "heading_offset": 0.5,
                 "lost_after": 0.3}, Ros2TrackerSettings)  # fmt: skip
    poses: list[Pose] = []
    dec = msgspec.msgpack.Decoder(Pose)
    test_session.declare_subscriber("swarm/demo/*/pose", lambda smp: poses.append(dec.decode(smp.payload.to_bytes())))
    r0 = test_session.declare_publisher(ros2.data_key("rmw_zenoh", 0, "/vrpn_mocap/r0/pose", ros2.POSE_STAMPED))
    tracker = Ros2Tracker(tr_session, s)
    with serving(tracker) as final:
        time.sleep(0.3)
        wait_for(lambda: tracker.stats["lost_robots"] == 2, 5.0, "both robots lost before any body was heard")
        r0.put(b"\x00\x01\x00\x00 not a pose")
        r0.put(ros2.encode_pose_stamped(1.5, 3.0, 0.25, 100.0))
        wait_for(lambda: poses, 5.0, "a pose")
        p = poses[-1]
        assert (p.robot, p.x, p.y, p.source) == ("r0", 0.5, 1.0, "tracker") and math.isclose(p.theta, 0.75, abs_tol=1e-12)
        wait_for(lambda: tracker.stats["lost_robots"] == 3, 5.0, "r0 lost again once its body fell silent")
    assert final["malformed"] == 1 and final["poses"] == 1 and final["samples"] == 2


def test_view_publishes_every_robots_pose_as_pose_stamped(bus) -> None:  # type: ignore[no-untyped-def]
    v_session, test_session, _ = bus
    got: list[ros2.PlanarPose] = []
    test_session.declare_subscriber(ros2.data_key("rmw_zenoh", 0, "/swarm/demo/r_1/pose", ros2.POSE_STAMPED),
                                    lambda s: got.append(ros2.decode_pose_stamped(s.payload.to_bytes())))  # fmt: skip
    view = Ros2View(v_session, convert({}, Ros2ViewSettings))
    pub = test_session.declare_publisher("swarm/demo/r-1/pose")
    with serving(view) as final:
        time.sleep(0.3)
        wait_for(lambda: (pub.put(CODECS["pose"].encode(Pose(robot="r-1", t=1700000000.5, seq=0, x=0.4, y=-0.3, theta=2.0))), got)[1], 5.0, "a PoseStamped")
        pub.put(b"junk")
        wait_for(lambda: view.counters()["rejected"] == 1, 5.0, "the junk counted")
        # names ROS 2 cannot take: "3pi" (a part starts with a digit), "r_1" (r-1 already has /swarm/demo/r_1/pose)
        for name in ("3pi", "r_1"):
            test_session.put(f"swarm/demo/{name}/pose", CODECS["pose"].encode(Pose(robot=name, t=1.0, seq=0, x=0.0, y=0.0, theta=0.0)))
        wait_for(lambda: view.counters()["unnamed"] == 2, 5.0, lambda: f"unnamed {view.counters()}")
    p = got[0]
    assert (p.x, p.y, p.t, p.frame_id) == (0.4, -0.3, 1700000000.5, "arena") and math.isclose(p.theta, 2.0, abs_tol=1e-12)
    assert final["robots"] == 1 and final["poses"] >= 1 and final["unnamed"] == 2


@pytest.mark.parametrize("beliefs", [True, False])
def test_view_beliefs_are_stamped_with_the_belief_and_each_robot_keeps_one_namespace(bus, beliefs: bool) -> None:  # type: ignore[no-untyped-def]
    """r-0 and r_0 would share /swarm/demo/r_0: the first to come (r-0) keeps it, and r_0's pose and beliefs are
    refused; r-0's beliefs of r-1 and r_1 would share one topic: the second is refused; the stamp is the belief's
    own time, not its pose's. Without --beliefs nothing of that is subscribed."""
    v_session, test_session, _ = bus
    got: list[object] = []
    key = ros2.data_key("rmw_zenoh", 0, "/swarm/demo/r_0/belief/r_1", ros2.POSE_WITH_COVARIANCE_STAMPED)
    test_session.declare_subscriber(key, lambda s: got.append(ros2.typestore().deserialize_cdr(s.payload.to_bytes(), ros2.POSE_WITH_COVARIANCE_STAMPED)))
    view = Ros2View(v_session, convert({"beliefs": beliefs}, Ros2ViewSettings))
    nbs = [NeighborBelief(neighbor=n, x=0.5, y=0.0, cov_xx=0.01, cov_xy=0.0, cov_yy=0.02, ess=9.0) for n in ("r-1", "r_1")]

    def pose(robot: str, seq: int) -> None:
        test_session.put(f"swarm/demo/{robot}/pose", CODECS["pose"].encode(Pose(robot=robot, t=100.0 + seq, seq=seq, x=1.0, y=2.0, theta=0.0)))

    def belief(robot: str, seq: int) -> None:
        test_session.put(f"swarm/demo/{robot}/belief", CODECS["belief"].encode(Belief(robot=robot, t=100.25 + seq, seq=seq, neighbors=nbs)))

    with serving(view) as final:
        time.sleep(0.3)
        seq = 0
        while seq < 100 and view.counters()["poses"] < 3:
            pose("r-0", seq)
            belief("r-0", seq)
            seq += 1
            time.sleep(0.02)
        for i in range(3):
            pose("r_0", i)
        wait_for(lambda: view.counters()["unnamed"] == 3, 5.0, lambda: f"r_0's three poses refused {view.counters()}")
        for i in range(3):  # r_0's pose is known (refused, not published): its beliefs are drawn, and refused
            belief("r_0", i)
        if beliefs:
            # per r-0 belief: r-1 published, r_1 refused (the topic is r-1's); per r_0 belief: both (its namespace is r-0's)
            wait_for(lambda: got and view.counters()["unnamed_beliefs"] == view.counters()["beliefs"] + 6, 5.0, lambda: f"{view.counters()}")
    assert final["robots"] == 1 and final["unnamed"] == 3, final
    if not beliefs:
        assert final["beliefs"] == final["beliefs_without_pose"] == final["unnamed_beliefs"] == 0 and not got, final
        return
    assert final["beliefs"] >= 1 and final["unnamed_beliefs"] == final["beliefs"] + 6, final
    m = got[0]
    assert (m.pose.pose.position.x, m.pose.pose.position.y) == (1.5, 2.0)  # type: ignore[attr-defined]
    stamp = m.header.stamp.sec + m.header.stamp.nanosec * 1e-9  # type: ignore[attr-defined]
    assert math.isclose(stamp % 1.0, 0.25, abs_tol=1e-6), stamp  # the belief's t (x.25), not the pose's (x.0)
