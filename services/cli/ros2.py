"""``swarm ros2 robot|tracker|view``: ROS 2 robots, ROS 2 motion capture and the swarm seen from ROS 2, on the same keys."""

from __future__ import annotations

import argparse
from typing import Any

from .common import CLIError, add_log_level, add_settings_argument, finite_float, help_default, nonneg_float, positive_float, robot_name, xy

NAME = "ros2"
HELP = "ROS 2 on the swarm's keys: drive a ROS 2 robot (robot), attach ROS 2 motion capture (tracker), publish the swarm to ROS 2 (view)"
DESCRIPTION = (
    "ROS 2 nodes on the swarm's Zenoh network, with no ROS 2 installation on this side: natively over rmw_zenoh "
    "(--transport rmw_zenoh: ROS 2's Zenoh middleware; the nodes appear in `ros2 node list`), or for robots on Fast DDS "
    "or Cyclone DDS through zenoh-plugin-ros2dds loaded by the router (--transport dds). Messages are CDR of the ROS 2 "
    "Jazzy definitions (geometry_msgs/Twist or TwistStamped, nav_msgs/Odometry, geometry_msgs/PoseStamped). "
    "`swarm ros2 COMMAND --help` for each."
)
ROBOT_FIELDS = ("robot", "swarm", "namespace", "cmd_vel", "odom", "twist", "frame_id", "transport", "domain", "axle", "max_speed", "max_accel",
                "cmd_timeout", "rate", "min_period", "status_every")  # fmt: skip
TRACKER_FIELDS = ("swarm", "template", "transport", "domain", "heading_offset", "heading_sign", "origin", "lost_after", "status_every")
VIEW_FIELDS = ("swarm", "prefix", "beliefs", "frame_id", "transport", "domain", "status_every")


def _transport(p: argparse.ArgumentParser) -> None:
    p.add_argument("--transport", choices=("rmw_zenoh", "dds"),
                   help="rmw_zenoh (ROS 2's Zenoh middleware, default) or dds (robots on a DDS middleware, through zenoh-plugin-ros2dds in the router)")  # fmt: skip
    p.add_argument("--domain", type=int, help="ROS_DOMAIN_ID, 0 to 232 (default 0)")


def _common(p: argparse.ArgumentParser, what: str) -> None:
    from services.config.zenoh_config import add_zenoh_arguments

    add_settings_argument(p, what)
    p.add_argument("--swarm", help="swarm name in the keys (default demo)")
    add_log_level(p, "info")
    add_zenoh_arguments(p)


def _robot_arguments(p: argparse.ArgumentParser) -> None:
    from services.real.gateways.ros2 import Ros2GatewaySettings as G

    p.add_argument("--robot", type=robot_name, help="the robot's bus name, e.g. r0 (required unless --settings gives it)")
    p.add_argument("--namespace", metavar="NS", help="the robot's ROS 2 namespace (default /<robot>)")
    p.add_argument("--cmd-vel", metavar="TOPIC", help="its velocity command topic, relative to the namespace unless it starts with / (default cmd_vel)")
    p.add_argument("--odom", metavar="TOPIC", help="its nav_msgs/Odometry topic (default odom)")
    p.add_argument("--twist", choices=("plain", "stamped"),
                   help="geometry_msgs/Twist (plain: TurtleBot, e-puck2; default) or TwistStamped (stamped: ros2_control's diff_drive_controller from Jazzy on)")  # fmt: skip
    p.add_argument("--frame-id", help="the TwistStamped header's frame (default base_link)")
    _transport(p)
    p.add_argument("--axle", type=positive_float, help=f"wheel base [m] {help_default(G, 'axle')}")
    p.add_argument("--max-speed", type=positive_float, help=f"per wheel [m/s] {help_default(G, 'max_speed')}")
    p.add_argument("--max-accel", type=positive_float, help=f"per wheel [m/s^2] {help_default(G, 'max_accel')}")
    p.add_argument("--cmd-timeout", type=positive_float, help=f"deadman: zero twist after this long without one [s] {help_default(G, 'cmd_timeout')}; at most 5 s")
    p.add_argument("--rate", type=positive_float, help=f"commands per second, twists or none {help_default(G, 'rate')}; at least two looks at the deadman within --cmd-timeout")
    p.add_argument("--min-period", type=nonneg_float, help=f"the shortest time between two commands [s] {help_default(G, 'min_period')}")
    p.add_argument("--status-every", type=positive_float, help=f"log the counters every S seconds {help_default(G, 'status_every')}")
    _common(p, "the gateway")


def _body(text: str) -> tuple[str, str]:
    robot, sep, topic = text.partition("=")
    if not sep or not topic:
        raise argparse.ArgumentTypeError(f"expected ROBOT=TOPIC (r0=/vrpn_mocap/r0/pose), got {text!r}")
    return robot_name(robot), topic


def _tracker_arguments(p: argparse.ArgumentParser) -> None:
    from services.real.trackers.ros2 import Ros2TrackerSettings as T

    p.add_argument("--body", type=_body, action="append", default=[], metavar="ROBOT=TOPIC",
                   help="a robot and its rigid body's PoseStamped topic, e.g. r0=/vrpn_mocap/r0/pose (repeatable)")  # fmt: skip
    p.add_argument("--robots", type=lambda t: [robot_name(r) for r in t.split(",") if r], metavar="R,R,...",
                   help="robots whose topics come from --template")  # fmt: skip
    p.add_argument("--template", metavar="TOPIC", help=f"a body's topic from its robot's name {help_default(T, 'template')}")
    _transport(p)
    p.add_argument("--heading-offset", type=finite_float, metavar="RAD", help="theta = offset + sign * yaw (default 0)")
    p.add_argument("--heading-sign", type=int, choices=(1, -1))
    p.add_argument("--origin", type=xy, metavar="X,Y", help="arena origin in the motion-capture frame [m], subtracted (default 0,0)")
    p.add_argument("--lost-after", type=positive_float, help=f"seconds without a body's pose before its robot counts as lost {help_default(T, 'lost_after')}")
    p.add_argument("--status-every", type=positive_float, help=f"log the counters every S seconds {help_default(T, 'status_every')}")
    _common(p, "the tracker")


