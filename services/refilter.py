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
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from agents.core.agent_step import AgentCore
from agents.core.belief import Observations
from agents.core.range_bearing import relative_position
from agents.core.seeding import agent_generator, robot_index_from_name

from .mcap_io import MANIFEST, read_metadata, read_records
from .scenario import Scenario, decode_scenario


@dataclass
class Recording:
    robots: list[str]
    odom: dict[str, list[dict]]  # per robot, in time order
    obs: dict[str, dict[float, list[dict]]]  # per robot: t -> readings
    cmd: dict[str, dict[int, tuple[float, float]]]  # per robot: tick -> (u, omega)
    pose: dict[str, dict[float, tuple[float, float, float]]]  # per robot: t -> pose
    scenario: Scenario


def load_recording(path: Path) -> Recording:
    odom: dict[str, list[dict]] = {}
    obs: dict[str, dict[float, list[dict]]] = {}
    cmd: dict[str, dict[int, tuple[float, float]]] = {}
    pose: dict[str, dict[float, tuple[float, float, float]]] = {}
    for r in read_records(path):
        d = r.data
        if r.schema == "swarm.Odometry":
            odom.setdefault(d["robot"], []).append(d)
        elif r.schema == "swarm.RangeBearing":
            obs.setdefault(d["robot"], {}).setdefault(float(d["t"]), []).extend(d.get("readings", []))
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
    return Recording(robots, odom, obs, cmd, pose, scn)


@dataclass
class VariantResult:
    name: str
    times: NDArray  # (T,)
    error: NDArray  # (T,) mean estimate error over robots and neighbours [m], NaN before any estimate
    du: NDArray  # (T,) RMS over robots of u - recorded u [m/s] (NaN where nothing recorded)
    dw: NDArray  # (T,) same for omega [rad/s]


def run_variant(rec: Recording, controller: str, particles: int, seed: int) -> VariantResult:
    scn = rec.scenario
    cfg = scn.agent_config(controller)
    from dataclasses import replace

    cfg = replace(cfg, particles=particles)
    names = rec.robots
    times = np.array([d["t"] for d in rec.odom[names[0]]])
    err = np.full((len(times), len(names)), np.nan)
    du = np.full((len(times), len(names)), np.nan)
    dw = np.full((len(times), len(names)), np.nan)
    c = scn.controller_index(controller)
    scenario_names = scn.robot_names()
    adjacency = scn.world_config().adjacency if set(names) <= set(scenario_names) else None
    for i, r in enumerate(names):
        # the live agent's slot order: the scenario's graph when the robots are the scenario's, else first seen
        order = [scenario_names[j] for j in np.flatnonzero(adjacency[scenario_names.index(r)])] if adjacency is not None else []
        slots: dict[str, int] = {n: k for k, n in enumerate(order)}
        core = AgentCore(cfg, np.ones((1, len(order)), bool))
        index = scenario_names.index(r) if adjacency is not None else robot_index_from_name(r)
        rng = agent_generator(seed, 0, c, index)  # the live agent's own stream
        for k, od in enumerate(rec.odom[r]):
            t = float(od["t"])
            readings = rec.obs.get(r, {}).get(t, [])
            ks, zs = [], []
            for rd in readings:
                if rd["neighbor"] not in slots:
                    slots[rd["neighbor"]] = core.n_slots
                    core.add_slots(1)
                ks.append(slots[rd["neighbor"]])
                zs.append((rd["range"], rd["bearing"]))
            o = Observations(np.zeros(len(ks), np.intp), np.array(ks, np.intp), np.array(zs, float).reshape(-1, 2))
            if k >= len(times):
                break
            out = core.step(t, np.array([[od["x"], od["y"], od["theta"]]]), o, rng, want_belief=core.n_slots > 0)
            me = rec.pose.get(r, {}).get(t)
            if out.belief is not None and me is not None:
                es = []
                for nb, s in slots.items():
                    other = rec.pose.get(nb, {}).get(t)
                    if other is None or not out.belief.valid[0, s]:
                        continue
                    truth = np.array(relative_position(np.array(me), np.array(other)))
                    es.append(float(np.linalg.norm(out.belief.mean[0, s] - truth)))
                if es:
                    err[k, i] = np.mean(es)
            recorded = rec.cmd.get(r, {}).get(int(od["seq"]))  # lockstep: tick k answers the k-th odometry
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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec = load_recording(path)
    seed = rec.scenario.seed if seed is None else seed
    variants = []
    for c in controllers:
        for p in particles if c == "bayesian" else [particles[0]]:
            variants.append(run_variant(rec, c, p, seed))
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "refilter.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["variant", "mean_error_m", "median_error_m", "error_60s_window_m", "rms_du_mps", "rms_domega_radps"])
        rows = []
        for v in variants:
            late = v.times >= v.times[-1] - 10.0
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                row = [v.name, np.nanmean(v.error), np.nanmedian(v.error), np.nanmean(v.error[late]), np.sqrt(np.nanmean(v.du**2)), np.sqrt(np.nanmean(v.dw**2))]
            rows.append(row)
            w.writerow([row[0]] + [f"{x:.6f}" for x in row[1:]])
    fig, axes = plt.subplots(2, 1, figsize=(7, 6), dpi=110, sharex=True)
    for v in variants:
        axes[0].plot(v.times, v.error, label=v.name, lw=1.2)
        axes[1].plot(v.times, v.du, label=v.name, lw=1.0)
    axes[0].set_ylabel("estimate error [m]")
    axes[1].set_ylabel("RMS u - recorded u [m/s]")
    axes[1].set_xlabel("time [s]")
    for a in axes:
        a.grid(alpha=0.3)
        a.legend()
    fig.suptitle(f"{path.name}: the same readings through other filters")
    fig.tight_layout()
    fig.savefig(out / "refilter.png")
    plt.close(fig)
    lines = [f"{path}: {len(rec.robots)} robots, {len(variants[0].times)} steps; estimate error vs the recorded poses:"]
    lines.append(f"{'variant':16s} {'mean err':>9s} {'median':>8s} {'last 10 s':>9s} {'RMS du':>8s} {'RMS dw':>8s}")
    for r in rows:
        lines.append(f"{r[0]:16s} {r[1]:9.3f} {r[2]:8.3f} {r[3]:9.3f} {r[4]:8.4f} {r[5]:8.4f}")
    lines.append(f"wrote {out / 'refilter.csv'}, {out / 'refilter.png'}")
    return "\n".join(lines)
