"""Parameter sweeps: the Monte Carlo experiment over a grid of scenario values, as one batch of tasks.

A grid names scenario keys by their dotted TOML path (``agent.walk_sigma``, ``world.obs_rate``,
``noise.sigma_bearing``, ``agent.particles``, ``duration``, ...) and a list of values for each;
every combination is a *cell*, the base scenario with those values, validated as a scenario file
is. Every cell's run blocks (:func:`services.offline.experiment.block_tasks`, the blocks of
``swarm experiment``) go to one :class:`~services.offline.executor.Executor` together; results
are keyed (cell, controller, block) and assembled in block order, so a cell's numbers are those of
``swarm experiment`` with the cell's values and seed, whatever the executor or finishing order.

On disk, in the output folder::

    sweep.json              what was swept (base scenario, grid, block_runs): --resume checks it
    cells/0003/             one finished cell, the files swarm experiment writes for it:
        scenario.toml         the cell's scenario (swarm experiment --scenario it gives the same numbers)
        rmse.csv, summary.csv
    sweep.csv               the grid keys, then controller,time,mean,std (tidy, like rmse.csv)
    summary.csv             the grid keys, then each cell's summary.csv row per controller
    heatmap-30s.png, heatmap-60s.png   mean RMSE over the first two grid keys, one panel per controller

A cell folder appears whole (written aside, then renamed) once all its blocks are in, so an
interrupted sweep leaves only finished cells, and ``--resume`` computes the others.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
import os
import shutil
import time
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import msgspec

from services.config.scenario import Scenario, ScenarioError, encode_scenario, revalidate
from services.offline.executor import Executor
from services.offline.experiment import (
    DEFAULT_BLOCK_RUNS,
    SUMMARY_TIMES,
    BlockResult,
    assemble,
    block_tasks,
    check_experiment,
    run_block_task,
)

MANIFEST = "sweep.json"
CELLS = "cells"
CELL_FILES = ("scenario.toml", "rmse.csv", "summary.csv")
HEATMAP_TIMES = (30.0, 60.0)
FORMAT = 1
# keys a grid cannot vary: the controllers are the sweep's columns (--controller), the names are labels
NOT_SWEPT = {"controllers": "the controllers are every cell's columns: give --controller", "name": "a label", "description": "a label"}


class SweepError(ValueError):
    """A grid or a resume that cannot be used, in one line."""


# --- the grid: dotted keys, typed values -----------------------------------------------------


def _fields(cls: type) -> dict[str, object]:
    """{field name: type (with its constraints)} of a scenario struct."""
    hints = typing.get_type_hints(cls, include_extras=True)
    return {f.name: hints[f.name] for f in msgspec.structs.fields(cls)}


def _is_struct(tp: object) -> bool:
    return isinstance(tp, type) and issubclass(tp, msgspec.Struct)


def field_type(key: str) -> object:
    """The type of scenario key ``key`` (dotted TOML path); SweepError naming the key for an unknown one."""
    cls: type = Scenario
    parts = key.split(".")
    for depth, part in enumerate(parts):
        fields = _fields(cls)
        where = ".".join(parts[:depth]) or "the scenario's top level"
        if part not in fields:
            raise SweepError(f"unknown scenario key {key!r}: {where} has {', '.join(fields)}")
        tp = fields[part]
        last = depth == len(parts) - 1
        if _is_struct(tp) and last:
            raise SweepError(f"scenario key {key!r} is a section; give one of its keys: {', '.join(f'{key}.{f}' for f in _fields(tp))}")  # type: ignore[arg-type]
        if not _is_struct(tp) and not last:
            raise SweepError(f"unknown scenario key {key!r}: {'.'.join(parts[: depth + 1])} is a value, not a section")
        if last:
            return tp
        cls = tp  # type: ignore[assignment]
    raise SweepError(f"empty scenario key {key!r}")


def parse_value(key: str, text: str) -> object:
    """``text`` as a value of scenario key ``key``, by the field's type (``agent.particles=64``: an int);
    ``none`` for a key that may be unset. SweepError: ``--grid agent.particles=0: Expected `int` >= 1``."""
    tp = field_type(key)
    try:
        return msgspec.convert(text, tp, strict=False)
    except msgspec.ValidationError as exc:
        if text.strip().lower() in ("none", "null"):
            try:
                return msgspec.convert(None, tp)
            except msgspec.ValidationError:
                pass
        msg = str(exc).replace(", got `str`", f", got {text!r}")  # the command line gives text: say which
        raise SweepError(f"--grid {key}={text}: {msg}") from None


def value_text(v: object) -> str:
    """A grid value as the sweep's files write it (the shortest text that reads back as the same value)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if v is None:
        return "none"
    return str(v)  # floats: repr, the shortest round-trip text


