"""``swarm sim``: the main job. An embedded router, the simulator and one agent process per robot."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .common import add_log_level, noise_text, one_controller, positive_float, positive_int, revalidated

NAME = "sim"
HELP = "the main job: embedded router + simulator + one agent process per robot, with progress and a summary"
DESCRIPTION = (
    "Start an embedded Zenoh router (or join one with --connect), the simulator and N agent processes; "
    "show sim time and RMSE while running; end with a summary, rmse.csv, rmse.png and trajectories.png in --out."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robots", type=positive_int, help="number of robots (default 4)")
    p.add_argument("--controller", type=one_controller, help="estimator of every agent (default bayesian)")
    p.add_argument("--duration", type=positive_float, help="simulated seconds (default 60)")
    p.add_argument("--seed", type=int, help="seed (default 0)")
    p.add_argument("--realtime", action="store_true", help="real-time clocks instead of lockstep")
    p.add_argument("--scenario", metavar="FILE.toml", help="scenario file (default: the Fig. 6b profile)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="where the embedded router listens, so outside tools can watch")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="join an existing router instead of starting one")
    p.add_argument("--out", default="out/sim", metavar="DIR", help="output folder (default out/sim)")
    p.add_argument("--record", metavar="OUT.mcap", help="record every key of the run into an MCAP file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_log_level(p, "warning")


def run(args: argparse.Namespace) -> int:
    import msgspec
    from tqdm import tqdm

    from agents.core.world import pairwise_rmse
    from services.config.runtime import setup_logging, stop_on_signals
    from services.config.scenario import PROFILES, load_scenario
    from services.sim.launcher import LaunchSettings, launch, report

    setup_logging(args.log_level)
    scn = load_scenario(args.scenario) if args.scenario else PROFILES["fig6b"]
    changes: dict[str, object] = {"runs": 1}
    if args.duration is not None:
        changes["duration"] = args.duration
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.robots is not None:
        changes["world"] = msgspec.structs.replace(scn.world, robots=args.robots)
    scn = revalidated(scn, changes)
    settings = LaunchSettings(
        scenario=scn,
        controller=args.controller or "bayesian",
        clock="realtime" if args.realtime else "lockstep",
        connect=tuple(args.connect),
        listen=tuple(args.listen),
        out=Path(args.out),
        log_level=args.log_level,
        record=Path(args.record) if args.record else None,
    )
    print(
        f"swarm sim: {scn.world.robots} agent processes ({settings.controller}), {settings.clock}, {scn.duration:g} s, "
        f"noise {noise_text(scn)}, seed {scn.seed}" + (f", joining {args.connect[0]}" if args.connect else ", embedded router"),
        flush=True,
    )
    steps = scn.steps
    bar = tqdm(total=steps, unit="step", desc="sim", disable=args.quiet, file=sys.stderr)

    def progress(k: int, t: float, pose) -> None:
        bar.update(k - bar.n)
        if k % 16 == 0 or k == steps:
            bar.set_postfix_str(f"t={t:5.1f}s RMSE={float(pairwise_rmse(pose)):.3f}m")

    stop = stop_on_signals()
    res = launch(settings, stop, progress)
    bar.close()
    print(report(settings, res))
    return 130 if stop.is_set() else 0
