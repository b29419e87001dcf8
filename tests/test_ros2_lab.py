"""`swarm lab deploy/labs/ros2-mixed.toml` with ROS 2 robots we did not write: two hiroz robots on rmw_zenoh and a
Cyclone DDS robot behind zenohd's zenoh-plugin-ros2dds, two simulated robots, motion capture on ROS 2."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh

from processes import children_of, cmdline
from ros2_fakes import events, ros2_robot_or_skip, start_bridge
from services.config.lab import Lab, encode_lab, load_lab
from services.config.zenoh_config import ZenohOptions, make_config
from services.real.links.ros2 import RosNode
from services.real.protocols.ros2 import POSE_STAMPED, encode_pose_stamped
from waiting import wait_for

SWARM = [sys.executable, "-m", "services.cli"]
LAB = Path(__file__).resolve().parent.parent / "deploy" / "labs" / "ros2-mixed.toml"


def last_counters(log: Path, marker: str) -> dict[str, float]:
    """The ``name value, name value`` pairs after ``marker`` on the log's last line that has it."""
    line = [ln for ln in log.read_text().splitlines() if marker in ln][-1]
    pairs = [p.strip().rsplit(" ", 1) for p in line.split(marker, 1)[1].split(",")]
    return {k.strip(): float(v) for k, v in pairs}


class MocapSystem:
    """The motion-capture driver for the DDS robot's body (a mocap system is one driver on one middleware, here
    rmw_zenoh like the hiroz robots' bodies): its true pose as PoseStamped on /vrpn_mocap/r2/pose at 30 Hz."""

    def __init__(self, session: zenoh.Session, robot, stack: ExitStack) -> None:  # type: ignore[no-untyped-def]
        self.pub = RosNode(session, stack, "rmw_zenoh", 0, "", "mocap").publisher("/vrpn_mocap/r2/pose", POSE_STAMPED)
        self.robot = robot
        self.stop = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)
        stack.callback(self.th.join, 5)
        stack.callback(self.stop.set)
        self.th.start()

    def _run(self) -> None:
        while not self.stop.wait(1 / 30):
            x, y, th = self.robot.pose
            self.pub.publish(encode_pose_stamped(x, y, th, time.time()))


def hiroz(procs, endpoint: str, name: str, pose: tuple[float, float, float], *extra: str):  # type: ignore[no-untyped-def]
    x, y, th = pose
    p = procs.start([str(ros2_robot_or_skip()), "robot", "--connect", endpoint, "--namespace", f"/{name}", "--pose-topic", f"/vrpn_mocap/{name}/pose",
                     "--max-wheel", "0.3", "--axle", "0.0884", "--x", str(x), "--y", str(y), "--theta", str(th), *extra], stdin=subprocess.PIPE)  # fmt: skip
    p.wait_for_line('"event":"ready"', timeout=30)
    return p


@pytest.fixture
def ros2_lab(procs, tmp_path, monkeypatch):  # type: ignore[no-untyped-def]
    """The lab's robots up: hiroz r0 and r1 (r1's odometry silent from 14 s for 2 s), the DDS robot r2 and its mocap
    body, the bridge; yields (lab, endpoint, {name: hiroz process}, the DDS robot, lab file)."""
    from dds_robot import DdsRobot

    endpoint, domain = start_bridge(procs, tmp_path, monkeypatch)
    lab = load_lab(LAB)
    poses = {r.name: r.pose for r in lab.robots}
    robots = {"r0": hiroz(procs, endpoint, "r0", poses["r0"]), "r1": hiroz(procs, endpoint, "r1", poses["r1"], "--odom-gap", "14,2")}
    with ExitStack() as stack, zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,)))) as session:
        dds = stack.enter_context(DdsRobot(domain, "r2", pose=poses["r2"]))
        MocapSystem(session, dds, stack)
        yield lab, endpoint, robots, dds


def run(procs, tmp_path: Path, lab: Lab, endpoint: str, *extra: str):  # type: ignore[no-untyped-def]
    path = tmp_path / "lab.toml"
    path.write_text(encode_lab(lab))
    return procs.start([*SWARM, "lab", str(path), "--connect", endpoint, "--out", str(tmp_path / "out"), "--quiet", *extra])


