"""The ROS 2 gateway, tracker and view against hiroz (a ROS 2 implementation on Zenoh we did not write, rmw_zenoh's
wire format), through zenohd: the robot is tests/ros2_rs, and what it received is what it printed itself."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time

import msgspec
import pytest
import zenoh

from schemas.codec import CODECS
from schemas.messages import Belief, NeighborBelief, Odometry, Pose, Twist
from services.config.runtime import free_tcp_port
from services.config.zenoh_config import ZenohOptions, make_config
from ros2_fakes import events, ros2_robot_or_skip
from waiting import wait_for, wait_port
from zenohd import zenohd_or_skip

SWARM = [sys.executable, "-m", "services.cli"]
MAX_WHEEL = 0.3  # [m/s] the hiroz robot's own wheel limit
AXLE = 0.0888


@pytest.fixture
def lab(procs):  # type: ignore[no-untyped-def]
    """zenohd on a free port, the hiroz robot r0 at (1.0, 0.5, 0.2) publishing its odometry and a mocap pose, and a
    client session of ours: (endpoint, robot process, session)."""
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    wait_port(port, procs.start([str(zenohd_or_skip()), "--no-multicast-scouting", "-l", endpoint]))
    robot = procs.start([str(ros2_robot_or_skip()), "robot", "--connect", endpoint, "--namespace", "/r0", "--pose-topic", "/vrpn_mocap/r0/pose",
                         "--max-wheel", str(MAX_WHEEL), "--axle", str(AXLE), "--x", "1.0", "--y", "0.5", "--theta", "0.2"], stdin=subprocess.PIPE)  # fmt: skip
    robot.wait_for_line('"event":"ready"', timeout=30)
    with zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,)))) as session:
        yield endpoint, robot, session


def swarm(procs, endpoint: str, *args: str):  # type: ignore[no-untyped-def]
    return procs.start([*SWARM, "ros2", *args, "--mode", "client", "--connect", endpoint, "--status-every", "1"])


@pytest.mark.realtime  # deadman and motion timed on the wall clock
def test_a_hiroz_robot_is_driven_tracked_and_stopped(procs, lab) -> None:  # type: ignore[no-untyped-def]
    endpoint, robot, session = lab
    gw = swarm(procs, endpoint, "robot", "--robot", "r0", "--cmd-timeout", "0.5")
    tracker = swarm(procs, endpoint, "tracker", "--robots", "r0", "--lost-after", "0.5")
    gw.wait_for_line("ros2 robot r0"), tracker.wait_for_line("ros2 tracker")
    odoms: list[Odometry] = []
    poses: list[Pose] = []
    od, pd = msgspec.msgpack.Decoder(Odometry), msgspec.msgpack.Decoder(Pose)
    session.declare_subscriber("swarm/demo/r0/odom", lambda s: odoms.append(od.decode(s.payload.to_bytes())))
    session.declare_subscriber("swarm/demo/r0/pose", lambda s: poses.append(pd.decode(s.payload.to_bytes())))
    wait_for(lambda: odoms and poses, 15.0, "the robot's odometry and its mocap pose through the gateway and tracker")
    p0 = poses[-1]
    assert math.isclose(p0.x, 1.0, abs_tol=1e-9) and math.isclose(p0.y, 0.5, abs_tol=1e-9) and p0.source == "tracker"
    assert math.isclose(p0.theta, 0.2, abs_tol=1e-9)
    wait_for(lambda: events(robot, "cmd_vel"), 5.0, "the gateway's first (zero) twist at the robot")
    assert (events(robot, "cmd_vel")[0]["u"], events(robot, "cmd_vel")[0]["omega"]) == (0.0, 0.0)

    pub = session.declare_publisher("swarm/demo/r0/cmd_vel")
    t_end = time.monotonic() + 1.5
    seq = 0
    while time.monotonic() < t_end:  # an agent's 20 Hz of twists: the input being driven
        pub.put(CODECS["cmd_vel"].encode(Twist(robot="r0", t=time.time(), seq=seq, u=0.1, omega=0.4)))
        seq += 1
        time.sleep(0.05)
    t_last = time.monotonic()
    got = events(robot, "cmd_vel")
    driven = [e for e in got if e["u"] > 0]
    assert driven and math.isclose(driven[-1]["u"], 0.1, rel_tol=1e-9) and math.isclose(driven[-1]["omega"], 0.4, rel_tol=1e-9), got[-5:]
    # the ramp: no command jumps by more than max_accel (1 m/s^2) x the 50 ms period per wheel
    us = [e["u"] for e in got]
    assert max(b - a for a, b in zip(us, us[1:])) <= 1.0 * 0.05 + 1e-9
    # its odometry (u measured by the robot) and the tracked pose moved as driven: ~0.1 m/s along its heading
    wait_for(lambda: any(o.u > 0.09 for o in odoms), 5.0, "the measured speed in our odom")
    p1 = poses[-1]
    moved = math.hypot(p1.x - p0.x, p1.y - p0.y)
    assert 0.08 < moved < 0.2, (p0, p1)
    assert math.isclose(math.atan2(p1.y - p0.y, p1.x - p0.x), 0.2 + 0.4 * 1.5 / 2, abs_tol=0.15)
    # deadman: no twist for cmd_timeout -> the robot itself receives zero
    wait_for(lambda: events(robot, "cmd_vel")[-1]["u"] == 0.0, 3.0, "the deadman's zero twist at the robot")
    zero_at = next(e["t"] for e in events(robot, "cmd_vel") if e["u"] == 0.0 and e["t"] > time.time() - 2.0)
    print(f"deadman: zero twist at the robot {zero_at - (time.time() - (time.monotonic() - t_last)):.3f} s after the last twist")
    # the gateway ends on SIGTERM: its last twist, at the robot, is zero; its counters say what it did
    pub.put(CODECS["cmd_vel"].encode(Twist(robot="r0", t=time.time(), seq=seq, u=0.05, omega=0.0)))
    wait_for(lambda: events(robot, "cmd_vel")[-1]["u"] > 0, 3.0, "driving again")
    gw.send_signal(signal.SIGTERM)
    assert gw.wait(10) == 0, gw.output()
    wait_for(lambda: events(robot, "cmd_vel")[-1]["u"] == 0.0, 3.0, "the exit's zero twist at the robot")
    final = gw.wait_for_line("ros2 robot counters")
    counters = dict(p.strip().rsplit(" ", 1) for p in final.split(":", 1)[1].split(","))
    assert int(counters["deadman_stops"]) in (1, 2), final
    # the robot's body falls silent: the tracker counts it lost once
    robot.stdin.close()
    robot.wait(10)
    tracker.wait_for_line("not heard for", stream="stderr", timeout=10)


def test_hiroz_sees_our_nodes_and_decodes_our_poses(procs, lab) -> None:  # type: ignore[no-untyped-def]
    endpoint, robot, session = lab
    swarm(procs, endpoint, "robot", "--robot", "r0", "--twist", "plain")
    view = swarm(procs, endpoint, "view")
    view.wait_for_line("ros2 view")
    g = procs.start([str(ros2_robot_or_skip()), "graph", "--connect", endpoint, "--node", "swarm_gateway_r0", "--timeout", "15"])
    assert g.wait(30) == 0, g.output()
    graph = json.loads(g.wait_for_line('"found"'))
    assert ["swarm_gateway_r0", "/r0"] in graph["nodes"], graph
    # the gateway's own tokens (the robot has these topics too: asked of our node alone), type names as DDS writes them
    assert graph["publishers"] == [["/r0/cmd_vel", "geometry_msgs::msg::dds_::Twist_"]], graph
    assert graph["subscriptions"] == [["/r0/odom", "nav_msgs::msg::dds_::Odometry_"]], graph
    # our view republishes the robot's pose (from a tracker: here the one we publish) as PoseStamped; hiroz decodes it
    listener = procs.start([str(ros2_robot_or_skip()), "listen", "--connect", endpoint, "--topic", "/swarm/demo/r0/pose", "--count", "3", "--timeout", "15"])
    listener.wait_for_line('"event":"ready"', timeout=15)
    pub = session.declare_publisher("swarm/demo/r0/pose")
    seq = 0
    while listener.poll() is None and seq < 300:
        pub.put(CODECS["pose"].encode(Pose(robot="r0", t=1700000000.0 + seq, seq=seq, x=0.25, y=-0.75, theta=-2.5, source="tracker")))
        seq += 1
        time.sleep(0.05)
    assert listener.wait(5) == 0, listener.output()
    got = events(listener, "pose")
    assert len(got) == 3 and all((e["x"], e["y"], e["frame_id"]) == (0.25, -0.75, "arena") for e in got), got
    assert all(math.isclose(e["yaw"], -2.5, abs_tol=1e-9) and e["stamp"] >= 1700000000.0 for e in got), got


def test_hiroz_decodes_our_beliefs_in_the_arena_frame(procs, lab) -> None:  # type: ignore[no-untyped-def]
    """swarm ros2 view --beliefs: r0's belief of r1 (in r0's frame) reaches a hiroz subscriber as a
    PoseWithCovarianceStamped in the arena frame, moved by r0's pose; what cannot be drawn is counted."""
    endpoint, _, session = lab
    view = swarm(procs, endpoint, "view", "--beliefs")
    view.wait_for_line("belief/<neighbour>")
    listener = procs.start([str(ros2_robot_or_skip()), "listen", "--connect", endpoint, "--topic", "/swarm/demo/r0/belief/r1",
                            "--type", "pose_cov", "--count", "2", "--timeout", "15"])  # fmt: skip
    listener.wait_for_line('"event":"ready"', timeout=15)
    pose_pub, belief_pub = session.declare_publisher("swarm/demo/r0/pose"), session.declare_publisher("swarm/demo/r0/belief")
    stray = session.declare_publisher("swarm/demo/r2/belief")  # r2's pose never comes: counted, not drawn
    nb = NeighborBelief(neighbor="r1", x=1.0, y=0.5, cov_xx=0.04, cov_xy=0.01, cov_yy=0.09, ess=300.0)
    no_name = NeighborBelief(neighbor="3pi", x=0.0, y=1.0, cov_xx=0.01, cov_xy=0.0, cov_yy=0.01, ess=1.0)  # not a ROS 2 name
    th = -2.5
    seq = 0
    while listener.poll() is None and seq < 300:
        pose_pub.put(CODECS["pose"].encode(Pose(robot="r0", t=1700000000.0 + seq, seq=seq, x=0.25, y=-0.75, theta=th, source="tracker")))
        belief_pub.put(CODECS["belief"].encode(Belief(robot="r0", t=1700000000.5 + seq, seq=seq, neighbors=[no_name, nb], controller="bayesian")))
        stray.put(CODECS["belief"].encode(Belief(robot="r2", t=1700000000.0 + seq, seq=seq, neighbors=[nb])))
        seq += 1
        time.sleep(0.05)
    belief_pub.put(CODECS["belief"].encode(Belief(robot="r9", t=0.0, seq=seq, neighbors=[nb])))  # on r0's key: refused
    assert listener.wait(5) == 0, listener.output()
    got = events(listener, "pose_cov")
    c, s = math.cos(th), math.sin(th)
    want_x, want_y = 0.25 + c * 1.0 - s * 0.5, -0.75 + s * 1.0 + c * 0.5
    rot = [[c, -s], [s, c]]
    sigma = [[0.04, 0.01], [0.01, 0.09]]
    want_cov = [[sum(rot[i][a] * sigma[a][b] * rot[j][b] for a in range(2) for b in range(2)) for j in range(2)] for i in range(2)]
    assert len(got) == 2, got
    for e in got:
        # stamped with the belief's own time (x.5), not its pose's (x.0); the heading not estimated: identity orientation
        assert e["frame_id"] == "arena" and e["stamp"] >= 1700000000.0 and math.isclose(e["stamp"] % 1.0, 0.5, abs_tol=1e-5), e
        assert e["yaw"] == 0.0, e
        assert math.isclose(e["x"], want_x, abs_tol=1e-9) and math.isclose(e["y"], want_y, abs_tol=1e-9), e
        cov = e["covariance"]
        assert len(cov) == 36 and cov[35] == 1e6 and cov[14] == cov[21] == cov[28] == 0.0, cov  # z, roll, pitch exact
        for i in range(2):
            for j in range(2):
                assert math.isclose(cov[6 * i + j], want_cov[i][j], abs_tol=1e-12), (cov, want_cov)
    # the rotation kept the ellipse: the same trace as in r0's own frame
    assert math.isclose(got[0]["covariance"][0] + got[0]["covariance"][7], 0.13, rel_tol=1e-12)
    view.wait_for_line("r0's belief of 3pi is not published", stream="stderr", timeout=5)  # warned once, before
    view.wait_for_line("'rejected': 1", stream="stderr", timeout=5)  # its status line (every second) counts the refused one
    view.send_signal(signal.SIGTERM)
    assert view.wait(10) == 0, view.output()
    final = view.wait_for_line("ros2 view counters")
    counters = {k: int(v) for k, v in (p.strip().rsplit(" ", 1) for p in final.split(":", 1)[1].split(","))}
    assert counters["beliefs"] >= 2 and counters["beliefs_without_pose"] >= 1 and counters["rejected"] >= 1, final
    assert counters["robots"] == 1 and counters["unnamed_beliefs"] >= 1 and counters["unnamed"] == 0, final  # r0's belief of 3pi


