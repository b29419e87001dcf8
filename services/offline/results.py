"""The files every run writes, in one format whatever made them (the Monte Carlo engine, ``swarm sim``, ``swarm analyze``).

``rmse.csv``: ``time,controller,mean,std`` (the paper's pairwise RMSE [m], mean and standard
deviation over runs; a single run has std 0).
"""

from __future__ import annotations

import csv
from pathlib import Path

from numpy.typing import NDArray


def write_rmse_csv(path: Path, times: NDArray, rmse: dict[str, NDArray]) -> None:
    """times (T,) [s]; rmse[controller]: (R, T) [m] over R runs."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time", "controller", "mean", "std"])
        for c, r in rmse.items():
            mean, std = r.mean(axis=0), r.std(axis=0)
            for t, m, s in zip(times, mean, std):
                w.writerow([f"{t:.3f}", c, f"{m:.6f}", f"{s:.6f}"])


def write_rows_csv(path: Path, rows: list[dict[str, object]]) -> None:
    """One row per dict (the keys of the first are the header); floats with 4 decimals."""
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.4f}" if isinstance(v, float) else v) for k, v in r.items()})
