"""``swarm gateway``: one Khepera III robot behind its keys (``cmd_vel`` in, ``odom`` out; with ``--rab``, its range-and-bearing board's ``obs``)."""

from __future__ import annotations

import argparse

from .common import CLIError, add_log_level, add_swarm_argument, positive_float, robot_name
from .tracker import endpoint, id_map

NAME = "gateway"
HELP = "drive a Khepera III from its robot's cmd_vel and publish its encoders as odom (--rab: its range-and-bearing board as obs)"
DESCRIPTION = (
    "A TCP client of the robot's serial line (the robot's own server or a serial-to-TCP bridge): every 1/--odom-rate s "
    "it sends the wheel speeds for the latest twist (zero after --cmd-timeout without one: deadman; wheel speeds limited "
    "to --max-speed with the curvature kept, and to --max-accel), reads the encoders and publishes Odometry. Reconnects "
    "with backoff; missing or malformed replies are counted; zero speeds on exit; counters every 10 s and at exit. "
    "With --rab, a second TCP client reads the range-and-bearing board's $RELATIVEPOSITION,<id>,<range>,<bearing> lines "
    "(range in m, bearing in rad in the robot's frame: 0 ahead, counter-clockwise positive) and publishes the readings of "
    "the --rab-ids robots as RangeBearing on swarm/<swarm>/<robot>/obs, one message per batch received; it reconnects "
    "the same way; unknown ids and malformed lines are counted (rab_ counters)."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from agents.core.kinematics import KHEPERA3_AXLE, KHEPERA3_MAX_WHEEL_SPEED
    from services.config.zenoh_config import add_zenoh_arguments
    from services.real.khepera import UNITS_PER_MMS, UNITS_PER_MMS_FIRMWARE3

    p.add_argument("--robot", type=robot_name, required=True, help="the robot's bus name, e.g. r0")
    p.add_argument("--khepera", type=endpoint, required=True, metavar="HOST:PORT", help="the robot's serial line over TCP")
    p.add_argument("--axle", type=positive_float, default=KHEPERA3_AXLE, help=f"wheel base [m] (default {KHEPERA3_AXLE})")
    p.add_argument("--units-per-mms", type=positive_float, default=UNITS_PER_MMS,
                   help=f"motor units per mm/s (default {UNITS_PER_MMS}, firmware < 3.0; --firmware3 for {UNITS_PER_MMS_FIRMWARE3})")  # fmt: skip
    p.add_argument("--firmware3", action="store_true", help=f"firmware >= 3.0: {UNITS_PER_MMS_FIRMWARE3} units per mm/s")
    p.add_argument("--left-sign", type=int, choices=(1, -1), default=1, help="1 or -1: a wheel mounted the other way round")
    p.add_argument("--right-sign", type=int, choices=(1, -1), default=1)
    p.add_argument("--max-speed", type=positive_float, default=KHEPERA3_MAX_WHEEL_SPEED, help=f"per wheel [m/s] (default {KHEPERA3_MAX_WHEEL_SPEED}, regulated)")
    p.add_argument("--max-accel", type=positive_float, default=1.0, help="per wheel [m/s^2] (default 1)")
    p.add_argument("--cmd-timeout", type=positive_float, default=0.5, help="deadman: zero speeds after this long without a twist [s] (default 0.5)")
    p.add_argument("--odom-rate", type=positive_float, default=20.0, help="commands and encoder reads per second (default 20)")
    p.add_argument("--rab", action="store_true", help="also read the range-and-bearing board (needs --rab-endpoint): range [m], bearing [rad, robot frame] -> obs")
    p.add_argument("--rab-endpoint", type=endpoint, metavar="HOST:PORT", help="the board's serial line over TCP")
    p.add_argument("--rab-ids", type=id_map, default={}, metavar="ID=ROBOT,...", help="board ids (0..31) to robot names, e.g. 3=r1,4=r2; other ids are counted and dropped")
    add_swarm_argument(p)
    add_log_level(p, "info")
    add_zenoh_arguments(p)


def run(args: argparse.Namespace) -> int:
    from services.config.runtime import session, setup_logging, stop_on_signals
    from services.config.zenoh_config import options_from_args
    from services.real.gateway import Gateway, GatewaySettings
    from services.real.khepera import UNITS_PER_MMS_FIRMWARE3

    if args.rab and args.rab_endpoint is None:
        raise CLIError("--rab needs the board's endpoint: --rab-endpoint HOST:PORT")
    if not args.rab and (args.rab_endpoint is not None or args.rab_ids):
        raise CLIError("--rab-endpoint and --rab-ids are for the range-and-bearing board: add --rab")
    host, port = args.khepera
    rab_host, rab_port = args.rab_endpoint if args.rab else (None, None)
    try:
        settings = GatewaySettings(
            robot=args.robot,
            host=host,
            port=port,
            swarm=args.swarm,
            axle=args.axle,
            units_per_mms=UNITS_PER_MMS_FIRMWARE3 if args.firmware3 else args.units_per_mms,
            left_sign=args.left_sign,
            right_sign=args.right_sign,
            max_speed=args.max_speed,
            max_accel=args.max_accel,
            cmd_timeout=args.cmd_timeout,
            odom_rate=args.odom_rate,
            rab_host=rab_host,
            rab_port=rab_port,
            rab_ids=args.rab_ids,
        )
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    setup_logging(args.log_level)
    stop = stop_on_signals()
    with session(options_from_args(args)) as sess:
        gateway = Gateway(sess, settings)
        print(f"gateway {args.robot}: khepera {host}:{port} <-> swarm/{args.swarm}/{args.robot}/cmd_vel, odom (Ctrl-C to stop)", flush=True)
        if settings.rab:
            print(f"gateway {args.robot}: range-and-bearing board {rab_host}:{rab_port} -> swarm/{args.swarm}/{args.robot}/obs", flush=True)
        counters = gateway.run(stop)
    print("gateway counters: " + ", ".join(f"{k} {v}" for k, v in counters.items()))
    return 0
