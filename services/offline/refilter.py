"""``swarm refilter``: what would another filter have done with exactly these observations?

Runs the agent core offline over each robot's recorded readings and odometry, for every variant
(controller x particle count) side by side, and reports each variant's estimate error against the
recorded ground-truth poses and how its commands differ from the recorded ones. Nothing is sent
anywhere: the robots' recorded motion stays as it was (the counterfactual is the estimate and
command, not a new trajectory).
"""

from __future__ import annotations

import csv
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import msgspec
import numpy as np
from numpy.typing import NDArray

from agents.core.range_bearing import relative_position
from agents.neighbors import Neighbors
from agents.settings import AgentSettings
from schemas.messages import Reading
from services.config.scenario import Scenario, decode_scenario
from services.record.mcap_io import MANIFEST, read_metadata, read_records


@dataclass
class Recording:
    robots: list[str]
    odom: dict[str, list[dict]]  # per robot, in time order
    obs: dict[str, dict[float, list[Reading]]]  # per robot: t -> readings
    cmd: dict[str, dict[int, tuple[float, float]]]  # per robot: tick -> (u, omega)
    pose: dict[str, dict[float, tuple[float, float, float]]]  # per robot: t -> pose
    scenario: Scenario
    invalid: int = 0  # recorded readings that are not valid readings today (a foreign or older file): skipped


def load_recording(path: Path) -> Recording:
    odom: dict[str, list[dict]] = {}
    obs: dict[str, dict[float, list[Reading]]] = {}
    cmd: dict[str, dict[int, tuple[float, float]]] = {}
    pose: dict[str, dict[float, tuple[float, float, float]]] = {}
    invalid = 0
    for r in read_records(path):
        d = r.data
        if r.schema == "swarm.Odometry":
            odom.setdefault(d["robot"], []).append(d)
        elif r.schema == "swarm.RangeBearing":
            readings = []
            for x in d.get("readings", []):
                try:
                    readings.append(msgspec.convert(x, Reading))
                except msgspec.ValidationError:
                    invalid += 1
            obs.setdefault(d["robot"], {}).setdefault(float(d["t"]), []).extend(readings)
        elif r.schema == "swarm.Twist" and d.get("tick") is not None:
            cmd.setdefault(d["robot"], {})[int(d["tick"])] = (d["u"], d["omega"])
        elif r.schema == "swarm.Pose":
            pose.setdefault(d["robot"], {})[float(d["t"])] = (d["x"], d["y"], d["theta"])
    if not odom:
        raise ValueError(f"{path}: no odometry recorded, nothing to filter")
    text = read_metadata(path).get(MANIFEST, {}).get("scenario_toml")
    scn = decode_scenario(text, f"{path} manifest") if text else Scenario()
    robots = sorted(odom, key=lambda n: (len(n), n))
    for v in odom.values():
        v.sort(key=lambda d: d["t"])
    return Recording(robots, odom, obs, cmd, pose, scn, invalid)


@dataclass
class VariantResult:
    name: str
    times: NDArray  # (T,)
    error: NDArray  # (T,) mean estimate error over robots and neighbours [m], NaN before any estimate
    du: NDArray  # (T,) RMS over robots of u - recorded u [m/s] (NaN where nothing recorded)
    dw: NDArray  # (T,) same for omega [rad/s]


def run_variant(rec: Recording, controller: str, particles: int, seed: int) -> VariantResult:
    scn = rec.scenario
    names = rec.robots
    times = np.array([d["t"] for d in rec.odom[names[0]]])
    err = np.full((len(times), len(names)), np.nan)
    du = np.full((len(times), len(names)), np.nan)
    dw = np.full((len(times), len(names)), np.nan)
    # the live agents' wiring: the scenario's graph when the robots are the scenario's, else neighbours as first seen
    graph = set(names) <= set(scn.robot_names())
    for i, r in enumerate(names):
        live = AgentSettings.from_scenario(scn, r, controller=controller, seed=seed, graph=graph)
        cfg = replace(live.agent, particles=particles)
        neighbors = Neighbors(r, cfg, live.neighbors, live.formation_distance)
        core, rng = neighbors.core, live.generator  # the live agent's own stream
        for k, od in enumerate(rec.odom[r][: len(times)]):
            t = float(od["t"])
            o = neighbors.observations(rec.obs.get(r, {}).get(t, []))
            out = core.step(t, np.array([[od["x"], od["y"], od["theta"]]]), o, rng, want_belief=core.n_slots > 0)
            me = rec.pose.get(r, {}).get(t)
            if out.belief is not None and me is not None:
                es = []
                for nb, slot in neighbors.slots.items():
                    other = rec.pose.get(nb, {}).get(t)
                    if other is None or not out.belief.valid[0, slot]:
                        continue
                    truth = np.array(relative_position(np.array(me), np.array(other)))
                    es.append(float(np.linalg.norm(out.belief.mean[0, slot] - truth)))
                if es:
                    err[k, i] = np.mean(es)
            tick = od.get("tick")
            recorded = rec.cmd.get(r, {}).get(int(od["seq"]) if tick is None else int(tick))
            if recorded is not None:
                du[k, i] = out.u[0] - recorded[0]
                dw[k, i] = out.omega[0] - recorded[1]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: no estimate yet at that instant
        return VariantResult(
            f"{controller}/{particles}" if controller == "bayesian" else controller,
            times,
            np.nanmean(err, axis=1),
            np.sqrt(np.nanmean(du**2, axis=1)),
            np.sqrt(np.nanmean(dw**2, axis=1)),
        )


def refilter(path: Path, controllers: list[str], particles: list[int], out: Path, seed: int | None = None) -> str:
    from services.offline.plots import plot_refilter

    rec = load_recording(path)
    seed = rec.scenario.seed if seed is None else seed
    variants = []
    for c in controllers:
        for p in particles if c == "bayesian" else [particles[0]]:
            variants.append(run_variant(rec, c, p, seed))
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "refilter.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["variant", "mean_error_m", "median_error_m", "error_last_10s_m", "rms_du_mps", "rms_domega_radps"])
        rows = []
        for v in variants:
            late = v.times >= v.times[-1] - 10.0
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                row = [v.name, np.nanmean(v.error), np.nanmedian(v.error), np.nanmean(v.error[late]), np.sqrt(np.nanmean(v.du**2)), np.sqrt(np.nanmean(v.dw**2))]
            rows.append(row)
            w.writerow([row[0]] + [f"{x:.6f}" for x in row[1:]])
    plot_refilter({v.name: (v.times, v.error, v.du) for v in variants}, out / "refilter.png", title=f"{path.name}: the same readings through other filters")
    skipped = f" ({rec.invalid} invalid readings skipped)" if rec.invalid else ""
    lines = [f"{path}: {len(rec.robots)} robots, {len(variants[0].times)} steps{skipped}; estimate error vs the recorded poses:"]
    lines.append(f"{'variant':16s} {'mean err':>9s} {'median':>8s} {'last 10 s':>9s} {'RMS du':>8s} {'RMS dw':>8s}")
    for r in rows:
        lines.append(f"{r[0]:16s} {r[1]:9.3f} {r[2]:8.3f} {r[3]:9.3f} {r[4]:8.4f} {r[5]:8.4f}")
    lines.append(f"wrote {out / 'refilter.csv'}, {out / 'refilter.png'}")
    return "\n".join(lines)
