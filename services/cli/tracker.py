"""``swarm tracker``: SwisTrack's overhead-camera tracking -> each robot's ``pose`` on the bus."""

from __future__ import annotations

import argparse

from .common import CLIError, add_log_level, add_swarm_argument, endpoint, id_map, positive_float, positive_int, robot_at, xy

NAME = "tracker"
HELP = "attach a SwisTrack tracker: its blobs become the robots' poses (source tracker)"
DESCRIPTION = (
    "Connect to a SwisTrack server (TCP, NMEA), subscribe to its steps and publish one Pose per robot and frame on "
    "swarm/<swarm>/<robot>/pose with source tracker and t = the wall time the frame ended. Reconnects with backoff "
    "(0.2 s doubling to 5 s). Bad checksums, malformed and over-long lines, unknown ids, unassociated blobs and lost "
    "robots are counted; the counters are printed every 10 s and at exit."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.config.zenoh_config import add_zenoh_arguments
    from services.real.nmea import LAYOUTS

    p.add_argument("--swistrack", type=endpoint, required=True, metavar="HOST:PORT", help="the SwisTrack server (it listens on 3000 by default)")
    p.add_argument("--layout", choices=LAYOUTS, default="2011", help="$PARTICLE field layout: 2011 (id,x_img,y_img,theta,x_world,y_world) or 2022")
    p.add_argument("--ids", type=id_map, default={}, metavar="ID=ROBOT,...", help="tracker ids to robot names, e.g. 8=r1,11=r2")
    p.add_argument("--associate", action="store_true", help="match blobs without a known id to the robots' last positions")
    p.add_argument("--initial", type=robot_at, action="append", default=[], metavar="ROBOT=X,Y", help="a robot's starting position [m] (repeatable; needed by --associate)")
    p.add_argument("--gate", type=positive_float, default=0.2, help="farthest a blob may be from a robot's last position to be matched [m] (default 0.2)")
    p.add_argument("--lost-after", type=positive_int, default=30, help="frames without a blob before a robot counts as lost (default 30)")
    p.add_argument("--units", choices=("m", "mm"), default="m", help="units of SwisTrack's world coordinates (default m)")
    p.add_argument("--pixels", action="store_true", help="use image coordinates (x right, y up after negating the image's y) instead of world ones")
    p.add_argument("--pixels-per-meter", type=positive_float, help="image scale, with --pixels")
    p.add_argument("--heading-offset", type=float, default=0.0, metavar="RAD", help="theta = offset + sign * theta_img (EPFL setup: offset pi/2, sign -1)")
    p.add_argument("--heading-sign", type=int, choices=(1, -1), default=1)
    p.add_argument("--origin", type=xy, default=(0.0, 0.0), metavar="X,Y", help="arena origin in the tracker's frame [m], subtracted")
    p.add_argument("--status-every", type=positive_float, default=10.0, help="print the counters every S seconds (default 10)")
    add_swarm_argument(p)
    add_log_level(p, "info")
    add_zenoh_arguments(p)


def run(args: argparse.Namespace) -> int:
    from services.config.runtime import session, setup_logging, stop_on_signals
    from services.config.zenoh_config import options_from_args
    from services.real.tracker import MapperSettings, Tracker, TrackerSettings

    setup_logging(args.log_level)
    if args.pixels and args.pixels_per_meter is None:
        raise CLIError("--pixels needs --pixels-per-meter S")
    try:
        mapper = MapperSettings(
            ids=args.ids,
            associate=args.associate,
            initial=dict(args.initial),
            gate=args.gate,
            lost_after=args.lost_after,
            units=args.units,
            pixels_per_meter=args.pixels_per_meter if args.pixels else None,
            heading_offset=args.heading_offset,
            heading_sign=args.heading_sign,
            origin=args.origin,
        )
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    host, port = args.swistrack
    settings = TrackerSettings(host=host, port=port, mapper=mapper, swarm=args.swarm, layout=args.layout, status_every=args.status_every)
    stop = stop_on_signals()
    with session(options_from_args(args)) as sess:
        tracker = Tracker(sess, settings)
        print(f"tracker: swistrack {host}:{port} -> swarm/{args.swarm}/<robot>/pose (Ctrl-C to stop)", flush=True)
        counters = tracker.run(stop)
    print("tracker counters: " + ", ".join(f"{k} {v}" for k, v in counters.items()))
    return 0
