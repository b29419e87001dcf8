"""``swarm bench``: every benchmark (or a named subset) in one run, the figures written beside their baselines and targets."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import positive_float

NAME = "bench"
HELP = "run the benchmarks (all, a subset, or --quick), write bench/results.json and the markdown tables of bench/results.md"
DESCRIPTION = (
    "Runs each benchmark script of the checkout's bench/ directory (agent_step, real, bus, agent_host; --quick: "
    "agent_step, real and bus with their own --quick, about two minutes on 2 cores) as a fresh interpreter, one after the "
    "other, its report on the terminal and in bench/runs/MACHINE/NAME.txt (MACHINE: the CPU as the machine line names it, e.g. amd-epyc-family-23-model-1-zen-zen; NAME-quick.txt; with the compiled kernel NAME-compiled.txt, NAME-quick-compiled.txt). Each figure is written beside its baseline "
    "measured in the same run and its target (met or missed) to bench/results.json, under the machine it was measured "
    "on (CPU model, SIMD level, cores, Python and library versions, date), and as the markdown tables of "
    "bench/results.md. A machine's new run replaces its previous one of the same mode and keeps the other machines' "
    "runs (and a run with the other --kernel), so their figures sit side by side. Exit status 1 when a bench failed or printed no figures (--strict: also "
    "when a target was missed). The machine is shared: run nothing else meanwhile, and compare ratios, not times."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.ops.bench import BENCHES

    p.add_argument("names", nargs="*", metavar="NAME", help=f"benches to run (default all; --quick: agent_step, real, bus): {', '.join(BENCHES)}")
    p.add_argument("--quick", action="store_true", help="small counts (each bench's --quick): a smoke run of about two minutes")
    p.add_argument("--bench-dir", type=Path, default=Path("bench"), help="where the bench scripts are (default ./bench: run from the checkout)")
    p.add_argument("--out", type=Path, default=None, help="where results.json, results.md and runs/ go (default: --bench-dir)")
    p.add_argument("--timeout", type=positive_float, default=3600.0, help="stop a bench after this many seconds [s] (default 3600)")
    p.add_argument("--strict", action="store_true", help="exit 1 when a figure misses its target")
    p.add_argument("--kernel", choices=("numpy", "compiled"), default=None,
                   help="the particle filter's kernel the benches run with (sets SWARM_KERNEL for them; default: as SWARM_KERNEL "
                        "says, else the compiled one where built); a machine's numpy and compiled runs are kept side by side")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from services.ops.bench import BenchError, BenchSettings, run

    from .common import CLIError

    s = BenchSettings(names=tuple(args.names), quick=args.quick, bench_dir=args.bench_dir, out=args.out or args.bench_dir,
                      timeout=args.timeout, strict=args.strict, kernel=args.kernel)  # fmt: skip
    try:
        return run(s)
    except BenchError as e:
        raise CLIError(str(e)) from None