@pytest.mark.realtime
@pytest.mark.slow
def test_a_mixed_swarm_of_hiroz_dds_and_simulated_robots_converges(procs, tmp_path: Path, ros2_lab) -> None:  # type: ignore[no-untyped-def]
    lab, endpoint, robots, dds = ros2_lab
    p = run(procs, tmp_path, msgspec.structs.replace(lab, duration=40.0), endpoint, "--record", str(tmp_path / "lab.mcap"))
    assert p.wait(180) == 0, p.output()
    text, out = p.output(), tmp_path / "out"
    assert "3 ROS 2 + 2 simulated robots" in text and "run complete" in text, text
    print("\n".join(ln for ln in text.splitlines() if "RMSE" in ln or "run complete" in ln))
    rows = np.loadtxt(out / "rmse.csv", delimiter=",", skiprows=1, usecols=(0, 2))
    t, rmse = rows[:, 0], rows[:, 1]
    assert rmse[0] > 1.0 and t[-1] > 35.0 and rmse[-1] < 0.3, f"RMSE {rmse[0]:.2f} -> {rmse[-1]:.2f}\n{text}"
    # every ROS 2 robot was driven by its agent through its gateway: what the robots themselves received
    for name in ("r0", "r1"):
        driven = [e for e in events(robots[name], "cmd_vel") if abs(e["u"]) > 0.05]
        assert len(driven) > 200, (name, len(driven))
        gw = last_counters(out / "logs" / f"gateway-{name}.log", "ros2 robot counters:")
        assert gw["malformed_odometry"] == 0 and gw["odometry"] > 500 and gw["twists"] > 200, gw
    assert sum(1 for c in dds.commands if abs(c[0]) > 0.05) > 200, len(dds.commands)
    # r1's odometry fell silent for 2 s: its agent stopped it once its odom_timeout (0.5 s) passed, the gateway ramped
    # the wheels down within max_accel (<= 0.3 s): zero twists at the robot for the gap's last half second; then it drove on
    agent = last_counters(out / "logs" / "r1.log", "final")
    assert agent["stale odometry stops"] >= 1, agent
    gap = [e["t"] for e in events(robots["r1"], "odom_gap")]
    assert len(gap) == 2, gap
    during = [e for e in events(robots["r1"], "cmd_vel") if gap[1] - 0.5 < e["t"] < gap[1]]
    after = [e for e in events(robots["r1"], "cmd_vel") if e["t"] > gap[1] + 1.0]
    assert during and all(e["u"] == 0.0 and e["omega"] == 0.0 for e in during), during[:5]
    assert any(abs(e["u"]) > 0.05 for e in after), after[:5]
    tracker = last_counters(out / "logs" / "tracker.log", "ros2 tracker counters:")
    assert tracker["malformed"] == 0 and tracker["lost_robots"] == 0 and tracker["poses"] > 2000, tracker
    # recorded and analysed: the same curve from the recording, poses from the tracker and the simulator
    an = subprocess.run([*SWARM, "analyze", str(tmp_path / "lab.mcap"), "--out", str(tmp_path / "an")], capture_output=True, text=True, timeout=120)
    assert an.returncode == 0, an.stderr
    rec = np.loadtxt(tmp_path / "an" / "rmse.csv", delimiter=",", skiprows=1, usecols=(0, 2))
    assert rec[0, 1] > 1.0 and rec[-1, 1] < 0.3, (rec[0], rec[-1])
    from services.record.mcap_io import read_records

    sources = {r.data["robot"]: r.data["source"] for r in read_records(tmp_path / "lab.mcap") if r.topic.endswith("/pose")}
    assert sources == {"r0": "tracker", "r1": "tracker", "r2": "tracker", "r3": "sim", "r4": "sim"}, sources


@pytest.mark.realtime
@pytest.mark.slow
def test_a_killed_ros2_gateway_ends_the_lab_and_its_robot_gets_zero(procs, tmp_path: Path, ros2_lab) -> None:  # type: ignore[no-untyped-def]
    lab, endpoint, robots, _ = ros2_lab
    p = run(procs, tmp_path, msgspec.structs.replace(lab, duration=60.0), endpoint)
    r0 = robots["r0"]
    wait_for(lambda: len([e for e in events(r0, "cmd_vel") if abs(e["u"]) > 0.05]) > 20, 60.0, "r0 driven by its agent")

    def gateway() -> list[int]:
        return [c for c in children_of(p.pid) if "gateway-r0.toml" in cmdline(c)]

    wait_for(gateway, 10.0, "r0's gateway process")
    os.kill(gateway()[0], signal.SIGKILL)  # no exit of its own: its robot keeps its last twist
    assert p.wait(60) == 1, p.output()
    text = p.output()
    assert "wheels zeroed by swarm lab after their gateway died: r0" in text and "run INCOMPLETE" in text, text
    wait_for(lambda: events(r0, "cmd_vel")[-1]["u"] == 0.0, 5.0, "r0's last command zero")
    last = events(r0, "cmd_vel")[-1]
    assert (last["u"], last["omega"]) == (0.0, 0.0)