def with_values(base: Scenario, values: dict[str, object], origin: str) -> Scenario:
    """``base`` with dotted keys set, then validated again: the same constraints as a scenario file."""

    def replace(struct: msgspec.Struct, path: list[str], v: object) -> msgspec.Struct:
        head, rest = path[0], path[1:]
        return msgspec.structs.replace(struct, **{head: replace(getattr(struct, head), rest, v) if rest else v})

    scn = base
    for key, v in values.items():
        scn = replace(scn, key.split("."), v)  # type: ignore[assignment]
    try:
        return revalidate(scn, origin)
    except ScenarioError as exc:
        raise SweepError(str(exc)) from None


@dataclass(frozen=True)
class Cell:
    index: int
    values: tuple[object, ...]
    texts: tuple[str, ...]
    scenario: Scenario

    def label(self, keys: list[str]) -> str:
        return ", ".join(f"{k}={t}" for k, t in zip(keys, self.texts))


@dataclass
class Sweep:
    """The base scenario (its controllers are every cell's), the grid, and the block size."""

    base: Scenario
    keys: list[str]
    values: list[list[object]]
    block_runs: int = DEFAULT_BLOCK_RUNS
    cells: list[Cell] = field(default_factory=list)

    @classmethod
    def build(cls, base: Scenario, grid: list[tuple[str, list[str]]], block_runs: int = DEFAULT_BLOCK_RUNS) -> "Sweep":
        """``grid``: (dotted key, value texts) in the order given; every cell validated now, before any work."""
        if not grid:
            raise SweepError("give at least one --grid KEY=V1,V2,...")
        keys: list[str] = []
        values: list[list[object]] = []
        for key, texts in grid:
            if key in keys:
                raise SweepError(f"--grid {key} given twice; give all its values in one: --grid {key}=V1,V2,...")
            if key in NOT_SWEPT:
                raise SweepError(f"--grid {key}: not swept ({NOT_SWEPT[key]})")
            if not texts:
                raise SweepError(f"--grid {key}: no values")
            vals = [parse_value(key, t) for t in texts]
            shown = [value_text(v) for v in vals]
            dup = sorted({s for s in shown if shown.count(s) > 1})
            if dup:
                raise SweepError(f"--grid {key}: the value {dup[0]} appears twice")
            keys.append(key)
            values.append(vals)
        sweep = cls(base, keys, values, block_runs)
        for i, combo in enumerate(itertools.product(*values)):
            texts = tuple(value_text(v) for v in combo)
            origin = "--grid " + " ".join(f"{k}={t}" for k, t in zip(keys, texts))
            scn = with_values(base, dict(zip(keys, combo)), origin)
            try:
                check_experiment(scn, list(scn.controllers), block_runs)
            except ValueError as exc:
                raise SweepError(f"{origin}: {exc}") from None
            sweep.cells.append(Cell(i, tuple(combo), texts, scn))
        return sweep

    @property
    def controllers(self) -> list[str]:
        return list(self.base.controllers)

    def manifest(self) -> dict[str, object]:
        """What fixes the numbers (not where they are computed): --resume needs the same."""
        return {
            "format": FORMAT,
            "scenario": msgspec.to_builtins(self.base),
            "grid": [{"key": k, "values": [value_text(v) for v in vals]} for k, vals in zip(self.keys, self.values)],
            "block_runs": self.block_runs,
        }

    def describe(self) -> str:
        shape = " x ".join(f"{k} {len(v)}" for k, v in zip(self.keys, self.values))
        s = self.base
        return f"{len(self.cells)} cells ({shape}) x {s.runs} runs x {', '.join(self.controllers)}; {s.duration:g} s; seed {s.seed}"


