"""A benchmark's figures for ``swarm bench``: one JSON line per figure, beside its baseline and target.

A bench script prints its own report for a reader; it also calls :func:`figure` for each headline
figure. When ``swarm bench`` runs the script it names a file in ``SWARM_BENCH_FIGURES`` and each call
appends one JSON object to it; run by hand (the variable unset), :func:`figure` does nothing. The runner
(:mod:`services.ops.bench`) adds the machine and writes ``bench/results.json`` and the markdown tables.
"""

from __future__ import annotations

import json
import math
import os

ENV = "SWARM_BENCH_FIGURES"


def figure(
    name: str,
    value: float,
    unit: str,
    *,
    baseline: float | None = None,
    baseline_name: str = "",
    ratio: float | None = None,
    ratio_name: str = "",
    target: str = "",
    met: bool | None = None,
) -> None:
    """One figure: ``value`` [``unit``] measured in this run, its ``baseline`` [same unit] measured in the
    same run (``baseline_name`` says what it is), the ``ratio`` the target is judged on (``ratio_name``,
    e.g. "x the loop" for baseline / value), the ``target`` as text (e.g. ">= 3x the loop") and whether
    it was ``met`` (None: no target)."""
    path = os.environ.get(ENV)
    if not path:
        return
    rec = {"name": name, "value": _num(value), "unit": unit, "baseline": _num(baseline), "baseline_name": baseline_name,
           "ratio": _num(ratio), "ratio_name": ratio_name, "target": target, "met": met}  # fmt: skip
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(rec) + "\n")


def _num(v: float | None) -> float | None:
    """JSON has no NaN: a figure that could not be measured is null."""
    return None if v is None or not math.isfinite(float(v)) else float(v)