def test_a_killed_gateway_leaves_the_robot_driving_until_stop_robot(procs, lab) -> None:  # type: ignore[no-untyped-def]
    from services.config.settings import convert
    from services.real.gateways.ros2 import Ros2GatewaySettings, stop_robot

    endpoint, robot, session = lab
    gw = swarm(procs, endpoint, "robot", "--robot", "r0")
    gw.wait_for_line("ros2 robot r0")
    pub = session.declare_publisher("swarm/demo/r0/cmd_vel")
    wait_for(lambda: (pub.put(CODECS["cmd_vel"].encode(Twist(robot="r0", t=time.time(), seq=0, u=0.08, omega=0.0))),
                      [e for e in events(robot, "cmd_vel") if e["u"] > 0.079])[1], 10.0, "the robot driven")  # fmt: skip
    gw.send_signal(signal.SIGKILL)
    gw.wait(5)
    # a twist the gateway put just before it died may still be on its way (through zenohd, then the robot's stdout):
    # counted once nothing has come for 0.2 s; after that, nothing more comes
    quiet = [len(events(robot, "cmd_vel")), time.monotonic()]

    def settled() -> bool:
        now = len(events(robot, "cmd_vel"))
        if now != quiet[0]:
            quiet[:] = [now, time.monotonic()]
        return time.monotonic() - quiet[1] >= 0.2

    wait_for(settled, 5.0, "the robot's commands settled after the kill")
    n = quiet[0]
    time.sleep(0.5)
    assert len(events(robot, "cmd_vel")) == n and events(robot, "cmd_vel")[-1]["u"] > 0  # nothing stopped it: its last command stands
    assert stop_robot(session, convert({"robot": "r0"}, Ros2GatewaySettings))
    wait_for(lambda: events(robot, "cmd_vel")[-1]["u"] == 0.0, 5.0, "the last resort's zero twist at the robot")
