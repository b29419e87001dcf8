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

from services.config.scenario import PROFILES, Scenario
from services.offline.experiment import run_experiment, run_single


def one_agent_at_a_time(scn: Scenario, controller: str, runs: int) -> float:
    """Seconds for ``runs`` runs with one AgentCore of batch 1 per robot (no vectorisation across agents)."""
    t0 = time.perf_counter()
    for r in range(runs):
        run_single(scn, controller, block=10_000 + r)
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
