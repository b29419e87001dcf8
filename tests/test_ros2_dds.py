"""ROS 2 robots on DDS: a Cyclone DDS participant with ROS 2's names and graph (tests/dds_robot.py) behind zenohd
loading zenoh-plugin-ros2dds, driven and tracked by `swarm ros2 robot|tracker --transport dds` (none of it ours
on the far side of the bridge but the test robot's few lines of physics)."""

from __future__ import annotations

import math
import signal
import sys
import time

import msgspec
import pytest
import zenoh

from schemas.codec import CODECS
from schemas.messages import Odometry, Pose, Twist
from services.config.zenoh_config import ZenohOptions, make_config
from ros2_fakes import start_bridge
from waiting import wait_for

SWARM = [sys.executable, "-m", "services.cli"]


@pytest.fixture
def bridge(procs, tmp_path, monkeypatch):  # type: ignore[no-untyped-def]
    """zenohd with the ros2dds plugin (:func:`ros2_fakes.start_bridge`) and a client session of ours: (endpoint, domain, session)."""
    endpoint, domain = start_bridge(procs, tmp_path, monkeypatch)
    with zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,)))) as session:
        yield endpoint, domain, session


@pytest.mark.realtime  # deadman and motion timed on the wall clock
def test_a_dds_robot_is_driven_tracked_and_stopped_through_the_bridge(procs, bridge) -> None:  # type: ignore[no-untyped-def]
    from dds_robot import DdsRobot

    endpoint, domain, session = bridge
    odoms: list[Odometry] = []
    poses: list[Pose] = []
    od, pd = msgspec.msgpack.Decoder(Odometry), msgspec.msgpack.Decoder(Pose)
    session.declare_subscriber("swarm/demo/r2/odom", lambda s: odoms.append(od.decode(s.payload.to_bytes())))
    session.declare_subscriber("swarm/demo/r2/pose", lambda s: poses.append(pd.decode(s.payload.to_bytes())))
    common = ["--transport", "dds", "--domain", str(domain), "--mode", "client", "--connect", endpoint]
    with DdsRobot(domain, "r2", pose=(-0.5, 0.25, 1.0)) as robot:
        gw = procs.start([*SWARM, "ros2", "robot", "--robot", "r2", *common])
        procs.start([*SWARM, "ros2", "tracker", "--robots", "r2", *common])
        wait_for(lambda: odoms and poses, 20.0, "the DDS robot's odometry and mocap pose through the bridge")
        p0 = poses[-1]
        assert (p0.x, p0.y, p0.source) == (-0.5, 0.25, "tracker") and math.isclose(p0.theta, 1.0, abs_tol=1e-9)
        wait_for(lambda: robot.commands, 10.0, "the gateway's first (zero) twist at the DDS robot")
        assert robot.commands[0][:2] == (0.0, 0.0)
        pub = session.declare_publisher("swarm/demo/r2/cmd_vel")
        for seq in range(30):  # 1.5 s of an agent's 20 Hz twists
            pub.put(CODECS["cmd_vel"].encode(Twist(robot="r2", t=time.time(), seq=seq, u=0.1, omega=-0.2)))
            time.sleep(0.05)
        assert any(c[:2] == pytest.approx((0.1, -0.2), rel=1e-9) for c in robot.commands), robot.commands[-5:]
        wait_for(lambda: any(o.u > 0.09 for o in odoms), 5.0, "the measured speed in our odom")
        p1 = poses[-1]
        assert 0.08 < math.hypot(p1.x - p0.x, p1.y - p0.y) < 0.2, (p0, p1)
        wait_for(lambda: robot.commands[-1][:2] == (0.0, 0.0), 3.0, "the deadman's zero twist at the DDS robot")
        pub.put(CODECS["cmd_vel"].encode(Twist(robot="r2", t=time.time(), seq=99, u=0.05, omega=0.0)))
        wait_for(lambda: robot.commands[-1][0] > 0, 3.0, "driving again")
        gw.send_signal(signal.SIGTERM)
        assert gw.wait(10) == 0, gw.output()
        wait_for(lambda: robot.commands[-1][:2] == (0.0, 0.0), 3.0, "the exit's zero twist at the DDS robot")
