"""``swarm agent``: one robot's agent (Bayes filter + control law) on its own Zenoh keys; with several
robots (``--robot r0 --robot r1`` or ``--robots r0,r1``), an agent host running their agents in one process."""

from __future__ import annotations

import argparse

from agents.core.agent_step import CONTROLLERS

from .common import CLIError, add_log_level, add_swarm_argument, filter_kernel, help_default, nonneg_int, one_controller, positive_float, robot_name

NAME = "agent"
HELP = "run one robot's agent (or several robots' agents in one process): Bayes filter + control law on each robot's own Zenoh keys"
DESCRIPTION = (
    "Subscribe to swarm/<swarm>/<robot>/obs, odom and the clock; publish cmd_vel and belief; "
    "declare swarm/<swarm>/<robot>/alive/agent. Refuses to start (exit 2) while that token is already alive. "
    "With several robots (--robot repeated, or --robots R0,R1,...) one process hosts their agents: each robot keeps "
    "its keys, token, random stream and counters, and their filter steps run as one batched call; it refuses to start "
    "while any of them has an agent. "
    "SIGINT, SIGTERM, SIGHUP and SIGQUIT publish a zero twist and exit 0; a lockstep agent whose simulator is gone for --orphan-timeout "
    "exits 1, and so does an agent whose launcher died."
)


def robot_names(text: str) -> list[str]:
    """An argparse type: a comma-separated list of robot names (each as ``robot_name``)."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"expected robot names separated by commas, got {text!r}")
    return [robot_name(n) for n in names]


def add_arguments(p: argparse.ArgumentParser) -> None:
    from agents.settings import CLOCKS, AgentSettings as A
    from services.config.settings import default
    from services.config.zenoh_config import add_zenoh_arguments

    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--robot", type=robot_name, action="append", help="this robot's bus name (letters, digits, _ and -), e.g. r0; "
                     "repeat it to host several robots' agents in this process")  # fmt: skip
    who.add_argument("--robots", type=robot_names, metavar="R0,R1,...", help="host these robots' agents in this process")
    add_swarm_argument(p)
    p.add_argument("--controller", type=one_controller,
                   help=f"estimator: a built-in name ({', '.join(CONTROLLERS)}) or an installed plugin's (see swarm controllers) "
                   "(default: the scenario's first, or bayesian)")  # fmt: skip
    p.add_argument("--scenario", metavar="FILE.toml", help="noise model, agent parameters and, for robots r0..rN-1, the graph")
    p.add_argument("--clock", choices=CLOCKS, default=default(A, "clock"),
                   help=f"realtime: a control step every --period of wall time; lockstep: answer the simulator's ticks {help_default(A, 'clock')}")  # fmt: skip
    p.add_argument("--period", type=positive_float, default=default(A, "period"), help=f"real-time control period [s] {help_default(A, 'period')}")
    p.add_argument("--belief-every", type=nonneg_int, default=default(A, "belief_every"),
                   help=f"publish the belief every N steps, 0 = never {help_default(A, 'belief_every')}")  # fmt: skip
    p.add_argument("--sigma-range", type=positive_float, help="range noise of the board [m] (overrides the scenario)")
    p.add_argument("--sigma-bearing", type=positive_float, help="bearing noise of the board [rad] (overrides the scenario)")
    p.add_argument("--seed", type=int, help="seed of the agent's random stream (default: the scenario's)")
    p.add_argument("--status-every", type=positive_float, default=default(A, "status_every"),
                   help=f"log a status line with counters every S seconds {help_default(A, 'status_every')}")  # fmt: skip
    p.add_argument("--orphan-timeout", type=positive_float, default=default(A, "orphan_timeout"),
                   help=f"lockstep: exit (status 1) once the simulator's liveliness token has been gone this long [s] {help_default(A, 'orphan_timeout')}")  # fmt: skip
    add_log_level(p, "info")
    add_zenoh_arguments(p)


def run(args: argparse.Namespace) -> int:
    from agents.runtime import AgentRuntime
    from agents.settings import AgentSettings
    from services.config.runtime import session, setup_logging, stop_on_signals
    from services.config.scenario import Scenario, load_scenario
    from services.config.zenoh_config import options_from_args

    robots = args.robots or args.robot
    twice = sorted({r for r in robots if robots.count(r) > 1})
    if twice:
        raise CLIError(f"robot {twice[0]} is given twice: one process hosts a robot's agent once")
    setup_logging(args.log_level)
    scn = load_scenario(args.scenario) if args.scenario else Scenario()
    if args.sigma_range is not None or args.sigma_bearing is not None:
        scn = scn.with_diagonal_noise(args.sigma_range, args.sigma_bearing)
    settings = [
        AgentSettings.from_scenario(
            scn,
            robot,
            controller=args.controller or (scn.controllers[0] if args.scenario else "bayesian"),
            seed=args.seed,
            graph=bool(args.scenario),  # without a scenario, neighbours are added as they are first seen
            swarm=args.swarm,
            clock=args.clock,
            period=args.period,
            belief_every=args.belief_every,
            status_every=args.status_every,
            orphan_timeout=args.orphan_timeout,
        )
        for robot in robots
    ]
    filter_kernel([s.agent.controller for s in settings])  # a bad SWARM_KERNEL is a clear error before the session opens
    stop = stop_on_signals()
    with session(options_from_args(args)) as sess:
        return AgentRuntime(sess, settings).run(stop)
