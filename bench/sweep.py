"""Benchmark: a small parameter sweep (a 2 x 2 grid of Fig. 6b by default) three ways, in one run.

1. ``swarm experiment``'s way: one experiment per cell, each on its own local process pool of N workers
   (what a shell loop over ``swarm experiment`` does, less the interpreter start-ups);
2. ``swarm sweep``: every cell's blocks as one batch of tasks on a Dask ``LocalCluster`` of N worker
   processes (start-up and shut-down timed apart);
3. the same batch on one local process pool (the other implementation of the executor interface).

Prints each one's wall time and checks that the three give the same files, byte for byte. On a
machine that other work shares, ``--repeat 3`` interleaves the three ways and shows the best of each.

``--walk-table``: the README's walk_sigma table (issue 11), through the command line as a user runs it. For
each profile (fig6b, fig6c) one ``swarm sweep PROFILE --grid agent.walk_sigma=0.05,0.1,0.2,0.3 --controller
bayesian --runs 1000 --workers 2`` (a Dask LocalCluster of 2 workers, its start-up included) beside today's
way, one ``swarm experiment PROFILE --controller bayesian --runs 1000 --walk-sigma W --jobs 2`` per value;
both timed, whole processes (interpreter start-up and plots included). Checks every cell's rmse.csv and
summary.csv equal that experiment's byte for byte, and prints the wall times, their ratio, the machine
and the README's table regenerated from the sweeps' summary.csv (``--out DIR`` keeps the folders).

    python bench/sweep.py [--runs 50] [--duration 60] [--workers 2] [--grid KEY=V1,V2 ...] [--repeat R]
    python bench/sweep.py --walk-table [--runs 1000] [--workers 2] [--out DIR]
    python bench/sweep.py --table DIR      # the table again, from an earlier --walk-table --out DIR
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import subprocess
import sys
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
from procs import cpu_model  # noqa: E402  (bench/procs.py; bench/ is this script's first path)

DEFAULT_GRID = ["agent.walk_sigma=0.05,0.2", "world.obs_rate=0.5,1.0"]
DEFAULT_RUNS = 50  # per cell and controller, the small grid
WALK_PROFILES = ("fig6b", "fig6c")
WALK_SIGMAS = ("0.05", "0.1", "0.2", "0.3")  # [m/sqrt(s)], the README's table; 0.1 is the default
WALK_DEFAULT = "0.1"
WALK_RUNS = 1000
WALK_TIMES = (10.0, 30.0, 60.0)  # [s]: the table's columns, mean RMSE at these times
WALK_KEY = "agent.walk_sigma"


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


# --- --walk-table: the README's walk_sigma table, swarm sweep beside a loop of swarm experiment ---------


def swarm_command() -> list[str]:
    """The ``swarm`` command of this interpreter's environment (its console script, else the module)."""
    script = Path(sys.executable).with_name("swarm")
    return [str(script)] if script.is_file() else [sys.executable, "-c", "from services.cli import main; main()"]


def timed(cmd: list[str]) -> float:
    """Run ``cmd`` to completion (SystemExit with its output if it fails); its wall time [s]."""
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stdout[-2000:]}{done.stderr[-4000:]}")
    return wall


def versions() -> str:
    """python, numpy, dask and distributed versions."""
    import dask
    import distributed

    return f"python {platform.python_version()}, numpy {np.__version__}, dask {dask.__version__}, distributed {distributed.__version__}"




