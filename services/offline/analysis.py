"""``swarm analyze``: the paper's metric from a recording's ground-truth poses."""

from __future__ import annotations

import csv
import json
from collections import Counter
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from agents.core.geometry import wrap_angle
from agents.core.world import CONVERGED_RMSE, pairwise_rmse, time_below
from services.config.scenario import ScenarioError, decode_scenario
from services.record.mcap_io import MANIFEST, STATS, bus_messages, read_metadata, say_rejected


RATES_APART = 1.25  # robots whose median frame periods differ by this factor or more come from sources of different rates


def align_poses(per: dict[str, NDArray], max_gap: float | None = None) -> tuple[NDArray, NDArray, int, float]:
    """Every robot's poses at common instants: (times (T,) [s], poses (T, N, 3), instants left out, grid step [s]).

    per[robot]: (T_i, 4) rows of (t [s], x [m], y [m], theta [rad]), sorted by t; the robots in the dict's order.
    When every robot was recorded at the same instants (a simulated run) those instants are used as they are.
    Otherwise (a tracker's or a mixed run's camera times) the poses are resampled on a grid of the median
    frame period over the time all robots were seen: x and y linearly, theta along the shorter arc; an instant
    that falls in a gap longer than ``max_gap`` (default 1.5 frame periods) of any robot is left out, not
    interpolated across, and counted. Robots of rates :data:`RATES_APART` or more apart (a 30 Hz camera's and a
    15.6 Hz simulator's) are compared at the slowest one's instants instead, each robot's gaps judged by 1.5 of
    its own median period (the median period of all would be the camera's, and the simulator's every pose a gap).
    """
    stamps = [frozenset(v[:, 0].tolist()) for v in per.values()]
    if all(st == stamps[0] for st in stamps):
        times = np.array(sorted(stamps[0]))
        idx = [np.searchsorted(v[:, 0], times) for v in per.values()]
        poses = np.stack([v[i, 1:] for v, i in zip(per.values(), idx)], axis=1)
        step = float(np.median(np.diff(times))) if times.size > 1 else 0.0
        return times, poses, 0, step
    medians = [float(np.median(np.diff(v[:, 0]))) for v in per.values() if v.shape[0] > 1]
    if not medians:
        raise ValueError("too few poses to align: each robot needs at least 2")
    if not min(medians) > 0:
        raise ValueError("the poses' time stamps do not increase")
    if max(medians) < RATES_APART * min(medians):  # one rate (a camera's misses move a median a little): one grid, one gap
        step = float(np.median(medians))
        periods = [step] * len(per)
    else:  # robots of different sources: the coarser one's instants, each robot's gaps by its own rate
        step = max(medians)
        periods = [float(np.median(np.diff(v[:, 0]))) if v.shape[0] > 1 else step for v in per.values()]
    t0 = max(float(v[0, 0]) for v in per.values())
    t1 = min(float(v[-1, 0]) for v in per.values())
    if t1 < t0:
        raise ValueError("the robots' poses do not overlap in time (each robot was seen at a different time)")
    grid = t0 + step * np.arange(int(np.floor((t1 - t0) / step + 1e-9)) + 1)
    keep = np.ones(grid.shape, bool)
    cols = []
    for v, period in zip(per.values(), periods):
        p, ok = poses_at(v, grid, 1.5 * period if max_gap is None else max_gap)
        keep &= ok
        cols.append(p)
    poses = np.stack(cols, axis=1)
    return grid[keep], poses[keep], int((~keep).sum()), step


