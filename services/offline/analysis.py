"""``swarm analyze``: the paper's metric from a recording's ground-truth poses."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from agents.core.world import CONVERGED_RMSE, pairwise_rmse, time_below
from services.config.scenario import ScenarioError, decode_scenario
from services.record.mcap_io import MANIFEST, read_metadata, read_records


def poses_from_recording(path: Path, recover: bool = False) -> tuple[list[str], NDArray, NDArray]:
    """(robots, times (T,), poses (T, N, 3)) at the instants every robot's pose was recorded."""
    per: dict[str, dict[float, tuple[float, float, float]]] = {}
    for r in read_records(path, recover=recover):
        if not r.topic.endswith("/pose") or not r.schema.endswith("Pose"):
            continue
        d = r.data
        per.setdefault(d["robot"], {})[float(d["t"])] = (d["x"], d["y"], d["theta"])
    if len(per) < 2:
        raise ValueError(f"{path}: needs the poses of at least 2 robots, found {len(per)}")
    robots = sorted(per, key=lambda n: (len(n), n))
    common = sorted(set.intersection(*(set(v) for v in per.values())))
    if not common:
        raise ValueError(f"{path}: the robots' poses share no time stamp (tracker poses are not aligned yet)")
    poses = np.array([[per[n][t] for n in robots] for t in common], dtype=float)
    return robots, np.array(common), poses


def analyze_file(path: Path, out: Path, recover: bool = False) -> str:
    from services.offline.plots import plot_rmse, plot_trajectories
    from services.offline.results import write_rmse_csv

    robots, times, poses = poses_from_recording(path, recover)
    meta = read_metadata(path, recover=recover).get(MANIFEST, {})
    label = meta.get("controllers", "recorded")
    try:  # the arena of the recorded scenario, if the recording says (a tracked run may not)
        arena = decode_scenario(meta["scenario_toml"], f"{path} manifest").world.arena
    except (KeyError, ScenarioError):
        arena = float(np.ptp(poses[..., :2])) or 1.0
    rmse = pairwise_rmse(poses)
    out.mkdir(parents=True, exist_ok=True)
    write_rmse_csv(out / "rmse.csv", times, {label: rmse[None]})
    t_conv = time_below(rmse, times)
    conv = f"{t_conv:.2f} s" if np.isfinite(t_conv) else "never"
    plot_rmse(times, {label: rmse[None]}, out / "rmse.png", title=f"{path.name}: RMSE")
    plot_trajectories({label: poses}, out / "trajectories.png", arena, title=f"{path.name}: paths")
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["robots", "samples", "t_start", "t_end", "rmse_start", "rmse_end", "t_below_0.2m"])
        w.writerow([len(robots), len(times), f"{times[0]:.3f}", f"{times[-1]:.3f}", f"{rmse[0]:.6f}", f"{rmse[-1]:.6f}", conv])
    return (
        f"{path}: {len(robots)} robots ({', '.join(robots)}), {len(times)} pose samples from {times[0]:.2f} to {times[-1]:.2f} s\n"
        f"RMSE {rmse[0]:.3f} -> {rmse[-1]:.3f} m; below {CONVERGED_RMSE:g} m {'at ' + conv if np.isfinite(t_conv) else 'never'}\n"
        f"wrote {out / 'rmse.csv'}, {out / 'summary.csv'}, {out / 'rmse.png'}, {out / 'trajectories.png'}"
    )
