"""``swarm sweep``: the Monte Carlo experiment over a grid of scenario values, on Dask distributed."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from .common import CLIError, filter_kernel, positive_int, resolve_scenario

NAME = "sweep"
HELP = "the Monte Carlo experiment over a grid of scenario values (a parameter sweep), on Dask distributed"
DESCRIPTION = (
    "Run every cell of a grid of scenario values (--grid KEY=V1,V2,... per key, KEY a dotted scenario path such as "
    "agent.walk_sigma, noise.sigma_bearing, world.obs_rate, agent.particles) as the run blocks of swarm experiment, "
    "as tasks on Dask distributed: a LocalCluster of --workers processes on 127.0.0.1, or an existing --scheduler. "
    "Writes sweep.csv (the grid keys, then controller,time,mean,std), summary.csv (per cell and controller), "
    "heatmap-30s.png and heatmap-60s.png, and each cell's rmse.csv and summary.csv under cells/. A cell's numbers are "
    "those of swarm experiment with its values and the same seed. --resume computes only the cells an interrupted "
    "sweep left."
)

# flags of this command that set a scenario key a grid may also name
FLAG_KEYS = {"runs": "runs", "seed": "seed", "duration": "duration", "particles": "agent.particles", "walk_sigma": "agent.walk_sigma"}


def grid_item(text: str) -> tuple[str, list[str]]:
    """An argparse type: ``KEY=V1,V2,...`` -> (key, value texts)."""
    key, sep, values = text.partition("=")
    key = key.strip()
    texts = [v.strip() for v in values.split(",")]
    if not sep or not key or not values.strip() or any(not v for v in texts):
        raise argparse.ArgumentTypeError(f"expected KEY=V1,V2,... (e.g. agent.walk_sigma=0.05,0.1,0.2), got {text!r}")
    return key, texts


def scheduler_address(text: str) -> str:
    """An argparse type: a Dask scheduler's ``tcp://HOST:PORT``."""
    from services.offline.executor import normalize_address

    try:
        return normalize_address(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


@contextmanager
def open_executor(scheduler: str | None, workers: int | None, dask: bool) -> Iterator[Any]:
    """The executor a command runs its blocks on, open, closed on every way out: an existing Dask
    scheduler, a Dask LocalCluster of ``workers`` processes (``dask``), or local worker processes.
    Its failures (unreachable scheduler, no workers, tasks lost) are one-line CLIErrors."""
    from services.offline.executor import DaskExecutor, ExecutorError, ProcessPoolExecutor

    try:
        if scheduler:
            ex: Any = DaskExecutor(address=scheduler)
        elif dask:
            ex = DaskExecutor(n_workers=workers)
        else:
            ex = ProcessPoolExecutor(workers)
        with ex:
            yield ex
    except ExecutorError as exc:
        raise CLIError(str(exc)) from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.offline.experiment import DEFAULT_BLOCK_RUNS

    from .common import add_run_arguments, add_scenario_arguments

    add_scenario_arguments(p)
    p.add_argument("--grid", type=grid_item, action="append", required=True, metavar="KEY=V1,V2,...",
                   help="a scenario key by its dotted TOML path and its values (repeat for more keys; the first two are the heat maps' axes)")  # fmt: skip
    add_run_arguments(p, per_cell=True)
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=positive_int, help="worker processes of the local Dask cluster (default: one per core)")
    where.add_argument("--scheduler", type=scheduler_address, metavar="tcp://HOST:PORT",
                       help="an existing Dask scheduler (its workers need this project installed) instead of a local cluster")  # fmt: skip
    p.add_argument("--out", metavar="DIR", required=True, help="output folder (also holds the finished cells, for --resume)")
    p.add_argument("--resume", action="store_true", help="keep the cells an earlier sweep with the same arguments finished in DIR; compute the rest")
    p.add_argument("--block-runs", type=positive_int, default=DEFAULT_BLOCK_RUNS,
                   help=f"runs per vectorised batch (part of the seed's meaning; default {DEFAULT_BLOCK_RUNS})")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    scn = resolve_scenario(args)
    grid: list[tuple[str, list[str]]] = args.grid
    for flag, key in FLAG_KEYS.items():
        if getattr(args, flag, None) is not None and any(k == key for k, _ in grid):
            raise CLIError(f"--{flag.replace('_', '-')} and --grid {key}=... both set {key}; give one")
    import signal

    from services.config.paths import OutputLock, writable_dir
    from services.offline.sweep import Sweep, SweepError, format_table, prepare, run_cells, write_outputs

    try:
        sweep = Sweep.build(scn, grid, args.block_runs)
    except SweepError as exc:
        raise CLIError(str(exc)) from None
    filter_kernel(list(sweep.controllers))  # a bad SWARM_KERNEL: a clear error before the folder or a cluster
    out = writable_dir(Path(args.out))
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM ends it as Ctrl-C does: status 130
    with OutputLock(out):
        try:
            plan = prepare(sweep, out, args.resume)  # refuses a --resume with other arguments before any cluster starts
        except SweepError as exc:
            raise CLIError(str(exc)) from None
        print(f"sweep {scn.name}: {sweep.describe()}", flush=True)
        if plan.note:
            print(plan.note, flush=True)
        if plan.todo:
            from tqdm import tqdm

            with open_executor(args.scheduler, args.workers, dask=True) as executor:
                print(f"on {executor.describe()}", flush=True)
                total = len(plan.todo) * scn.runs * len(sweep.controllers)
                bar = tqdm(total=total, unit="run", desc=f"sweep {scn.name}", disable=args.quiet, file=sys.stderr)
                try:
                    run = run_cells(sweep, plan.todo, out, executor, progress=lambda done, _: bar.update(done - bar.n))
                finally:
                    bar.close()
            print(f"computed {run.computed} cell(s) in {run.wall_seconds:.1f} s wall ({run.cpu_seconds:.1f} s in the blocks)", flush=True)
        written = write_outputs(sweep, out)
    print(format_table(out, sweep))
    print(f"wrote {', '.join(str(w) for w in written)} and {len(sweep.cells)} cell folder(s) under {out / 'cells'}")
    return 0