# --- the manifest and --resume --------------------------------------------------------------


def _flatten(d: object, prefix: str = "") -> dict[str, object]:
    if isinstance(d, dict):
        out: dict[str, object] = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def manifest_differences(then: dict[str, object], now: dict[str, object]) -> list[str]:
    """What differs between an earlier sweep's manifest and this one's, one short phrase each."""

    def show(v: object) -> str:
        if isinstance(v, list) and all(isinstance(x, (str, int, float)) for x in v):
            return ",".join(str(x) for x in v)
        return json.dumps(v)

    diffs: list[str] = []
    if then.get("format") != now.get("format"):
        return [f"the file format ({then.get('format')}, now {now.get('format')})"]
    a, b = _flatten(then.get("scenario", {})), _flatten(now.get("scenario", {}))
    for k in list(dict.fromkeys([*a, *b])):
        if a.get(k, "unset") != b.get(k, "unset"):
            diffs.append(f"{k} {show(a.get(k, 'unset'))} (now {show(b.get(k, 'unset'))})")
    ga = {g["key"]: g["values"] for g in then.get("grid", [])}  # type: ignore[union-attr, index]
    gb = {g["key"]: g["values"] for g in now.get("grid", [])}  # type: ignore[union-attr, index]
    if list(ga) != list(gb):
        diffs.append(f"grid keys {','.join(ga)} (now {','.join(gb)})")
    else:
        for k in ga:
            if ga[k] != gb[k]:
                diffs.append(f"grid {k} {show(ga[k])} (now {show(gb[k])})")
    if then.get("block_runs") != now.get("block_runs"):
        diffs.append(f"block_runs {then.get('block_runs')} (now {now.get('block_runs')})")
    return diffs


def cell_dir(out: Path, sweep: Sweep, cell: Cell) -> Path:
    width = max(4, len(str(len(sweep.cells) - 1)))
    return out / CELLS / f"{cell.index:0{width}d}"


def cell_done(out: Path, sweep: Sweep, cell: Cell) -> bool:
    """Whether the cell's folder holds this cell's finished results (its scenario, and both CSVs)."""
    d = cell_dir(out, sweep, cell)
    if not all((d / f).is_file() for f in CELL_FILES):
        return False
    try:
        return (d / "scenario.toml").read_text() == encode_scenario(cell.scenario)
    except OSError:
        return False


@dataclass
class Plan:
    done: list[Cell]
    todo: list[Cell]
    note: str = ""


