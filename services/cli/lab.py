"""``swarm lab LAB.toml``: a real or mixed swarm (Khepera IIIs under SwisTrack, simulated robots) by one command."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .common import add_log_level, check_view, filter_kernel, nonneg_int, positive_float

NAME = "lab"
HELP = "run a real or mixed swarm from a lab file (tracker, gateways, simulator, sensing, agents); --fake for a dry run"
DESCRIPTION = (
    "Start, on an embedded Zenoh router (or --connect), the tracker (SwisTrack, or ROS 2 motion capture), one gateway "
    "per real robot (a Khepera III's, or swarm ros2 robot for a ROS 2 one), the simulator for the "
    "simulated ones (real time, sensing off), swarm sense and one agent per robot, all from LAB.toml; show the RMSE "
    "from the poses; stop everything cleanly at the lab's duration or on Ctrl-C. --fake first starts a fake lab "
    "(fake Khepera IIIs at the real robots' endpoints seen by a fake SwisTrack; fake ROS 2 bases with mocap bodies "
    "for the ROS 2 robots): a complete dry run on one machine. "
    "Each process logs into OUT/logs/. Exit status: 0 for a complete run; 1 when a process exited during the run or a "
    "robot was never seen; 2 when it cannot start; 130 when interrupted. Examples: deploy/labs/mixed-2real-2sim.toml, "
    "deploy/labs/ros2-mixed.toml (ROS 2 robots over rmw_zenoh and DDS, motion capture)."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("lab", metavar="LAB.toml", help="the lab file: robots (real: khepera endpoint, tracker id; sim: pose), tracker, sensing, noise")
    p.add_argument("--fake", action="store_true",
                   help="dry run: start a fake lab at the lab file's SwisTrack and Khepera endpoints first, and fake ROS 2 robots for its ros2 robots")  # fmt: skip
    p.add_argument("--duration", type=positive_float, help="seconds from when every robot is seen (default: the lab file's; none: until Ctrl-C)")
    p.add_argument("--record", metavar="OUT.mcap", help="record every key of the run into an MCAP file")
    p.add_argument("--out", default="out/lab", metavar="DIR", help="output folder: rmse.csv, plots, lab.toml, logs/ (default out/lab)")
    p.add_argument("--force", action="store_true", help="write into an output folder another run holds")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="where the embedded router listens, so outside tools can watch")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="join an existing router instead of starting one")
    p.add_argument("--start-timeout", type=positive_float, default=60.0, help="longest wait for every robot's first pose [s] (default 60)")
    p.add_argument("--view", nargs="?", const="127.0.0.1:8080", metavar="HOST:PORT",
                   help="serve the live viewer (swarm view) beside the lab and print its URL (default 127.0.0.1:8080)")  # fmt: skip
    p.add_argument("--restart", type=nonneg_int, default=0, metavar="N",
                   help="start a process that exits during the run again (after 1 s), up to N times each; a gateway's robot is sent "
                        "zero speeds first. Default 0: a process that exits ends the run. Restarts are faults: the run ends INCOMPLETE")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--process-log-level", default="info", choices=("debug", "info", "warning", "error"), help="of the lab's processes' log files (default info)")
    add_log_level(p, "warning")


def run(args: argparse.Namespace) -> int:
    import msgspec
    from tqdm import tqdm

    from services.config.lab import load_lab
    from services.config.runtime import EXIT_INCOMPLETE, EXIT_INTERRUPTED, EXIT_OK, setup_logging, stop_on_signals
    from services.launch.lab import LabSettings, check_settings, report, run_lab

    from .common import CLIError

    setup_logging(args.log_level)
    lab = load_lab(args.lab)
    if args.duration is not None:
        lab = msgspec.structs.replace(lab, duration=args.duration)
    settings = LabSettings(
        lab=lab,
        fake=args.fake,
        connect=tuple(args.connect),
        listen=tuple(args.listen),
        out=Path(args.out),
        record=Path(args.record) if args.record else None,
        log_level=args.process_log_level,
        force=args.force,
        start_timeout=args.start_timeout,
        view=args.view,
        restart=args.restart,
    )
    kernel = filter_kernel(lab.controller)  # before the output folder is claimed: a bad SWARM_KERNEL touches nothing
    try:
        check_settings(settings)
    except ValueError as exc:  # LabError and PathError included
        raise CLIError(str(exc)) from None
    check_view(args.view)
    from services.config.lab import SwisTrackSection

    real, ros2, sim = len(lab.real()), len(lab.ros2_robots()), len(lab.simulated())
    t = lab.tracker
    tracker = f"SwisTrack {t.swistrack}" if isinstance(t, SwisTrackSection) else f"ROS 2 motion capture over {t.transport}"
    print(
        f"swarm lab {lab.name}: {real} real" + (f" + {ros2} ROS 2" if ros2 else "") + f" + {sim} simulated robots ({lab.controller}{kernel}), "
        + (f"{lab.duration:g} s" if lab.duration else "until Ctrl-C")
        + f", swarm {lab.swarm}" + (", fake lab (dry run)" if args.fake else f", {tracker}")
        + (f", joining {args.connect[0]}" if args.connect else ", embedded router"),
        flush=True,
    )
    bar = tqdm(total=lab.duration, unit="s", desc="lab", disable=args.quiet, file=sys.stderr, bar_format="{l_bar}{bar}| {n:.0f}/{total_fmt} s {postfix}" if lab.duration else None)

    def progress(t: float, rmse: float | None, seen: int) -> None:
        bar.update(t - bar.n)
        bar.set_postfix_str(f"robots seen {seen}/{len(lab.robots)}" + ("" if rmse is None else f" RMSE={rmse:.3f}m"))

    stop = stop_on_signals()
    try:
        res = run_lab(settings, stop, progress)
    finally:
        bar.close()
    print(report(settings, res))
    if stop.is_set():
        return EXIT_INTERRUPTED
    return EXIT_OK if res.complete else EXIT_INCOMPLETE