def read_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def walk_table(sweeps: dict[str, Path], sigmas: tuple[str, ...]) -> str:
    """The README's table: per walk_sigma [m/sqrt(s)] and profile, mean RMSE [m] at 10 s / 30 s / 60 s, 3 decimals,
    of each sweep folder's summary.csv (Bayesian rows).

    summary.csv writes 4 decimals, and rounding those again can go the wrong way (0.205542 is written 0.2055,
    which then rounds to 0.205): the digits come from sweep.csv's mean curve (6 decimals) at the step summary.csv
    reads (``round(t / dt)``), checked against summary.csv's value."""
    names = {"fig6b": "Fig. 6b", "fig6c": "Fig. 6c"}
    table: dict[str, dict[str, str]] = {p: {} for p in sweeps}
    for prof, d in sweeps.items():
        dt = PROFILES[prof].world.dt
        summary = {r[WALK_KEY]: r for r in read_rows(d / "summary.csv") if r["controller"] == "bayesian"}
        curves: dict[str, list[float]] = {}
        for r in read_rows(d / "sweep.csv"):  # tidy, each cell's curve in step order
            if r["controller"] == "bayesian":
                curves.setdefault(r[WALK_KEY], []).append(float(r["mean"]))
        for w in sigmas:
            vals = []
            for t in WALK_TIMES:
                v = curves[w][int(round(t / dt))]
                written = float(summary[w][f"rmse_{t:g}s"])
                if abs(v - written) > 0.5e-4 + 1e-9:
                    raise SystemExit(f"{d}: walk_sigma {w} at {t:g} s: sweep.csv {v} but summary.csv {written}")
                vals.append(f"{v:.3f}")
            table[prof][w] = " / ".join(vals)
    lines = ["| walk_sigma [m/√s] | " + " | ".join(names.get(p, p) for p in sweeps) + " |", "|---" * (1 + len(sweeps)) + "|"]
    for w in sigmas:
        label = f"{w} (default)" if w == WALK_DEFAULT else w
        lines.append(f"| {label} | " + " | ".join(table[p][w] for p in sweeps) + " |")
    return "\n".join(lines)


def same_as_experiment(sweep_out: Path, exp_outs: dict[str, Path]) -> list[str]:
    """Every cell's rmse.csv and summary.csv against the matching experiment's, byte for byte (cells are
    numbered in grid order); the files that differ, or that are missing."""
    cells = sorted(d for d in (sweep_out / "cells").iterdir() if not d.name.startswith("."))
    bad: list[str] = []
    if len(cells) != len(exp_outs):
        return [f"{sweep_out}: {len(cells)} cells, {len(exp_outs)} experiments"]
    for d, (w, e) in zip(cells, exp_outs.items()):
        for f in ("rmse.csv", "summary.csv"):
            if not (d / f).is_file() or not (e / f).is_file() or (d / f).read_bytes() != (e / f).read_bytes():
                bad.append(f"{d / f} (walk_sigma {w}) vs {e / f}")
    return bad