def poses_at(rows: NDArray, times: NDArray, max_gap: float) -> tuple[NDArray, NDArray]:
    """One robot's pose at given instants: (poses (M, 3) [m, m, rad], ok (M,) bool).

    rows: (T_i, 4) of (t [s], x [m], y [m], theta [rad]), sorted by t; times: (M,) [s], any order.
    x and y are interpolated linearly, theta along the shorter arc. An instant outside the robot's
    span (before its first or after its last pose) or inside a gap between two poses longer than
    ``max_gap`` [s] is not known: its row is NaN and its ok False (a gap is never interpolated across;
    an instant equal to a pose's time is known whatever the gaps around it).
    """
    rows = np.asarray(rows, dtype=float).reshape(-1, 4)
    times = np.asarray(times, dtype=float)
    if rows.shape[0] == 0:
        return np.full((times.size, 3), np.nan), np.zeros(times.shape, bool)
    t = rows[:, 0]
    right = np.clip(np.searchsorted(t, times, side="left"), 1, t.size - 1) if t.size > 1 else np.zeros(times.shape, int)
    exact = np.isin(times, t)
    # the span, with the slack of a grid computed from it (align_poses: floor(... + 1e-9) and rounding)
    slack = 1e-9 * max_gap + 4 * float(np.spacing(max(abs(t[0]), abs(t[-1]))))
    inside = (times >= t[0] - slack) & (times <= t[-1] + slack)
    ok = inside & (exact | (t[right] - t[right - 1] <= max_gap + 1e-12))
    theta = wrap_angle(np.interp(times, t, np.unwrap(rows[:, 3])))
    poses = np.stack([np.interp(times, t, rows[:, 1]), np.interp(times, t, rows[:, 2]), theta], axis=-1)
    poses[~ok] = np.nan
    return poses, ok


def poses_from_recording(path: Path, recover: bool = False, notes: list[str] | None = None) -> tuple[list[str], NDArray, NDArray]:
    """(robots, times (T,), poses (T, N, 3)): the recorded poses on common instants (:func:`align_poses`);
    ``notes`` gets a line saying how they were aligned, when they had to be."""
    per: dict[str, dict[float, tuple[float, float, float]]] = {}
    received: dict[str, dict[float, tuple[float, float, float]]] = {}
    sources: set[str] = set()
    rejected: Counter[str] = Counter()
    for r, _, d in bus_messages(path, rejected, recover=recover, kinds={"pose"}, progress="reading poses"):
        sources.add(d["source"])
        per.setdefault(d["robot"], {})[float(d["t"])] = (d["x"], d["y"], d["theta"])
        received.setdefault(d["robot"], {})[r.log_time * 1e-9] = (d["x"], d["y"], d["theta"])
    if notes is not None and (line := say_rejected(rejected)):
        notes.append(line)
    if len(sources) > 1:
        # a mixed swarm: the simulator stamps its own clock, the tracker the wall clock; the recorder's
        # receive times are the one clock every pose shares
        per = received
        if notes is not None:
            notes.append(f"poses from {', '.join(sorted(sources))}: aligned on the recorder's receive times")
    if len(per) < 2:
        raise ValueError(f"{path}: needs the poses of at least 2 robots, found {len(per)}")
    robots = sorted(per, key=lambda n: (len(n), n))
    rows = {n: np.array(sorted((t, *p) for t, p in per[n].items()), dtype=float) for n in robots}
    try:
        times, poses, dropped, step = align_poses(rows)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    if not len(times):
        raise ValueError(f"{path}: no instant at which every robot's pose is known")
    first = next(iter(rows.values()))
    if notes is not None and not (len(times) == len(first) and np.array_equal(times, first[:, 0])):
        notes.append(
            f"poses at different instants per robot (camera times): resampled every {step:.3f} s"
            + (f"; {dropped} instants inside gaps longer than {1.5 * step:.3f} s left out" if dropped else "")
        )
    if sources != {"sim"}:  # wall-clock stamps (tracker, receive times): seconds since the first instant
        if notes is not None:
            notes.append(f"times in seconds since the first instant, {_utc(times[0])}")
        times = times - times[0]
    return robots, times, poses


def _utc(t: float) -> str:
    from datetime import datetime, timezone

    return datetime.fromtimestamp(t, timezone.utc).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + " UTC"


