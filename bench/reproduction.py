"""Benchmark: the full Fig. 6b + 6c reproduction (1000 runs x 3 controllers x 2 profiles x 60 s).

Prints, for each profile, the wall time of the vectorised engine on this machine and the particle
updates per second, beside a baseline measured in the same run: the same core stepped one agent
at a time (batch 1 per robot, as four separate robot processes would), timed on a few runs and
scaled to the same number of runs. Real time for the whole reproduction is 100 hours.

    python bench/reproduction.py [--runs 1000] [--baseline-runs 2] [--jobs N]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import msgspec
import numpy as np

from agents.core.agent_step import AgentCore
from agents.core.belief import Observations
from agents.core.world import World
from services.experiment import block_generators, run_experiment
from services.scenario import PROFILES, Scenario


def one_agent_at_a_time(scn: Scenario, controller: str, runs: int) -> float:
    """Seconds for ``runs`` runs with one AgentCore of batch 1 per robot (no vectorisation across agents)."""
    t0 = time.perf_counter()
    for r in range(runs):
        rng_init, rng_world, rng_agent = block_generators(scn.seed, 10_000 + r, controller)
        world = World(scn.world_config(), 1, rng_init)
        n = scn.world.robots
        agents = [AgentCore(scn.agent_config(controller), world.slot_valid[i : i + 1]) for i in range(n)]
        for _ in range(scn.steps):
            obs = world.sense(rng_world)
            odom = world.odometry()
            u, w = np.zeros(n), np.zeros(n)
            for i, core in enumerate(agents):
                mine = obs.agent == i
                out = core.step(world.t, odom[i : i + 1], Observations(np.zeros(mine.sum(), np.intp), obs.slot[mine], obs.z[mine]), rng_agent)
                u[i], w[i] = out.u[0], out.omega[0]
            world.step(u, w)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--baseline-runs", type=int, default=2)
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}, numpy {np.__version__}")
    total_wall = 0.0
    total_base = 0.0
    for name in ("fig6b", "fig6c"):
        scn = msgspec.structs.replace(PROFILES[name], runs=args.runs)
        res = run_experiment(scn, jobs=args.jobs)
        total_wall += res.wall_seconds
        ups = res.particle_updates() / res.wall_seconds
        base = sum(one_agent_at_a_time(scn, c, args.baseline_runs) for c in scn.controllers) * args.runs / args.baseline_runs
        total_base += base
        sim = scn.runs * len(scn.controllers) * scn.duration
        print(
            f"{name}: {scn.runs} runs x {len(scn.controllers)} controllers: wall {res.wall_seconds:.1f} s on {res.jobs} workers "
            f"({sim / res.wall_seconds:.0f}x real time), {ups / 1e6:.1f} M particle updates/s; "
            f"baseline one agent at a time, 1 core: {base:.0f} s (scaled from {args.baseline_runs} runs per controller)"
        )
        cpu = ", ".join(f"{c} {s:.1f} s" for c, s in res.cpu_seconds.items())
        print(f"  cpu time per controller: {cpu}")
    print(
        f"total: {total_wall:.1f} s wall ({total_wall / 60:.2f} min; target under 5 min); baseline {total_base / 60:.1f} min "
        f"({total_base / total_wall:.1f}x slower); real time 100 h"
    )


if __name__ == "__main__":
    main()
