"""Benchmark: a small parameter sweep (a 2 x 2 grid of Fig. 6b by default) three ways, in one run.

1. ``swarm experiment``'s way: one experiment per cell, each on its own local process pool of N workers
   (what a shell loop over ``swarm experiment`` does, less the interpreter start-ups);
2. ``swarm sweep``: every cell's blocks as one batch of tasks on a Dask ``LocalCluster`` of N worker
   processes (start-up and shut-down timed apart);
3. the same batch on one local process pool (the other implementation of the executor interface).

Prints each one's wall time and checks that the three give the same files, byte for byte. On a
machine that other work shares, ``--repeat 3`` interleaves the three ways and shows the best of each.

    python bench/sweep.py [--runs 50] [--duration 60] [--workers 2] [--grid KEY=V1,V2 ...] [--repeat R]
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import msgspec
import numpy as np

from services.config.scenario import PROFILES
from services.offline.executor import DaskExecutor, ProcessPoolExecutor
from services.offline.experiment import run_experiment
from services.offline.results import write_rmse_csv, write_rows_csv
from services.offline.sweep import Sweep, cell_dir, prepare, run_cells, write_outputs

DEFAULT_GRID = ["agent.walk_sigma=0.05,0.2", "world.obs_rate=0.5,1.0"]


def per_cell_experiments(sweep: Sweep, n: int, out: Path) -> tuple[float, str]:
    """1. one experiment per cell, each on a fresh local pool of n processes (swarm experiment's way)."""
    t0 = time.perf_counter()
    for cell in sweep.cells:
        res = run_experiment(cell.scenario, jobs=n, keep_trajectory=False)
        d = cell_dir(out, sweep, cell)
        d.mkdir(parents=True)
        write_rmse_csv(d / "rmse.csv", res.times, {c: res.rmse[c] for c in res.controllers})
        write_rows_csv(d / "summary.csv", res.summary())
    return time.perf_counter() - t0, ""


def dask_sweep(sweep: Sweep, n: int, out: Path) -> tuple[float, str]:
    """2. the sweep's one batch on a Dask LocalCluster of n workers, start-up and shut-down included."""
    t0 = time.perf_counter()
    ex = DaskExecutor(n_workers=n).open()
    t_up = time.perf_counter() - t0
    try:
        run = run_cells(sweep, prepare(sweep, out, resume=False).todo, out, ex)
    finally:
        t1 = time.perf_counter()
        ex.close()
        t_down = time.perf_counter() - t1
    write_outputs(sweep, out)
    return t_up + run.wall_seconds + t_down, f"start {t_up:.1f} s, blocks {run.wall_seconds:.1f} s, close {t_down:.1f} s"


def pool_sweep(sweep: Sweep, n: int, out: Path) -> tuple[float, str]:
    """3. the same batch on one local pool of n processes (the executor interface's other implementation)."""
    t0 = time.perf_counter()
    with ProcessPoolExecutor(n) as pool:
        run = run_cells(sweep, prepare(sweep, out, resume=False).todo, out, pool)
    wall = time.perf_counter() - t0
    write_outputs(sweep, out)
    return wall, f"blocks {run.wall_seconds:.1f} s"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profile", default="fig6b")
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--grid", action="append", help=f"KEY=V1,V2 (default {' '.join(DEFAULT_GRID)})")
    ap.add_argument("--repeat", type=int, default=1, help="rounds, the three ways interleaved (order rotated); the best of each is shown")
    args = ap.parse_args()
    base = msgspec.structs.replace(PROFILES[args.profile], runs=args.runs, duration=args.duration)
    grid = [(k, v.split(",")) for k, _, v in (g.partition("=") for g in (args.grid or DEFAULT_GRID))]
    sweep = Sweep.build(base, grid)
    n = args.workers
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}, python {platform.python_version()}, numpy {np.__version__}")
    print(f"sweep {base.name}: {sweep.describe()}")
    simulated = len(sweep.cells) * base.runs * len(sweep.controllers) * base.duration
    ways = {
        f"swarm experiment per cell (a fresh pool of {n} each)": per_cell_experiments,
        f"swarm sweep on Dask LocalCluster({n})": dask_sweep,
        f"the same batch on one local pool of {n}": pool_sweep,
    }
    names = list(ways)
    walls: dict[str, list[float]] = {k: [] for k in names}
    notes: dict[str, str] = {}
    same = True
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeat):
            order = names[r % len(names):] + names[: r % len(names)]
            outs: dict[str, Path] = {}
            for name in order:
                out = Path(tmp) / f"{r}-{names.index(name)}"
                out.mkdir()
                wall, note = ways[name](sweep, n, out)
                walls[name].append(wall)
                if wall == min(walls[name]):
                    notes[name] = note
                outs[name] = out
            ref = outs[names[0]]
            same &= all(
                (cell_dir(outs[k], sweep, c) / f).read_bytes() == (cell_dir(ref, sweep, c) / f).read_bytes()
                for k in names[1:] for c in sweep.cells for f in ("rmse.csv", "summary.csv")
            )  # fmt: skip
    loop = min(walls[names[0]])
    print(f"{len(sweep.cells)} cells x {base.runs} runs x {len(sweep.controllers)} controllers x {base.duration:g} s, {n} workers"
          f"{f', best of {args.repeat} interleaved rounds' if args.repeat > 1 else ''}; load average now {os.getloadavg()[0]:.2f}:")  # fmt: skip
    for name in names:
        best = min(walls[name])
        every = f"  [all: {', '.join(f'{w:.1f}' for w in walls[name])}]" if args.repeat > 1 else ""
        extra = f"  ({notes[name]})" if notes.get(name) else ""
        print(f"  {name:52s} {best:6.1f} s wall  {simulated / best:6.0f}x real time  {loop / best:4.2f}x{extra}{every}")
    print(f"identical numbers (every cell's rmse.csv and summary.csv, three ways): {'yes' if same else 'NO'}")
    if not same:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