HOLE = 1.0  # [s] (and at least 5 pose periods) without a pose sample: a hole in the recording, said


def recording_gaps(path: Path, times: NDArray, recover: bool = False) -> tuple[int, float, list[str]]:
    """What the recording lost: (sequence gaps the recorder counted over every channel, the longest hole without
    poses [s], one line each to say). The gaps come from the recorder's own stats (``recorder-stats``: messages
    that never reached it, per channel); the hole from the poses' instants."""
    stats = read_metadata(path, recover=recover).get(STATS, {})
    per = {}
    for topic, text in stats.items():
        try:
            per[topic] = int(json.loads(text).get("gaps", 0))
        except (ValueError, AttributeError, TypeError):
            continue
    gaps = sum(per.values())
    lines = []
    if gaps:
        worst = max(per, key=per.__getitem__)
        lines.append(f"recording gaps: {gaps} messages never reached the recorder (sequence gaps) on "
                     f"{sum(1 for v in per.values() if v)} of {len(per)} channels; most on {worst}: {per[worst]}")  # fmt: skip
    elif not stats:
        lines.append("recording gaps: unknown (no recorder-stats in the file: a recovered or foreign recording)")
    hole, at = 0.0, 0.0
    if times.size > 2:
        d = np.diff(times)
        k = int(np.argmax(d))
        if d[k] > max(HOLE, 5 * float(np.median(d))):
            hole, at = float(d[k]), float(times[k])
            lines.append(f"recording hole: no pose for {hole:.1f} s (from {at:.2f} s to {at + hole:.2f} s)")
    return gaps, hole, lines


def analyze_file(path: Path, out: Path, recover: bool = False) -> str:
    from services.offline.plots import plot_rmse, plot_trajectories
    from services.offline.results import write_rmse_csv

    notes: list[str] = []
    robots, times, poses = poses_from_recording(path, recover, notes)
    meta = read_metadata(path, recover=recover).get(MANIFEST, {})
    label = meta.get("controllers", "recorded")
    try:  # the arena of the recorded scenario, if the recording says (a tracked run may not)
        arena = decode_scenario(meta["scenario_toml"], f"{path} manifest").world.arena
    except (KeyError, ScenarioError):
        arena = float(np.ptp(poses[..., :2])) or 1.0
    rmse = pairwise_rmse(poses)
    gaps, hole, gap_lines = recording_gaps(path, times, recover)
    notes += gap_lines
    out.mkdir(parents=True, exist_ok=True)
    write_rmse_csv(out / "rmse.csv", times, {label: rmse[None]})
    t_conv = time_below(rmse, times)
    conv = f"{t_conv:.2f} s" if np.isfinite(t_conv) else "never"
    plot_rmse(times, {label: rmse[None]}, out / "rmse.png", title=f"{path.name}: RMSE")
    plot_trajectories({label: poses}, out / "trajectories.png", arena, title=f"{path.name}: paths")
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["robots", "samples", "t_start", "t_end", "rmse_start", "rmse_end", "t_below_0.2m", "sequence_gaps", "longest_hole_s"])
        w.writerow([len(robots), len(times), f"{times[0]:.3f}", f"{times[-1]:.3f}", f"{rmse[0]:.6f}", f"{rmse[-1]:.6f}", conv, gaps, f"{hole:.3f}"])
    return (
        f"{path}: {len(robots)} robots ({', '.join(robots)}), {len(times)} pose samples from {times[0]:.2f} to {times[-1]:.2f} s\n"
        + "".join(f"{n}\n" for n in notes)
        + f"RMSE {rmse[0]:.3f} -> {rmse[-1]:.3f} m; below {CONVERGED_RMSE:g} m {'at ' + conv if np.isfinite(t_conv) else 'never'}\n"
        f"wrote {out / 'rmse.csv'}, {out / 'summary.csv'}, {out / 'rmse.png'}, {out / 'trajectories.png'}"
    )
