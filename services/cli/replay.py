"""``swarm replay``: republish a recording on its original keys."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .common import REBUILD_HINT, CLIError, add_log_level, key_expression, number

MIN_SPEED, MAX_SPEED = 1e-3, 1e6  # services.record.replay's bounds (not imported here: swarm --help stays fast)
speed = number(float, lambda v: MIN_SPEED <= v <= MAX_SPEED, f"a time scale from {MIN_SPEED:g} to {MAX_SPEED:g}")

NAME = "replay"
HELP = "republish a recording on its original keys"
DESCRIPTION = (
    "Republish recorded messages on their original keys with the original timing scaled by --speed. "
    "Replaying only obs and odom (--key swarm/demo/*/obs --key swarm/demo/*/odom) drives live agents from a recording. "
    "Refuses (exit 2) while a live process publishes the keys it would replay (the recorded swarm's simulator, "
    "tracker, sense, a robot's gateway or agent: their messages and the replay's would mix), unless --onto-live."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.config.zenoh_config import add_zenoh_arguments

    p.add_argument("input", metavar="IN.mcap")
    p.add_argument("--speed", type=speed, default=1.0, help=f"time scale, {MIN_SPEED:g} to {MAX_SPEED:g} (default 1 = recorded timing)")
    p.add_argument("--as-fast-as-possible", action="store_true", help="no pacing")
    p.add_argument("--key", type=key_expression, action="append", default=[], metavar="EXPR", help="only keys matching this expression (repeatable)")
    p.add_argument("--loop", action="store_true", help="start again at the end (until interrupted; a pass that replays nothing ends it)")
    p.add_argument("--onto-live", action="store_true",
                   help="replay even while live processes publish the same keys (their messages and the replay's mix)")  # fmt: skip
    add_log_level(p, "info")
    add_zenoh_arguments(p)


def run(args: argparse.Namespace) -> int:
    from services.config.runtime import EXIT_INCOMPLETE, EXIT_INTERRUPTED, EXIT_OK, session, setup_logging, stop_on_signals
    from services.config.zenoh_config import options_from_args
    from services.record.mcap_io import check_recording
    from services.record.replay import live_publishers, replay

    setup_logging(args.log_level)
    check_recording(args.input, hint=REBUILD_HINT)
    stop = stop_on_signals()
    with session(options_from_args(args)) as sess:
        live = live_publishers(sess, Path(args.input), list(args.key))
        if live and not args.onto_live:
            raise CLIError(f"the recording's keys have live publishers ({', '.join(live)}): a replay would double their messages; "
                           "stop them, replay other keys (--key), or give --onto-live")  # fmt: skip
        if live:
            print(f"swarm replay: warning: replaying onto live publishers of the same keys ({', '.join(live)})", file=sys.stderr)
        n, bad = replay(sess, Path(args.input), stop, keys=list(args.key), speed=None if args.as_fast_as_possible else args.speed, loop=args.loop)
    print(f"replayed {n} messages from {args.input}" + (f"; {bad} records that are not valid messages skipped" if bad else ""))
    if stop.is_set() and not args.loop:
        return EXIT_INTERRUPTED
    if n == 0:
        wanted = " or ".join(args.key) or "any key"
        print(f"swarm replay: nothing replayed: no valid message of {args.input} matches {wanted}", file=sys.stderr)
        return EXIT_INCOMPLETE
    return EXIT_OK
