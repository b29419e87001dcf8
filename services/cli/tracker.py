"""``swarm tracker``: SwisTrack's overhead-camera tracking -> each robot's ``pose`` on the bus."""

from __future__ import annotations

import argparse

from .common import (
    CLIError,
    add_log_level,
    add_settings_argument,
    endpoint,
    finite_float,
    help_default,
    id_map,
    positive_float,
    positive_int,
    robot_at,
    settings_from_args,
    unique_robots,
    xy,
)

NAME = "tracker"
HELP = "attach a SwisTrack tracker: its blobs become the robots' poses (source tracker)"
DESCRIPTION = (
    "Connect to a SwisTrack server (TCP, NMEA), subscribe to its steps and publish one Pose per robot and frame on "
    "swarm/<swarm>/<robot>/pose with source tracker and t = the wall time the frame ended. Reconnects with backoff "
    "(0.2 s doubling to 5 s). Bad checksums, malformed and over-long lines, unknown and duplicate ids, unassociated "
    "blobs, non-finite poses, repeated or backwards frame numbers and lost robots are counted; the counters are "
    "printed every 10 s and at exit. --settings FILE.toml gives every field at once (what swarm lab hands its tracker); "
    "flags override it."
)
FIELDS = ("swistrack", "swarm", "layout", "units", "heading_offset", "heading_sign", "origin", "associate", "gate", "lost_after", "status_every", "ids")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.config.zenoh_config import add_zenoh_arguments
    from services.real.protocols.swistrack import LAYOUTS
    from services.real.trackers.swistrack import TrackerSettings as T

    p.add_argument("--swistrack", type=endpoint, metavar="HOST:PORT", help=f"the SwisTrack server {help_default(T, 'swistrack')}; it listens on 3000 by default")
    p.add_argument("--layout", choices=LAYOUTS, help="$PARTICLE field layout: 2011 (id,x_img,y_img,theta,x_world,y_world) or 2022 (default 2011)")
    p.add_argument("--ids", type=id_map, metavar="ID=ROBOT,...", help="tracker ids to robot names, e.g. 8=r1,11=r2 (one id per robot)")
    p.add_argument("--associate", action="store_true", default=None, help="match blobs without a known id to the robots' last positions")
    p.add_argument("--initial", type=robot_at, action="append", default=[], metavar="ROBOT=X,Y",
                   help="a robot's starting position [m] (once per robot; needed by --associate)")  # fmt: skip
    p.add_argument("--gate", type=positive_float, help=f"farthest a blob may be from a robot's last position to be matched [m] {help_default(T, 'gate')}")
    p.add_argument("--lost-after", type=positive_int, help=f"frames without a blob before a robot counts as lost {help_default(T, 'lost_after')}")
    p.add_argument("--units", choices=("m", "mm"), help="units of SwisTrack's world coordinates (default m)")
    p.add_argument("--pixels", action="store_true", help="use image coordinates (x right, y up after negating the image's y) instead of world ones")
    p.add_argument("--pixels-per-meter", type=positive_float, help="image scale, with --pixels")
    p.add_argument("--heading-offset", type=finite_float, metavar="RAD", help="theta = offset + sign * theta_img (EPFL setup: offset pi/2, sign -1; default 0)")
    p.add_argument("--heading-sign", type=int, choices=(1, -1))
    p.add_argument("--origin", type=xy, metavar="X,Y", help="arena origin in the tracker's frame [m], subtracted (default 0,0)")
    p.add_argument("--status-every", type=positive_float, help=f"print the counters every S seconds {help_default(T, 'status_every')}")
    add_settings_argument(p, "the tracker")
    p.add_argument("--swarm", help="swarm name in the keys (default demo)")
    add_log_level(p, "info")
    add_zenoh_arguments(p)


def run(args: argparse.Namespace) -> int:
    from services.config.runtime import session, setup_logging, stop_on_signals
    from services.config.zenoh_config import options_from_args
    from services.real.trackers.swistrack import Tracker, TrackerSettings

    setup_logging(args.log_level)
    if args.pixels and args.pixels_per_meter is None:
        raise CLIError("--pixels needs --pixels-per-meter S")
    if args.pixels_per_meter is not None and not args.pixels:
        raise CLIError("--pixels-per-meter is the image scale: add --pixels to use image coordinates")
    fixed: dict[str, object] = {}
    if args.pixels:
        fixed["pixels_per_meter"] = args.pixels_per_meter
    if args.initial:
        fixed["initial"] = unique_robots(args.initial, "--initial")
    settings = settings_from_args(TrackerSettings, args, list(FIELDS), **fixed)
    stop = stop_on_signals()
    with session(options_from_args(args)) as sess:
        tracker = Tracker(sess, settings)
        print(f"tracker: swistrack {settings.swistrack} -> swarm/{settings.swarm}/<robot>/pose (Ctrl-C to stop)", flush=True)
        counters = tracker.run(stop)
    print("tracker counters: " + ", ".join(f"{k} {v}" for k, v in counters.items()))
    return 0
