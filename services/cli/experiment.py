"""``swarm experiment``: the paper's simulations, reproduced by the vectorised Monte Carlo engine."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from services.config.scenario import PROFILES, encode_scenario

from .common import CLIError, filter_kernel, noise_text, positive_int, resolve_scenario
from .sweep import open_executor, scheduler_address

NAME = "experiment"
HELP = "reproduce the paper's simulations (Fig. 6b, 6c, ...) with a vectorised Monte Carlo engine"
DESCRIPTION = (
    "Run R runs of every selected controller in one vectorised batch and write rmse.csv "
    "(time,controller,mean,std), summary.csv, rmse.png and, with --trajectories, trajectories.png. "
    "Same seed, same numbers."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.offline.experiment import DEFAULT_BLOCK_RUNS

    from .common import add_run_arguments, add_scenario_arguments

    add_scenario_arguments(p)
    add_run_arguments(p)
    p.add_argument("--out", metavar="DIR", help="output folder (default out/<scenario name>)")
    p.add_argument("--trajectories", action="store_true", help="also plot run 0's paths (like Fig. 3)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--jobs", type=positive_int, help="worker processes on this machine (default: one per core)")
    where.add_argument("--scheduler", type=scheduler_address, metavar="tcp://HOST:PORT",
                       help="run the blocks on an existing Dask scheduler's workers instead (same numbers)")  # fmt: skip
    p.add_argument("--block-runs", type=positive_int, default=DEFAULT_BLOCK_RUNS,
                   help=f"runs per vectorised batch (part of the seed's meaning; default {DEFAULT_BLOCK_RUNS})")  # fmt: skip
    p.add_argument("--dump-scenario", action="store_true", help="print the resolved scenario as TOML and exit")
    p.add_argument("--list", action="store_true", help="list the built-in profiles and exit")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    if args.list:
        for name, scn in PROFILES.items():
            print(f"{name:10s} {scn.description}")
        return 0
    scn = resolve_scenario(args)
    if args.dump_scenario:
        sys.stdout.write(encode_scenario(scn))
        return 0
    import signal

    from tqdm import tqdm

    from services.config.paths import OutputLock, writable_dir
    from services.offline.experiment import check_experiment, format_summary, run_experiment, write_outputs

    try:
        check_experiment(scn, list(scn.controllers), args.block_runs)  # before any worker starts or scheduler is dialled
    except ValueError as exc:
        raise CLIError(str(exc)) from None

    kernel = filter_kernel(list(scn.controllers)).replace(",", ";", 1)  # a bad SWARM_KERNEL: before the folder is claimed
    out = writable_dir(Path(args.out or f"out/{scn.name}"))
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM ends it as Ctrl-C does: status 130
    with OutputLock(out):  # no other run writes this folder while this one computes and writes it
        print(
            f"{scn.name}: {scn.runs} runs x {', '.join(scn.controllers)}; {scn.world.robots} robots, "
            f"{scn.duration:g} s at dt {scn.world.dt:g} s; noise {noise_text(scn)}; seed {scn.seed}"
            + kernel,
            flush=True,
        )
        with open_executor(args.scheduler, args.jobs, dask=bool(args.scheduler)) as executor:
            if args.scheduler:
                print(f"on {executor.describe()}", flush=True)
            bar = tqdm(total=scn.runs * len(scn.controllers), unit="run", desc=scn.name, disable=args.quiet, file=sys.stderr)
            try:
                res = run_experiment(scn, block_runs=args.block_runs, progress=lambda done, total: bar.update(done - bar.n), executor=executor)
            except ValueError as exc:
                raise CLIError(str(exc)) from None
            finally:
                bar.close()
        written = write_outputs(res, out, trajectories=args.trajectories)
    print(format_summary(res.summary()))
    updates = res.particle_updates()
    rate = f", {updates / res.wall_seconds / 1e6:.1f} M particle updates/s" if updates else ""
    where = f"Dask worker(s) of {args.scheduler}" if args.scheduler else "worker(s)"
    print(f"wall time {res.wall_seconds:.1f} s on {res.jobs} {where}{rate}")
    print(f"wrote {', '.join(str(w) for w in written)}")
    return 0