def _view_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--prefix", metavar="TOPIC", help="the topics' prefix: <prefix>/<robot>/pose (default /swarm/<swarm>)")
    p.add_argument("--beliefs", action=argparse.BooleanOptionalAction, default=None,
                   help="also each agent's beliefs: <prefix>/<observer>/belief/<neighbour> (PoseWithCovarianceStamped, arena frame; "
                        "one publisher per observer and neighbour) (default: off; --no-beliefs overrides a --settings file)")  # fmt: skip
    p.add_argument("--frame-id", help="the poses' frame (default arena)")
    _transport(p)
    p.add_argument("--status-every", type=positive_float, help="log the counters every S seconds (default 10)")
    _common(p, "the view")


SUBCOMMANDS = {
    "robot": ("drive a ROS 2 robot from its cmd_vel key and publish its nav_msgs/Odometry as odom",
              "Our cmd_vel goes to the robot's ROS 2 cmd_vel topic through the drive model (per-wheel speed limit with the curvature "
              "kept, acceleration limit on the command's own clock, deadman: zero twist after --cmd-timeout without one), as "
              "the twist of the limited wheels: sent as it arrives (at most one per --min-period) and every 1/--rate s. Its "
              "nav_msgs/Odometry becomes swarm/<swarm>/<robot>/odom (measured u, omega and the odometry pose). Zero twist on "
              "every exit it can catch; malformed CDR is counted and dropped. Counters every --status-every s and at exit.",
              _robot_arguments),
    "tracker": ("attach ROS 2 motion capture: one PoseStamped per rigid body -> its robot's pose (source tracker)",
                "Subscribes each body's geometry_msgs/PoseStamped (vrpn_mocap: /vrpn_mocap/<body>/pose; OptiTrack, Vicon, "
                "Qualisys drivers) and publishes swarm/<swarm>/<robot>/pose (heading = the quaternion's yaw, through the "
                "frame offset and origin). Malformed CDR, NaN and zero quaternions are counted; a body unheard for "
                "--lost-after s is counted lost once.",
                _tracker_arguments),
    "view": ("publish every robot's pose (and, --beliefs, every agent's beliefs) to ROS 2 (ros2 topic echo, RViz2, Foxglove)",
             "Each robot's pose key becomes the ROS 2 topic <prefix>/<robot>/pose (geometry_msgs/PoseStamped), from one node "
             "named swarm_view. With --beliefs, each agent's belief of each neighbour becomes <prefix>/<observer>/belief/"
             "<neighbour> (geometry_msgs/PoseWithCovarianceStamped in the arena frame, from the observer's latest pose: the "
             "position and its x/y covariance; the heading is not estimated, its variance 1e6). Bad payloads are counted.",
             _view_arguments),
}  # fmt: skip


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="ros2_command", metavar="COMMAND", required=True)
    for name, (help_, description, add) in SUBCOMMANDS.items():
        add(sub.add_parser(name, help=help_, description=description))


def run(args: argparse.Namespace) -> int:
    from services.config.runtime import session, setup_logging, stop_on_signals
    from services.config.zenoh_config import options_from_args

    from .common import settings_from_args

    setup_logging(args.log_level)
    if args.ros2_command == "robot":
        from services.real.gateways.ros2 import Ros2Gateway, Ros2GatewaySettings

        settings = settings_from_args(Ros2GatewaySettings, args, list(ROBOT_FIELDS))
        make: Any = Ros2Gateway
        cmd, odom = settings.topics()
        line = f"ros2 robot {settings.robot}: swarm/{settings.swarm}/{settings.robot}/cmd_vel -> {cmd} ({settings.twist_type}), {odom} -> odom, over {settings.transport}"
    elif args.ros2_command == "tracker":
        from services.real.trackers.ros2 import Ros2Tracker, Ros2TrackerSettings

        fixed: dict[str, object] = {}
        if args.body:
            bodies = dict(args.body)
            if len(bodies) != len(args.body):
                raise CLIError("--body: a robot given twice")
            fixed["bodies"] = bodies
        if args.robots:
            fixed["robots"] = args.robots
        settings = settings_from_args(Ros2TrackerSettings, args, list(TRACKER_FIELDS), **fixed)
        make = Ros2Tracker
        line = f"ros2 tracker: {', '.join(f'{t} -> {r}' for r, t in settings.topics().items())} (swarm/{settings.swarm}/<robot>/pose), over {settings.transport}"
    else:
        from services.view.ros2 import Ros2View, Ros2ViewSettings

        settings = settings_from_args(Ros2ViewSettings, args, list(VIEW_FIELDS))
        make = Ros2View
        line = f"ros2 view: swarm/{settings.swarm}/<robot>/pose -> {settings.topic_prefix}/<robot>/pose"
        if settings.beliefs:
            line += f", swarm/{settings.swarm}/<robot>/belief -> {settings.topic_prefix}/<robot>/belief/<neighbour>"
        line += f", over {settings.transport}"
    stop = stop_on_signals()
    with session(options_from_args(args)) as sess:
        service = make(sess, settings)
        print(line + " (Ctrl-C to stop)", flush=True)
        counters = service.run(stop)
    print(f"ros2 {args.ros2_command} counters: " + ", ".join(f"{k} {v}" for k, v in counters.items()))
    return 0
