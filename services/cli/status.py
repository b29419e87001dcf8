"""``swarm status``: who is alive in the swarm, and how recently each robot's keys carried a message."""

from __future__ import annotations

import argparse

from .common import nonneg_float, swarm_name

NAME = "status"
HELP = "who is alive in the swarm (liveliness: robot, role) and each robot's message rates; a health check"
DESCRIPTION = (
    "Connect to a router (default tcp/127.0.0.1:7447, as a client), list every liveliness token (robot, role: agent, "
    "gateway, simulator under robot 'world', ...) and listen for --window seconds to give each robot's message rate "
    "per key kind and the age of its last message. Exit status 0 when the router answers (and every --expect is "
    "alive), 1 when no router answers or an expected process is missing: usable as a container health check."
)


def _expected(text: str) -> str:
    """ROBOT/ROLE or SWARM/ROBOT/ROLE, the role one of the roles table's (a robot's: agent, gateway; the world's:
    simulator, sense, tracker, recorder, viewer): a misspelt health check is refused, not forever unhealthy."""
    from schemas.keys import NAME, ROBOT_ROLES, WORLD, WORLD_ROLES

    parts = text.split("/")
    if len(parts) not in (2, 3) or not all(parts):
        raise argparse.ArgumentTypeError(f"expected ROBOT/ROLE (e.g. r0/agent, world/simulator) or SWARM/ROBOT/ROLE, got {text!r}")
    if bad := [p for p in parts if not NAME.match(p)]:  # a wildcard would never be one process: never healthy
        raise argparse.ArgumentTypeError(f"{text!r}: {bad[0]!r} is not a name (letters, digits, _ and -; no wildcards: one --expect per process)")
    robot, role = parts[-2], parts[-1]
    roles = WORLD_ROLES if robot == WORLD else ROBOT_ROLES
    if role not in roles:
        raise argparse.ArgumentTypeError(f"{text!r}: {robot}'s roles are {', '.join(roles)}, not {role!r}")
    return text


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.config.zenoh_config import add_zenoh_arguments

    p.add_argument("--swarm", type=swarm_name, metavar="NAME", help="only this swarm (default: every swarm on the router)")
    p.add_argument("--window", type=nonneg_float, default=1.0, help="listen this long for the message rates [s] (default 1; 0: tokens only)")
    p.add_argument("--expect", type=_expected, action="append", default=[], metavar="ROBOT/ROLE",
                   help="exit 1 unless this process is healthy, e.g. r0/agent or world/simulator (repeatable): its token alive "
                   "(in --swarm, or in the one swarm that has it) and, with --window > 0, its own output seen in the window "
                   "(an agent's cmd_vel, a gateway's odom, the simulator's clock or poses, sense's obs, a tracker's poses)")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="print nothing; the exit status only")
    add_zenoh_arguments(p, default_mode="client")


def run(args: argparse.Namespace) -> int:
    import time

    from services.config.runtime import EXIT_INCOMPLETE, EXIT_OK, session
    from services.config.zenoh_config import ZenohSetupError, options_from_args
    from services.ops.status import StatusBoard, format_board, survey

    opts = options_from_args(args)
    if not opts.connect and not opts.config_file:
        opts = type(opts)(opts.mode, ("tcp/127.0.0.1:7447",), opts.listen, opts.config_file, opts.scouting, opts.extra)
    board = StatusBoard(args.swarm)
    try:
        with session(opts) as sess:
            survey(sess, board, args.window)
            now = time.monotonic()
    except ZenohSetupError as exc:
        if not args.quiet:
            print(f"swarm status: {exc}")
        return EXIT_INCOMPLETE
    bad = board.unhealthy(args.expect, args.window)
    if not args.quiet:
        print(f"router at {', '.join(opts.connect) or 'the configured endpoints'} answered")
        print(format_board(board, args.window, now))
        if bad:
            print("not healthy: " + "; ".join(f"{entry} ({why})" for entry, why in bad))
    return EXIT_INCOMPLETE if bad else EXIT_OK
