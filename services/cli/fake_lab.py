"""``swarm fake-lab``: fake Khepera IIIs and a fake SwisTrack that sees them, in one process (tests, dry runs)."""

from __future__ import annotations

import argparse

from .common import (
    CLIError,
    add_log_level,
    add_settings_argument,
    help_default,
    id_map,
    nonneg_float,
    nonneg_int,
    positive_float,
    robot_pose,
    settings_from_args,
    unique_robots,
)

NAME = "fake-lab"
HELP = "a lab on one machine: fake Khepera III endpoints and a fake SwisTrack streaming their true poses"
DESCRIPTION = (
    "One fake Khepera III TCP endpoint per robot (answers D E R I N B, moves with its wheel speeds, counts encoder "
    "ticks) at --khepera-port-base + its index, and one SwisTrack server on --swistrack-port that streams the robots' "
    "true poses at --rate Hz with camera noise, in the chosen $PARTICLE layout and units; robots with a tracker id "
    "(--ids) carry it, the others are -1 blobs. Image frame: x * --pixels-per-meter, y * -(--pixels-per-meter), heading "
    "unchanged, so swarm tracker's defaults map it back. Prints each endpoint; runs until Ctrl-C."
)


def _robots(text: str) -> list[str]:
    from .common import robot_name

    return [robot_name(r.strip()) for r in text.split(",") if r.strip()]


def _hide(text: str) -> tuple[str, tuple[float, float]]:
    from .common import xy

    robot, sep, window = text.partition("=")
    if not sep or not robot:
        raise argparse.ArgumentTypeError(f"expected ROBOT=FROM,SECONDS, got {text!r}")
    start, seconds = xy(window)
    if not (start >= 0 and seconds > 0):
        raise argparse.ArgumentTypeError(f"expected FROM >= 0 and SECONDS > 0 [s], got {text!r}")
    return robot, (start, seconds)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.real.fakes.lab import FakeLabSettings as F
    from services.real.protocols.swistrack import LAYOUTS

    p.add_argument("--robots", type=_robots, metavar="R0,R1,...", help="the fake robots' names (required unless --settings gives them)")
    p.add_argument("--host", help=f"address every endpoint listens on {help_default(F, 'host')}")
    p.add_argument("--swistrack-port", type=nonneg_int, help=f"the SwisTrack server's port; 0 picks a free one {help_default(F, 'swistrack_port')}")
    p.add_argument("--khepera-port-base", type=nonneg_int, default=4000,
                   help="robot i's Khepera endpoint listens on this + i; 0 picks free ports (default 4000)")  # fmt: skip
    p.add_argument("--pose", type=robot_pose, action="append", default=[], metavar="ROBOT=X,Y,THETA",
                   help="a robot's true starting pose [m, m, rad] (once per robot; others: random in --arena from --seed)")  # fmt: skip
    p.add_argument("--ids", type=id_map, metavar="ID=ROBOT,...", help="tracker ids the camera reports (others: -1 blobs)")
    p.add_argument("--layout", choices=LAYOUTS, help="$PARTICLE field layout (default 2011)")
    p.add_argument("--units", choices=("m", "mm"), help="units of the world coordinates (default m)")
    p.add_argument("--pixels-per-meter", type=positive_float, help=f"image scale {help_default(F, 'pixels_per_meter')}")
    p.add_argument("--camera-noise", type=nonneg_float, help=f"standard deviation of each tracked coordinate [m] {help_default(F, 'camera_noise')}")
    p.add_argument("--heading-noise", type=nonneg_float, help=f"standard deviation of the tracked heading [rad] {help_default(F, 'heading_noise')}")
    p.add_argument("--rate", type=positive_float, help=f"tracking steps per second {help_default(F, 'rate')}, as SwisTrack")
    p.add_argument("--arena", type=positive_float, help=f"side of the square of random starting poses [m] {help_default(F, 'arena')}")
    p.add_argument("--seed", type=nonneg_int, help=f"seed of the starting poses and the camera noise {help_default(F, 'seed')}")
    p.add_argument("--hide", type=_hide, action="append", default=[], metavar="ROBOT=FROM,SECONDS",
                   help="the camera loses ROBOT from FROM s after its first client connected, for SECONDS (repeatable)")  # fmt: skip
    add_settings_argument(p, "the fake lab")
    add_log_level(p, "info")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from services.config.runtime import setup_logging, stop_on_signals
    from services.real.fakes.lab import FakeLab, FakeLabSettings

    setup_logging(args.log_level)
    fixed: dict[str, object] = {}
    if args.robots is not None:
        base = args.khepera_port_base
        if base and base + len(args.robots) - 1 > 65535:
            raise CLIError(f"--khepera-port-base {base}: {len(args.robots)} robots need ports up to {base + len(args.robots) - 1}")
        fixed["khepera_ports"] = {r: base + i if base else 0 for i, r in enumerate(args.robots)}
    if args.ids is not None:
        fixed["ids"] = {robot: i for i, robot in args.ids.items()}
    if args.pose:
        fixed["poses"] = unique_robots(args.pose, "--pose")
    if args.hide:
        fixed["hide"] = unique_robots(args.hide, "--hide")
    names = ["robots", "host", "swistrack_port", "layout", "units", "pixels_per_meter", "camera_noise", "heading_noise", "rate", "arena", "seed"]
    settings = settings_from_args(FakeLabSettings, args, names, **fixed)
    stop = stop_on_signals()
    try:
        with FakeLab(settings, np.random.default_rng(settings.seed)) as lab:
            for part, where in lab.endpoints().items():
                label = "swistrack" if part == "swistrack" else f"khepera {part}"
                print(f"fake-lab: {label} on {where}", flush=True)
            lab.serve(stop)
    except OSError as exc:
        raise CLIError(f"fake lab on {settings.host}: {exc.strerror or exc}") from None
    return 0
