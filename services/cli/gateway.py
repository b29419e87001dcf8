"""``swarm gateway``: one Khepera III robot behind its keys (``cmd_vel`` in, ``odom`` out; with ``--rab``, its range-and-bearing board's ``obs``)."""

from __future__ import annotations

import argparse

from .common import CLIError, add_log_level, add_settings_argument, endpoint, help_default, id_map, nonneg_float, positive_float, robot_name, settings_from_args

NAME = "gateway"
HELP = "drive a Khepera III from its robot's cmd_vel and publish its encoders as odom (--rab: its range-and-bearing board as obs)"
DESCRIPTION = (
    "A TCP client of the robot's serial line (the robot's own server or a serial-to-TCP bridge): a twist on cmd_vel goes "
    "to the wheels as it arrives, through the drive model (wheel speeds limited to --max-speed with the curvature kept, "
    "and each command within --max-accel x the time since the previous command), at most one command per --min-period; "
    "every 1/--odom-rate s it also sends the wheel speeds (zero after --cmd-timeout without a twist: deadman), reads the "
    "encoders and publishes Odometry. On every connection the first "
    "command is zero speeds; zero speeds on every exit it can catch (SIGINT, SIGTERM, SIGHUP, SIGQUIT). Reconnects "
    "with backoff; missing and late replies are counted, and a robot that answers later than --reply-timeout is named "
    "in one warning line with the delay measured. Counters every 10 s and at exit. "
    "With --rab, a second TCP client reads the range-and-bearing board's $RELATIVEPOSITION,<id>,<range>,<bearing> lines "
    "(range in m, bearing in rad in the robot's frame: 0 ahead, counter-clockwise positive) and publishes the readings of "
    "the --rab-ids robots as RangeBearing on swarm/<swarm>/<robot>/obs, one message per batch received; it reconnects "
    "the same way; unknown ids and malformed lines are counted (rab_ counters). "
    "--settings FILE.toml gives every field at once (what swarm lab hands each gateway); flags override it."
)

# flag dest -> GatewaySettings field (the rest come from --settings or the defaults)
FIELDS = ("robot", "khepera", "swarm", "axle", "units_per_mms", "left_sign", "right_sign", "max_speed", "max_accel", "cmd_timeout",
          "odom_rate", "min_period", "reply_timeout", "status_every")  # fmt: skip


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.config.zenoh_config import add_zenoh_arguments
    from services.real.gateways.khepera import MAX_REPLY_TIMEOUT, GatewaySettings as G
    from services.real.protocols.khepera import UNITS_PER_MMS_FIRMWARE3

    p.add_argument("--robot", type=robot_name, help="the robot's bus name, e.g. r0 (required unless --settings gives it)")
    p.add_argument("--khepera", type=endpoint, metavar="HOST:PORT", help="the robot's serial line over TCP (required unless --settings gives it)")
    p.add_argument("--axle", type=positive_float, help=f"wheel base [m] {help_default(G, 'axle')}")
    p.add_argument("--units-per-mms", type=positive_float,
                   help=f"motor units per mm/s {help_default(G, 'units_per_mms')}, firmware < 3.0; --firmware3 for {UNITS_PER_MMS_FIRMWARE3})")  # fmt: skip
    p.add_argument("--firmware3", action="store_true", help=f"firmware >= 3.0: {UNITS_PER_MMS_FIRMWARE3} units per mm/s")
    p.add_argument("--left-sign", type=int, choices=(1, -1), help="1 or -1: a wheel mounted the other way round (default 1)")
    p.add_argument("--right-sign", type=int, choices=(1, -1))
    p.add_argument("--max-speed", type=positive_float, help=f"per wheel [m/s] {help_default(G, 'max_speed')}; regulated")
    p.add_argument("--max-accel", type=positive_float, help=f"per wheel [m/s^2] {help_default(G, 'max_accel')}")
    p.add_argument("--cmd-timeout", type=positive_float,
                   help=f"deadman: zero speeds after this long without a twist [s] {help_default(G, 'cmd_timeout')}; at most 5 s")  # fmt: skip
    p.add_argument("--odom-rate", type=positive_float, help=f"commands and encoder reads per second {help_default(G, 'odom_rate')}; 1 to 500, "
                   "and at least two looks at the deadman within --cmd-timeout")  # fmt: skip
    p.add_argument("--min-period", type=nonneg_float,
                   help=f"the shortest time between two wheel commands [s] {help_default(G, 'min_period')}: twists that come faster "
                   "are thinned to their latest; at most 1/--odom-rate")  # fmt: skip
    p.add_argument("--reply-timeout", type=positive_float,
                   help=f"the longest wait for one reply of the robot [s] {help_default(G, 'reply_timeout')}; at most {MAX_REPLY_TIMEOUT:g} s")  # fmt: skip
    p.add_argument("--status-every", type=positive_float, help=f"log the counters every S seconds {help_default(G, 'status_every')}")
    p.add_argument("--rab", action="store_true", help="also read the range-and-bearing board (needs --rab-endpoint): range [m], bearing [rad, robot frame] -> obs")
    p.add_argument("--rab-endpoint", type=endpoint, metavar="HOST:PORT", help="the board's serial line over TCP")
    p.add_argument("--rab-ids", type=id_map, metavar="ID=ROBOT,...", help="board ids (0..31) to robot names, e.g. 3=r1,4=r2; other ids are counted and dropped")
    add_settings_argument(p, "the gateway")
    p.add_argument("--swarm", help="swarm name in the keys (default demo)")
    add_log_level(p, "info")
    add_zenoh_arguments(p)


def run(args: argparse.Namespace) -> int:
    from services.config.runtime import session, setup_logging, stop_on_signals
    from services.config.zenoh_config import options_from_args
    from services.real.gateways.khepera import Gateway, GatewaySettings
    from services.real.protocols.khepera import UNITS_PER_MMS_FIRMWARE3

    if args.rab and args.rab_endpoint is None:
        raise CLIError("--rab needs the board's endpoint: --rab-endpoint HOST:PORT")
    if not args.rab and (args.rab_endpoint is not None or args.rab_ids):
        raise CLIError("--rab-endpoint and --rab-ids are for the range-and-bearing board: add --rab")
    if args.firmware3 and args.units_per_mms is not None:
        raise CLIError("give --firmware3 or --units-per-mms, not both")
    fixed: dict[str, object] = {}
    if args.firmware3:
        fixed["units_per_mms"] = UNITS_PER_MMS_FIRMWARE3
    if args.rab:
        fixed["rab"] = {"endpoint": args.rab_endpoint, "ids": args.rab_ids or {}}
    settings = settings_from_args(GatewaySettings, args, list(FIELDS), **fixed)
    setup_logging(args.log_level)
    stop = stop_on_signals()
    with session(options_from_args(args)) as sess:
        gateway = Gateway(sess, settings)
        keys = f"swarm/{settings.swarm}/{settings.robot}"
        print(f"gateway {settings.robot}: khepera {settings.khepera} <-> {keys}/cmd_vel, odom (Ctrl-C to stop)", flush=True)
        if settings.rab is not None:
            print(f"gateway {settings.robot}: range-and-bearing board {settings.rab.endpoint} -> {keys}/obs", flush=True)
        counters = gateway.run(stop)
    print("gateway counters: " + ", ".join(f"{k} {v}" for k, v in counters.items()))
    return 0
