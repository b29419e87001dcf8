"""``swarm simulator``: the simulator service alone, behind the robots' keys."""

from __future__ import annotations

import argparse

from .common import (
    CLIError,
    add_log_level,
    add_scenario_arguments,
    add_swarm_argument,
    nonneg_float,
    one_controller,
    positive_float,
    positive_int,
    resolve_scenario,
    share,
)

NAME = "simulator"
HELP = "run the simulator service: poses, readings and odometry out, twists in"
DESCRIPTION = (
    "Simulate a scenario's robots behind their keys. Lockstep (default): tick, wait for every live "
    "agent's twist, integrate; never steps a world with no live agent. --realtime: paced by the wall clock, deadman "
    "stop on stale commands. Refuses to start while another simulator runs the swarm. Exit status: 0 for a complete "
    "run, 1 when it is not (an agent dropped, twists missing, no agent left), 2 when it cannot start, 130 when interrupted."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.config.zenoh_config import add_zenoh_arguments
    from services.sim.simulator import SimulatorSettings as S

    add_scenario_arguments(p)
    p.add_argument("--seed", type=int)
    p.add_argument("--duration", type=positive_float, help="simulated seconds (default: the scenario's)")
    p.add_argument("--controller", type=one_controller, help="selects the sensing-noise stream of the seed (default: the scenario's first)")
    add_swarm_argument(p)
    p.add_argument("--realtime", action="store_true", help="real-time clock instead of lockstep")
    p.add_argument("--sensing", choices=("on", "off"), default="on",
                   help="off (with --realtime): publish poses and odometry only; swarm sense makes every reading (mixed swarms)")  # fmt: skip
    p.add_argument("--speed", type=positive_float, default=S.speed, help=f"real-time factor (default {S.speed:g})")
    p.add_argument("--max-deadman-share", type=share, default=S.max_deadman_share,
                   help=f"real time: a run whose robots stood in deadman for more than this share of their steps is incomplete "
                   f"(an outage, a cut network, agents too slow) (default {S.max_deadman_share:g})")  # fmt: skip
    p.add_argument("--cmd-timeout", type=positive_float, default=S.cmd_timeout, help=f"deadman: stop a robot whose command is older [s] (default {S.cmd_timeout:g})")
    p.add_argument("--max-missed-ticks", type=positive_int, default=S.max_missed_ticks,
                   help=f"lockstep: drop an agent whose token is alive but that answered none of this many ticks in a row "
                   f"(its robot stops; the run is incomplete) (default {S.max_missed_ticks})")  # fmt: skip
    p.add_argument("--tick-timeout", type=positive_float, default=S.tick_timeout, help=f"lockstep: longest wait for the agents' twists [s] (default {S.tick_timeout:g})")
    p.add_argument("--wait-agents", type=nonneg_float, default=S.wait_agents,
                   help=f"wait this long for all agents to be up before starting, and for one to come back when none is left [s] (default {S.wait_agents:g})")  # fmt: skip
    add_log_level(p, "info")
    add_zenoh_arguments(p)


def run(args: argparse.Namespace) -> int:
    from services.config.runtime import EXIT_INCOMPLETE, EXIT_INTERRUPTED, EXIT_OK, session, setup_logging, stop_on_signals
    from services.config.zenoh_config import options_from_args
    from services.sim.simulator import Simulator, SimulatorSettings

    setup_logging(args.log_level)
    scn = resolve_scenario(args)
    if args.sensing == "off" and not args.realtime:
        raise CLIError("--sensing off needs --realtime: in lockstep every tick carries its robot's readings")
    settings = SimulatorSettings(
        sensing=args.sensing == "on",
        scenario=scn,
        controller=scn.controllers[0],
        swarm=args.swarm,
        clock="realtime" if args.realtime else "lockstep",
        cmd_timeout=args.cmd_timeout,
        max_deadman_share=args.max_deadman_share,
        tick_timeout=args.tick_timeout,
        max_missed_ticks=args.max_missed_ticks,
        wait_agents=args.wait_agents,
        speed=args.speed,
    )
    stop = stop_on_signals()
    with session(options_from_args(args)) as sess, Simulator(sess, settings) as sim:
        res = sim.run(stop)
    print(f"simulated {res.times[-1]:.2f} s in {res.wall_seconds:.1f} s; final RMSE {res.rmse[-1]:.3f} m; {res.stats}")
    faults = res.faults()
    print("run complete" if not faults else "run INCOMPLETE: " + "; ".join(faults), flush=True)
    if stop.is_set():
        return EXIT_INTERRUPTED
    return EXIT_OK if res.complete else EXIT_INCOMPLETE
