"""``swarm sense``: virtual range-and-bearing sensing from the robots' poses (real, simulated or mixed)."""

from __future__ import annotations

import argparse

from .common import (
    add_log_level,
    add_scenario_arguments,
    add_settings_argument,
    add_swarm_argument,
    help_default,
    nonneg_float,
    positive_float,
    resolve_scenario,
    settings_from_args,
)

NAME = "sense"
HELP = "virtual range-and-bearing sensing: every robot's pose in, each robot's obs out (the scenario's noise)"
DESCRIPTION = (
    "Subscribe to every robot's pose (simulator or tracker) and publish each robot's range-and-bearing readings "
    "on swarm/<swarm>/<robot>/obs with the scenario's noise model, observation rate, maximum range, drop probability "
    "and graph, through the same core functions the simulator uses. A pair is not observed while either pose is "
    "older than --max-pose-age. Counters every 10 s and at exit."
)


def _robots(text: str) -> list[str]:
    from schemas.keys import check_name

    try:
        return [check_name(r.strip(), "robot") for r in text.split(",") if r.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.config.zenoh_config import add_zenoh_arguments
    from services.sim.sensing import SenseOptions

    add_scenario_arguments(p)
    p.add_argument("--robots", type=_robots, help="the robots, comma-separated (default: the scenario's r0..rN-1, on its graph; others: complete)")
    p.add_argument("--max-pose-age", type=positive_float, help=f"no reading from a pose older than this [s] {help_default(SenseOptions, 'max_pose_age')}")
    p.add_argument("--status-every", type=positive_float, help=f"log the counters every S seconds {help_default(SenseOptions, 'status_every')}")
    add_settings_argument(p, "swarm sense")
    p.add_argument("--drop-prob", type=nonneg_float, help="probability that a due reading is lost (default: the scenario's)")
    p.add_argument("--seed", type=int, help="seed of the sensing stream (default: the scenario's)")
    add_swarm_argument(p)
    add_log_level(p, "info")
    add_zenoh_arguments(p)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from services.config.runtime import session, setup_logging, stop_on_signals
    from services.config.zenoh_config import options_from_args
    from services.sim.sensing import SenseOptions, SensingService, SensingSettings

    from .common import CLIError

    setup_logging(args.log_level)
    scn = resolve_scenario(args)
    names = scn.robot_names()
    robots = args.robots or names
    if robots == names:
        adj = scn.world_config().adjacency
        assert adj is not None
        neighbors = {r: [names[j] for j in np.flatnonzero(adj[i])] for i, r in enumerate(names)}
    else:
        neighbors = {r: [o for o in robots if o != r] for r in robots}
    if args.drop_prob is not None and not args.drop_prob < 1:
        raise CLIError("--drop-prob must be below 1")
    w = scn.world
    settings = SensingSettings(
        robots=robots,
        neighbors=neighbors,
        noise=scn.noise_model(),
        obs_rate=w.obs_rate,
        max_range=float("inf") if w.max_range is None else w.max_range,
        drop_prob=w.drop_prob if args.drop_prob is None else args.drop_prob,
        options=settings_from_args(SenseOptions, args, ["max_pose_age", "status_every"]),
        swarm=args.swarm,
        seed=scn.seed if args.seed is None else args.seed,
    )
    stop = stop_on_signals()
    with session(options_from_args(args)) as sess:
        print(f"sense: {len(robots)} robots on swarm {args.swarm}, {w.obs_rate:g} Hz per pair (Ctrl-C to stop)", flush=True)
        counters = SensingService(sess, settings).run(stop)
    print("sense counters: " + ", ".join(f"{k} {v}" for k, v in counters.items()))
    return 0
