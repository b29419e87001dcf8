"""``swarm fake-ros2``: fake ROS 2 robots (a base with a motion-capture body each) on the swarm's Zenoh network (dry runs)."""

from __future__ import annotations

import argparse

from .common import CLIError, add_log_level, add_settings_argument, settings_from_args

NAME = "fake-ros2"
HELP = "fake ROS 2 robots: each subscribes its cmd_vel, moves, and publishes nav_msgs/Odometry and a mocap PoseStamped"
DESCRIPTION = (
    "One ROS 2 node per robot (rmw_zenoh, or the DDS bridge's keys) that moves as a unicycle whose wheels are limited "
    "to max_speed, keeps its last command (stopping it is the gateway's deadman's job), and publishes its odometry "
    "(odometry frame from its first pose) and its body's PoseStamped (arena frame) rate times a second. Its settings "
    "come whole from --settings FILE.toml (what swarm lab --fake writes: robots = [{robot = {robot = \"r0\", ...}, "
    "pose = [x, y, theta], body = \"/vrpn_mocap/r0/pose\"}], max_speed, axle, rate). Runs until Ctrl-C."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.config.zenoh_config import add_zenoh_arguments

    add_settings_argument(p, "the fake robots (required)")
    add_log_level(p, "info")
    add_zenoh_arguments(p)


def run(args: argparse.Namespace) -> int:
    from services.config.runtime import session, setup_logging, stop_on_signals
    from services.config.zenoh_config import options_from_args
    from services.real.fakes.ros2 import FakeRos2, FakeRos2Settings

    if not args.settings:
        raise CLIError("--settings FILE.toml is required: the robots, their topics and poses")
    settings = settings_from_args(FakeRos2Settings, args, [])
    setup_logging(args.log_level)
    stop = stop_on_signals()
    with session(options_from_args(args)) as sess:
        fake = FakeRos2(sess, settings)
        names = ", ".join(f"{f.robot.robot} ({f.robot.transport}, {f.robot.topics()[0]}, {f.body})" for f in settings.robots)
        print(f"fake-ros2: {names} (Ctrl-C to stop)", flush=True)
        counters = fake.run(stop)
    print("fake-ros2 counters: " + ", ".join(f"{k} {v}" for k, v in counters.items()))
    return 0