def walk_table_bench(runs: int, workers: int, duration: float, out: Path) -> None:
    """For each profile: the sweep, then the experiment loop (whole ``swarm`` processes, timed); then the check,
    the timings and the table. The folders stay in ``out``: sweep-PROFILE/, experiment-PROFILE-wW/."""
    swarm = swarm_command()
    common = ["--controller", "bayesian", "--runs", str(runs), "--duration", f"{duration:g}", "--quiet"]
    print(f"machine: {cpu_model()}, {platform.machine()}, {os.cpu_count()} cores "
          f"({len(os.sched_getaffinity(0))} usable), load average {os.getloadavg()[0]:.2f}; {versions()}")  # fmt: skip
    print(f"walk_sigma table: {', '.join(WALK_PROFILES)} x {WALK_KEY} {','.join(WALK_SIGMAS)} x bayesian x {runs} runs x "
          f"{duration:g} s; {workers} workers either way")  # fmt: skip
    sweep_wall: dict[str, float] = {}
    loop_wall: dict[str, list[float]] = {}
    sweeps: dict[str, Path] = {}
    bad: list[str] = []
    for prof in WALK_PROFILES:
        sweep_out = out / f"sweep-{prof}"
        cmd = [*swarm, "sweep", prof, "--grid", f"{WALK_KEY}={','.join(WALK_SIGMAS)}", *common, "--workers", str(workers), "--out", str(sweep_out)]
        print("$ " + " ".join(["swarm", *cmd[len(swarm):]]), flush=True)
        sweep_wall[prof] = timed(cmd)
        print(f"  {sweep_wall[prof]:.1f} s", flush=True)
        exp_outs: dict[str, Path] = {}
        loop_wall[prof] = []
        for w in WALK_SIGMAS:
            exp_outs[w] = out / f"experiment-{prof}-w{w}"
            cmd = [*swarm, "experiment", prof, *common, "--walk-sigma", w, "--jobs", str(workers), "--out", str(exp_outs[w])]
            print("$ " + " ".join(["swarm", *cmd[len(swarm):]]), flush=True)
            loop_wall[prof].append(timed(cmd))
            print(f"  {loop_wall[prof][-1]:.1f} s", flush=True)
        bad += same_as_experiment(sweep_out, exp_outs)
        sweeps[prof] = sweep_out
    simulated = len(WALK_PROFILES) * len(WALK_SIGMAS) * runs * duration  # [s] of simulated swarm time
    total_sweep = sum(sweep_wall.values())
    total_loop = sum(sum(v) for v in loop_wall.values())
    print(f"\nwall times ({workers} workers, load average now {os.getloadavg()[0]:.2f}):")
    for prof in WALK_PROFILES:
        each = ", ".join(f"{x:.1f}" for x in loop_wall[prof])
        print(f"  {prof}: swarm sweep (LocalCluster({workers})) {sweep_wall[prof]:7.1f} s   "
              f"swarm experiment x {len(WALK_SIGMAS)} {sum(loop_wall[prof]):7.1f} s  [{each}]")  # fmt: skip
    print(f"  total: swarm sweep {total_sweep:.1f} s ({simulated / total_sweep:.0f}x real time), "
          f"swarm experiment loop {total_loop:.1f} s ({simulated / total_loop:.0f}x real time); "
          f"loop / sweep = {total_loop / total_sweep:.2f}")  # fmt: skip
    print(f"identical numbers (every cell's rmse.csv and summary.csv = that swarm experiment's): {'yes' if not bad else 'NO'}")
    for b in bad:
        print(f"  differs: {b}")
    print("\nthe README's table, from the sweeps' summary.csv (Bayesian, mean RMSE [m] at 10 s / 30 s / 60 s):\n")
    print(walk_table(sweeps, WALK_SIGMAS))
    if bad:
        raise SystemExit(1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profile", default="fig6b")
    ap.add_argument("--runs", type=int, help=f"runs per cell and controller (default {DEFAULT_RUNS}; --walk-table {WALK_RUNS})")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--grid", action="append", help=f"KEY=V1,V2 (default {' '.join(DEFAULT_GRID)})")
    ap.add_argument("--repeat", type=int, default=1, help="rounds, the three ways interleaved (order rotated); the best of each is shown")
    ap.add_argument("--walk-table", action="store_true", help="the README's walk_sigma table: swarm sweep beside a swarm experiment loop")
    ap.add_argument("--out", type=Path, help="--walk-table: keep the sweeps' and experiments' folders here (default a temporary folder)")
    ap.add_argument("--table", type=Path, metavar="DIR", help="only print the walk_sigma table of an earlier --walk-table --out DIR")
    args = ap.parse_args()
    if args.table is not None:
        print(walk_table({p: args.table / f"sweep-{p}" for p in WALK_PROFILES}, WALK_SIGMAS))
        return
    if args.walk_table:
        runs = WALK_RUNS if args.runs is None else args.runs
        if args.out is not None:
            args.out.mkdir(parents=True, exist_ok=True)
            walk_table_bench(runs, args.workers, args.duration, args.out)
        else:
            with tempfile.TemporaryDirectory() as tmp:
                walk_table_bench(runs, args.workers, args.duration, Path(tmp))
        return
    args.runs = DEFAULT_RUNS if args.runs is None else args.runs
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