def prepare(sweep: Sweep, out: Path, resume: bool) -> Plan:
    """Check ``--resume`` against the folder's manifest, clear what a fresh sweep replaces, write
    this sweep's manifest; the cells already finished and those to compute. Nothing is computed."""
    path = out / MANIFEST
    now = sweep.manifest()
    note = ""
    cells_root = out / CELLS
    if resume:
        try:
            then = json.loads(path.read_text())
        except FileNotFoundError:
            then = None
            note = f"nothing to resume in {out} (no {MANIFEST}): computing every cell"
        except (OSError, ValueError) as exc:
            raise SweepError(f"--resume: cannot read {path}: {exc}") from None
        if then is not None:
            diffs = manifest_differences(then, now)
            if diffs:
                raise SweepError(
                    f"--resume: {out} holds a sweep with other arguments: {'; '.join(diffs)}; "
                    "give the same arguments, or leave out --resume to start over"
                )
    if cells_root.is_dir():
        for d in cells_root.iterdir():  # half-written cells of an interrupted run; all cells when starting over
            if d.name.startswith(".") or not resume:
                if d.is_dir():
                    shutil.rmtree(d, ignore_errors=True)
                else:
                    d.unlink(missing_ok=True)
    cells_root.mkdir(parents=True, exist_ok=True)
    for old in [out / "sweep.csv", out / "summary.csv", *out.glob("heatmap-*.png")]:  # written again at the end
        old.unlink(missing_ok=True)
    _write_atomic(path, json.dumps(now, indent=1) + "\n")
    done = [c for c in sweep.cells if resume and cell_done(out, sweep, c)]
    finished = {c.index for c in done}
    todo = [c for c in sweep.cells if c.index not in finished]
    if resume and not note:
        note = f"resuming: {len(done)} of {len(sweep.cells)} cells on disk, computing {len(todo)}"
    return Plan(done, todo, note)


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_cell(out: Path, sweep: Sweep, cell: Cell, results: list[BlockResult]) -> None:
    """The cell's scenario.toml, rmse.csv and summary.csv, exactly as ``swarm experiment`` writes them
    (the same functions), into a folder that appears whole."""
    from services.offline.results import write_rmse_csv, write_rows_csv

    res = assemble(cell.scenario, sweep.controllers, results, block_runs=sweep.block_runs)
    final = cell_dir(out, sweep, cell)
    tmp = final.with_name(f".{final.name}.partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    (tmp / "scenario.toml").write_text(encode_scenario(cell.scenario))
    write_rmse_csv(tmp / "rmse.csv", res.times, {c: res.rmse[c] for c in res.controllers})
    write_rows_csv(tmp / "summary.csv", res.summary())
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)


# --- running ------------------------------------------------------------------------------------


@dataclass
class SweepRun:
    computed: int
    reused: int
    wall_seconds: float
    cpu_seconds: float


def run_cells(
    sweep: Sweep, cells: list[Cell], out: Path, executor: Executor,
    progress: Callable[[int, int], None] | None = None, on_cell: Callable[[Cell], None] | None = None,
) -> SweepRun:  # fmt: skip
    """Every block of ``cells`` as one batch of tasks on ``executor``; each cell written (:func:`write_cell`)
    as soon as its last block is in. ``progress(done_runs, total_runs)`` after each block."""
    # cell by cell (so cells finish one after another, and an interrupted sweep leaves whole cells), each
    # cell's blocks in swarm experiment's order (the costly controller's first); submission order is priority
    owned: list[tuple[Cell, object]] = []
    for cell in cells:
        owned.extend((cell, t) for t in block_tasks(cell.scenario, sweep.controllers, sweep.block_runs, keep_trajectory=False))
    tasks = [t for _, t in owned]
    expected = {cell.index: 0 for cell in cells}
    for cell, _ in owned:
        expected[cell.index] += 1
    pending: dict[int, list[BlockResult]] = {cell.index: [] for cell in cells}
    total = sum(t[2] for t in tasks)  # type: ignore[index]
    done = 0
    cpu = 0.0
    t0 = time.perf_counter()
    for i, res in executor.map_unordered(run_block_task, tasks):  # type: ignore[arg-type]
        cell = owned[i][0]
        pending[cell.index].append(res)
        done += tasks[i][2]  # type: ignore[index]
        cpu += res.seconds
        if len(pending[cell.index]) == expected[cell.index]:
            write_cell(out, sweep, cell, pending.pop(cell.index))
            if on_cell:
                on_cell(cell)
        if progress:
            progress(done, total)
    return SweepRun(len(cells), len(sweep.cells) - len(cells), time.perf_counter() - t0, cpu)


