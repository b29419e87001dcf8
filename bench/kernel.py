"""Benchmark and re-baseline: the Fig. 6b + 6c reproduction with the numpy reference and with the compiled kernel.

The compiled kernel (agents/core/kernel.py) rounds Box-Muller and the moments differently from numpy, so its runs
part from the reference's after some steps; what must hold is the statistics. For each profile this runs the same
seeds with both kernels (``SWARM_KERNEL``, inherited by the experiment's worker processes) and prints, per
controller, the mean RMSE at 10 / 20 / 30 / 60 s with its standard error over runs and the z-score of the
difference as two Monte Carlo estimates (|z| < 3: within Monte Carlo error, the re-baseline's criterion), and the
paired z of the per-run differences (run i with both kernels shares its seeds, so the two are positively correlated
where the trajectories have not yet parted: the two-sample z understates a systematic difference there, the paired
z does not; Basic and Motion have no particles and differ by exactly 0), and the wall time of each kernel.

    python bench/kernel.py [--runs 1000] [--jobs N]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys

import msgspec
import numpy as np

from agents.core import kernel
from procs import cpu_model  # noqa: E402  (bench/procs.py; bench/ is this script's first path)
from services.config.scenario import PROFILES
from services.offline.experiment import SUMMARY_TIMES, run_experiment


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=1000, help="runs per controller and profile (default 1000, the paper's)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worker processes (default one per core)")
    ap.add_argument("--profiles", nargs="+", default=["fig6b", "fig6c"], choices=sorted(PROFILES))
    args = ap.parse_args()
    if kernel.compiled_module() is None:
        print("bench/kernel.py: the compiled kernel is not built here (see agents/core/kernel.py)", file=sys.stderr)
        return 2
    print(
        f"machine: {cpu_model()}, {os.cpu_count()} cores, python {platform.python_version()}, "
        f"numpy {np.__version__}, {kernel.describe()}"
    )
    worst = 0.0
    for name in args.profiles:
        scn = msgspec.structs.replace(PROFILES[name], runs=args.runs)
        res = {}
        for k in kernel.KERNELS:
            os.environ[kernel.ENV] = k
            res[k] = run_experiment(scn, jobs=args.jobs, keep_trajectory=False)
        os.environ.pop(kernel.ENV, None)
        a, b = res["numpy"], res["compiled"]
        print(
            f"{name}: {scn.runs} runs x {len(scn.controllers)} controllers; wall numpy {a.wall_seconds:.1f} s, "
            f"compiled {b.wall_seconds:.1f} s ({a.wall_seconds / b.wall_seconds:.2f}x) on {a.jobs} workers"
        )
        print(f"  {'controller':<10} {'t [s]':>5} {'numpy [m]':>18} {'compiled [m]':>18} {'z':>6} {'paired z':>8}")
        for c in scn.controllers:
            for ts in SUMMARY_TIMES:
                i = int(round(ts / scn.world.dt))
                if i >= a.times.size:
                    continue
                x, y = a.rmse[c][:, i], b.rmse[c][:, i]
                sx, sy = x.std(ddof=1) / np.sqrt(x.size), y.std(ddof=1) / np.sqrt(y.size)
                z = (y.mean() - x.mean()) / max(np.hypot(sx, sy), 1e-300)
                d = y - x
                sd = d.std(ddof=1) / np.sqrt(d.size)
                paired = d.mean() / sd if sd > 0 else 0.0
                worst = max(worst, abs(float(z)))
                print(f"  {c:<10} {ts:>5g} {x.mean():>10.4f} ± {sx:.4f} {y.mean():>10.4f} ± {sy:.4f} {z:>6.2f} {paired:>8.2f}")
    print(f"largest |z|: {worst:.2f} ({'within' if worst < 3 else 'OUTSIDE'} Monte Carlo error, |z| < 3)")
    return 0 if worst < 3 else 1


if __name__ == "__main__":
    sys.exit(main())
