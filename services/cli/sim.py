"""``swarm sim``: the main job. An embedded router, the simulator and one agent process per robot."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .common import CLIError, add_log_level, add_swarm_argument, check_view, filter_kernel, noise_text, nonneg_float, one_controller, positive_float, positive_int, revalidated

NAME = "sim"
HELP = "the main job: embedded router + simulator + one agent process per robot (or per K robots), with progress and a summary"
DESCRIPTION = (
    "Start an embedded Zenoh router (or join one with --connect), the simulator and N agent processes; "
    "show sim time and RMSE while running; end with a summary, rmse.csv, rmse.png and trajectories.png in --out. "
    "Exit status: 0 for a complete run; 1 when it is not (an agent dropped, twists missing, no agent left); "
    "2 when it cannot start; 130 when interrupted."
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
    p.add_argument("--out", default="out/sim", metavar="DIR", help="output folder (default out/sim; locked while the run writes it)")
    p.add_argument("--force", action="store_true", help="write into an output folder another run holds")
    add_swarm_argument(p, default=None, help="swarm name in the keys (default: a fresh name with the embedded router, demo with --connect)")
    p.add_argument("--wait-agents", type=nonneg_float, help="wait this long for agents to be up, or to come back [s] (default 60)")
    p.add_argument("--agents-per-process", type=positive_int, default=1, metavar="K",
                   help="host K robots' agents in each agent process (their filter steps batched); default 1: one process per robot, as on robots")  # fmt: skip
    p.add_argument("--record", metavar="OUT.mcap", help="record every key of the run into an MCAP file")
    p.add_argument("--view", nargs="?", const="127.0.0.1:8080", metavar="HOST:PORT",
                   help="serve the live viewer (swarm view) beside the run and print its URL (default 127.0.0.1:8080)")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_log_level(p, "warning")


def run(args: argparse.Namespace) -> int:
    import msgspec
    from tqdm import tqdm

    from agents.core.world import pairwise_rmse
    from services.config.runtime import EXIT_INCOMPLETE, EXIT_INTERRUPTED, EXIT_OK, setup_logging, stop_on_signals
    from services.config.scenario import PROFILES, load_scenario
    from services.launch.sim import LaunchSettings, check_settings, fresh_swarm_name, launch, report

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
        swarm=args.swarm or ("demo" if args.connect else fresh_swarm_name()),
        force=args.force,
        agents_per_process=args.agents_per_process,
        view=args.view,
    )
    if args.wait_agents is not None:
        settings.wait_agents = args.wait_agents
    kernel = filter_kernel(settings.controller)  # before the output folder is claimed: a bad SWARM_KERNEL touches nothing
    try:
        check_settings(settings)
    except ValueError as exc:  # PathError included
        raise CLIError(str(exc)) from None
    check_view(args.view)
    k = settings.agents_per_process
    procs = -(-scn.world.robots // k)
    who = f"{scn.world.robots} agent processes" if k == 1 else f"{scn.world.robots} robots in {procs} agent process{'es' if procs > 1 else ''} (up to {k} each)"
    print(
        f"swarm sim: {who} ({settings.controller}{kernel}), {settings.clock}, {scn.duration:g} s, "
        f"noise {noise_text(scn)}, seed {scn.seed}, swarm {settings.swarm}"
        + (f", joining {args.connect[0]}" if args.connect else ", embedded router"),
        flush=True,
    )
    steps = scn.steps
    bar = tqdm(total=steps, unit="step", desc="sim", disable=args.quiet, file=sys.stderr)

    def progress(k: int, t: float, pose) -> None:
        bar.update(k - bar.n)
        if k % 16 == 0 or k == steps:
            bar.set_postfix_str(f"t={t:5.1f}s RMSE={float(pairwise_rmse(pose)):.3f}m")

    stop = stop_on_signals()
    try:
        res = launch(settings, stop, progress, finish=lambda r: report(settings, r))
    finally:
        bar.close()
    print(res.report)
    if stop.is_set():
        return EXIT_INTERRUPTED
    return EXIT_OK if res.complete else EXIT_INCOMPLETE