def run_sweep(
    sweep: Sweep, out: Path, executor: Executor, resume: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> SweepRun:  # fmt: skip
    """:func:`prepare`, :func:`run_cells` for the cells not on disk, :func:`write_outputs`."""
    plan = prepare(sweep, out, resume)
    run = run_cells(sweep, plan.todo, out, executor, progress)
    write_outputs(sweep, out)
    return run


# --- the sweep's files ----------------------------------------------------------------------------


def _read_csv(path: Path) -> list[list[str]]:
    with open(path, newline="") as f:
        return list(csv.reader(f))


def cell_rows(out: Path, sweep: Sweep) -> list[tuple[Cell, list[list[str]], list[list[str]]]]:
    """(cell, rmse.csv rows, summary.csv rows) of every cell, headers included; SweepError for a missing one."""
    rows = []
    for cell in sweep.cells:
        d = cell_dir(out, sweep, cell)
        if not cell_done(out, sweep, cell):
            raise SweepError(f"cell {cell.index} ({cell.label(sweep.keys)}) has no results in {d}")
        rows.append((cell, _read_csv(d / "rmse.csv"), _read_csv(d / "summary.csv")))
    return rows


def write_outputs(sweep: Sweep, out: Path) -> list[Path]:
    """sweep.csv, summary.csv and the heat maps from the cells' files; the paths written."""
    cells = cell_rows(out, sweep)
    tidy = io.StringIO(newline="")
    w = csv.writer(tidy)
    w.writerow([*sweep.keys, "controller", "time", "mean", "std"])
    for cell, rmse, _ in cells:
        head = rmse[0]
        it, ic, im, isd = (head.index(n) for n in ("time", "controller", "mean", "std"))
        for r in rmse[1:]:
            w.writerow([*cell.texts, r[ic], r[it], r[im], r[isd]])
    summary = io.StringIO(newline="")
    w = csv.writer(summary)
    w.writerow([*sweep.keys, *cells[0][2][0]])
    for cell, _, rows in cells:
        for r in rows[1:]:
            w.writerow([*cell.texts, *r])
    _write_atomic(out / "sweep.csv", tidy.getvalue())
    _write_atomic(out / "summary.csv", summary.getvalue())
    written = [out / "sweep.csv", out / "summary.csv"]
    written += plot_heatmaps(sweep, cells, out)
    return written


def heatmap_times(scn: Scenario) -> list[tuple[int, str, str]]:
    """(step, title, file name) of the heat maps: 30 and 60 s where the runs last that long (the summary's
    rule), else one at the end of the run."""
    maps = [(int(round(t / scn.world.dt)), f"{t:g} s", f"heatmap-{t:g}s.png") for t in HEATMAP_TIMES]
    inside = [m for m in maps if m[0] <= scn.steps]
    return inside or [(scn.steps, f"the end of the run ({scn.duration:g} s)", f"heatmap-{scn.duration:g}s.png")]


def _mean_at(rmse: list[list[str]], controller: str, k: int) -> float:
    head = rmse[0]
    ic, im = head.index("controller"), head.index("mean")
    rows = [r for r in rmse[1:] if r[ic] == controller]
    return float(rows[k][im]) if k < len(rows) else math.nan


def plot_heatmaps(sweep: Sweep, cells: list[tuple[Cell, list[list[str]], list[list[str]]]], out: Path) -> list[Path]:
    """Mean RMSE at 30 and 60 s (the cells' rmse.csv) over the first two grid keys (x: the first, y: the
    second): one panel per controller, one row per combination of any further keys; one PNG per time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    keys, values = sweep.keys, sweep.values
    nx = len(values[0])
    ny = len(values[1]) if len(keys) > 1 else 1
    rest = list(itertools.product(*(range(len(v)) for v in values[2:])))
    ctrls = sweep.controllers
    shape = [len(v) for v in values]
    written: list[Path] = []
    for k, label, name in heatmap_times(sweep.base):
        grid = np.full((len(rest), len(ctrls), ny, nx), np.nan)
        for cell, rmse, _ in cells:
            idx = np.unravel_index(cell.index, shape)
            ix, iy = int(idx[0]), int(idx[1]) if len(keys) > 1 else 0
            ir = rest.index(tuple(int(i) for i in idx[2:]))
            for j, c in enumerate(ctrls):
                grid[ir, j, iy, ix] = _mean_at(rmse, c, k)
        finite = grid[np.isfinite(grid)]
        vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        fig, axes = plt.subplots(len(rest), len(ctrls), figsize=(1.4 + 3.4 * len(ctrls), 1.0 + 2.9 * len(rest)), dpi=110,
                                 squeeze=False, layout="constrained")  # fmt: skip
        image = None
        for ir, combo in enumerate(rest):
            for j, c in enumerate(ctrls):
                ax = axes[ir][j]
                image = ax.imshow(grid[ir, j], origin="lower", cmap="viridis", vmin=vmin, vmax=vmax, aspect="auto")
                for iy in range(ny):
                    for ix in range(nx):
                        v = grid[ir, j, iy, ix]
                        light = np.isfinite(v) and v < vmin + 0.5 * (vmax - vmin)
                        ax.text(ix, iy, "n/a" if not np.isfinite(v) else f"{v:.3f}", ha="center", va="center",
                                fontsize=8, color="white" if light else "black")  # fmt: skip
                ax.set_xticks(range(nx), [value_text(v) for v in values[0]])
                ax.set_xlabel(keys[0])
                if len(keys) > 1:
                    ax.set_yticks(range(ny), [value_text(v) for v in values[1]])
                    if j == 0:
                        ax.set_ylabel(keys[1])
                else:
                    ax.set_yticks([])
                others = ", ".join(f"{keys[2 + m]}={value_text(values[2 + m][i])}" for m, i in enumerate(combo))
                ax.set_title(c.capitalize() + (f" ({others})" if others else ""), fontsize=10)
        if image is not None:
            fig.colorbar(image, ax=axes.ravel().tolist(), label="mean RMSE [m]", shrink=0.9)
        fig.suptitle(f"{sweep.base.name}: mean RMSE at {label}, {sweep.base.runs} runs per cell")
        fig.savefig(out / name)
        plt.close(fig)
        written.append(out / name)
    return written


def format_table(out: Path, sweep: Sweep) -> str:
    """Per cell and controller: mean RMSE [m] at 10/20/30/60 s (those within the run) and the time [s] the mean
    curve drops below 0.2 m. The RMSE digits come from the cell's rmse.csv curve (6 decimals) at the summary's
    step: rounding summary.csv's 4 decimals to 3 again would round twice (0.20554 -> 0.2055 -> 0.205)."""
    cells = cell_rows(out, sweep)
    head = cells[0][2][0]
    times = [t for t in SUMMARY_TIMES if any(r[head.index(f"rmse_{t:g}s")] != "nan" for _, _, rows in cells for r in rows[1:])]
    it, ic = head.index("t_mean_below_0.2m"), head.index("controller")

    def when(text: str) -> str:
        v = float(text)
        return "never" if not math.isfinite(v) else f"{v:.1f} s"

    table = [[*sweep.keys, "controller", *[f"{t:g} s" for t in times], "t(mean<0.2m)"]]
    for cell, rmse_rows, summary in cells:
        dt = cell.scenario.world.dt
        for r in summary[1:]:
            rmse = [f"{_mean_at(rmse_rows, r[ic], int(round(t / dt))):.3f}" for t in times]
            table.append([*cell.texts, r[ic], *rmse, when(r[it])])
    n = len(sweep.keys) + 1
    width = [max(len(r[j]) for r in table) for j in range(len(table[0]))]
    lines = ["  ".join(v.rjust(width[j]) if j >= n else v.ljust(width[j]) for j, v in enumerate(r)).rstrip() for r in table]
    return "mean RMSE [m] per cell\n" + "\n".join(lines)
