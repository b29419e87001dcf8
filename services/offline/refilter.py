"""``swarm refilter``: what would another filter have done with exactly these observations?

Runs the agent core offline over each robot's recorded readings and odometry, for every variant
(controller x particle count) side by side, and reports each variant's estimate error against the
recorded ground-truth poses and how its commands differ from the recorded ones. Nothing is sent
anywhere: the robots' recorded motion stays as it was (the counterfactual is the estimate and
command, not a new trajectory).

Two time bases. A simulated run stamps a robot's odometry, readings and pose with one world time, so
a step is an odometry message and its readings and truth are the messages with the same ``t``
(the ``shared`` base). A tracked or mixed run (``swarm lab``) does not: real robots' odometry carries
the gateway's Unix time, readings ``swarm sense``'s, poses the camera's or the simulator's own clock
from 0. There the recorder's receive times are the one clock (the ``receive`` base): a robot's steps
are its odometry messages in receive order, a step's readings those received since the previous
step, the truth poses are interpolated at the step's receive time (:func:`poses_at`) and a step
whose truth is unknown is left out of the error and counted.
"""

from __future__ import annotations

import csv
import warnings
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path

import msgspec
import numpy as np
from numpy.typing import NDArray

from agents.core.range_bearing import relative_position
from agents.neighbors import Neighbors
from agents.settings import AgentSettings
from schemas.messages import Reading
from services.config.scenario import Scenario, decode_scenario
from services.offline.analysis import poses_at
from services.record.mcap_io import MANIFEST, bus_messages, read_metadata, say_rejected


SHARED = "shared"  # the messages' own time stamps, shared by a robot's odometry, readings and pose (the simulator's)
RECEIVE = "receive"  # the recorder's receive times (Record.log_time): the one clock of a tracked or mixed run
TIME_BASES = (SHARED, RECEIVE)
LINED_UP = 0.5  # the shared base needs at least this fraction of a robot's stamps to match (lost messages aside)


@dataclass
class Step:
    """One robot's step as :func:`run_variant` replays it."""

    t: float  # the core's time [s], increasing along a robot's steps
    odom: tuple[float, float, float]  # the odometry pose: x [m], y [m], theta [rad] (odometry frame)
    readings: list[Reading]  # the step's readings
    truth: tuple[float, float, float] | None  # the robot's own true pose (arena frame) at t, None if unknown
    others: dict[str, tuple[float, float, float]]  # the other robots' true poses at t, only the known ones
    cmd: tuple[float, float] | None  # the recorded command answering this step: u [m/s], omega [rad/s]
    row: int  # the step's row on the result's time axis (Timeline.times)


@dataclass
class Timeline:
    """Every robot's steps on one time axis."""

    base: str  # SHARED or RECEIVE
    reason: str  # why that base, for the output
    times: NDArray  # (T,) the result axis [s]: the first robot's stamps (shared) or bins since the first odometry (receive)
    steps: dict[str, list[Step]]
    unused_readings: int = 0  # receive base: readings messages received after a robot's last odometry
    row_width: float = 0.0  # receive base: the axis' bin width [s] (the slowest robot's median odometry interval)


@dataclass
class Recording:
    robots: list[str]
    odom: dict[str, list[dict]]  # per robot, in time order
    obs: dict[str, dict[float, list[Reading]]]  # per robot: t -> readings
    cmd: dict[str, dict[int, tuple[float, float]]]  # per robot: tick -> (u, omega)
    pose: dict[str, dict[float, tuple[float, float, float]]]  # per robot: t -> pose
    scenario: Scenario
    invalid: int = 0  # recorded messages that are not valid messages today (mcap_io.bus_messages): left out
    # the same messages with their receive times (log_time [ns]), sorted by receive time
    odom_rx: dict[str, list[tuple[int, dict]]] = field(default_factory=dict)
    obs_rx: dict[str, list[tuple[int, list[Reading]]]] = field(default_factory=dict)
    cmd_rx: dict[str, list[tuple[int, float, float]]] = field(default_factory=dict)  # every twist: (log_time, u, omega)
    pose_rx: dict[str, dict[int, tuple[float, float, float]]] = field(default_factory=dict)
    sources: set[str] = field(default_factory=set)  # the poses' sources ("sim", "tracker", "replay")
    timeline: Timeline | None = None
    rejected: Counter[str] = field(default_factory=Counter)  # why they were left out, by reason


def load_recording(path: Path, time_base: str | None = None) -> Recording:
    """A recording's odometry, readings, commands and poses, and its steps (:class:`Timeline`).

    time_base: SHARED, RECEIVE or None to decide from the recording (:func:`choose_time_base`).
    """
    odom: dict[str, list[dict]] = {}
    obs: dict[str, dict[float, list[Reading]]] = {}
    cmd: dict[str, dict[int, tuple[float, float]]] = {}
    pose: dict[str, dict[float, tuple[float, float, float]]] = {}
    odom_rx: dict[str, list[tuple[int, dict]]] = {}
    obs_rx: dict[str, list[tuple[int, list[Reading]]]] = {}
    cmd_rx: dict[str, list[tuple[int, float, float]]] = {}
    pose_rx: dict[str, dict[int, tuple[float, float, float]]] = {}
    sources: set[str] = set()
    rejected: Counter[str] = Counter()
    for r, _, d in bus_messages(path, rejected, kinds={"odom", "obs", "cmd_vel", "pose"}, progress="reading"):
        if r.schema == "swarm.Odometry":
            odom.setdefault(d["robot"], []).append(d)
            odom_rx.setdefault(d["robot"], []).append((r.log_time, d))
        elif r.schema == "swarm.RangeBearing":
            readings = []
            for x in d["readings"]:
                readings.append(msgspec.convert(x, Reading))
            obs.setdefault(d["robot"], {}).setdefault(float(d["t"]), []).extend(readings)
            obs_rx.setdefault(d["robot"], []).append((r.log_time, readings))
        elif r.schema == "swarm.Twist":
            if d.get("tick") is not None:
                cmd.setdefault(d["robot"], {})[int(d["tick"])] = (d["u"], d["omega"])
            cmd_rx.setdefault(d["robot"], []).append((r.log_time, d["u"], d["omega"]))
        elif r.schema == "swarm.Pose":
            pose.setdefault(d["robot"], {})[float(d["t"])] = (d["x"], d["y"], d["theta"])
            pose_rx.setdefault(d["robot"], {})[r.log_time] = (d["x"], d["y"], d["theta"])
            sources.add(d["source"])
    invalid = sum(rejected.values())
    if not odom:
        raise ValueError(f"{path}: no odometry recorded, nothing to filter")
    text = read_metadata(path).get(MANIFEST, {}).get("scenario_toml")
    scn = decode_scenario(text, f"{path} manifest") if text else Scenario()
    robots = sorted(odom, key=lambda n: (len(n), n))
    for v in odom.values():
        v.sort(key=lambda d: d["t"])
    for rx in (odom_rx, obs_rx, cmd_rx):
        for w in rx.values():
            w.sort(key=lambda m: m[0])  # stable: file order among equal receive times
    rec = Recording(robots, odom, obs, cmd, pose, scn, invalid, odom_rx, obs_rx, cmd_rx, pose_rx, sources, rejected=rejected)
    if time_base is None:
        time_base, reason = choose_time_base(rec)
    elif time_base in TIME_BASES:
        reason = "as asked"
    else:
        raise ValueError(f"time base must be one of {', '.join(TIME_BASES)}, got {time_base!r}")
    rec.timeline = _shared_timeline(rec, reason) if time_base == SHARED else _receive_timeline(rec, reason)
    return rec


def choose_time_base(rec: Recording) -> tuple[str, str]:
    """(SHARED or RECEIVE, why): whether a robot's odometry, readings and pose share their stamps.

    Lockstep odometry (every message has a tick) is the simulator's: shared. Poses from anything but the
    simulator (a tracker's camera times) are another clock than odometry's: receive. Otherwise the stamps
    are checked: each robot's odometry stamps must be among its pose stamps and its readings' among its
    odometry stamps (at least ``LINED_UP`` of them), else receive (a real-time simulator with ``swarm sense``
    readings stamped with the wall clock).
    """
    if all(d.get("tick") is not None for v in rec.odom.values() for d in v):
        return SHARED, "lockstep ticks"
    if rec.sources - {"sim"}:
        return RECEIVE, f"odometry without lockstep ticks, poses from {', '.join(sorted(rec.sources))}"
    for r in rec.robots:
        stamps = {float(d["t"]) for d in rec.odom[r]}
        for what, theirs, ours in (
            ("odometry", stamps, set(rec.pose.get(r, {}))),
            ("readings", set(rec.obs.get(r, {})), stamps),
        ):
            if theirs and ours and len(theirs & ours) < LINED_UP * len(theirs):
                return RECEIVE, f"{r}'s {what} stamps do not line up with its {'poses' if what == 'odometry' else 'odometry'}"
    return SHARED, "the simulator's stamps line up"


def _shared_timeline(rec: Recording, reason: str) -> Timeline:
    """Steps on the messages' own stamps: the first robot's odometry times are the axis, a step's readings,
    truth and command those with its stamp (tick, or sequence number in real time)."""
    names = rec.robots
    times = np.array([d["t"] for d in rec.odom[names[0]]])
    steps: dict[str, list[Step]] = {}
    for r in names:
        steps[r] = []
        for k, od in enumerate(rec.odom[r][: len(times)]):
            t = float(od["t"])
            tick = od.get("tick")
            steps[r].append(
                Step(
                    t=t,
                    odom=(od["x"], od["y"], od["theta"]),
                    readings=rec.obs.get(r, {}).get(t, []),
                    truth=rec.pose.get(r, {}).get(t),
                    others={nb: p[t] for nb, p in rec.pose.items() if nb != r and t in p},
                    cmd=rec.cmd.get(r, {}).get(int(od["seq"]) if tick is None else int(tick)),
                    row=k,
                )
            )
    return Timeline(SHARED, reason, times, steps)


def _period(times: NDArray) -> float:
    """The median interval of sorted times (M,) [s]; 0 with fewer than 2."""
    return float(np.median(np.diff(times))) if times.size > 1 else 0.0


def _receive_timeline(rec: Recording, reason: str) -> Timeline:
    """Steps on the recorder's receive times, in seconds since the first odometry message received.

    A robot's steps are its odometry messages in receive order; a step's readings the robot's readings
    messages received after its previous step, up to and including this one; the truth poses are every
    robot's receive-time poses interpolated at the step's time (:func:`poses_at`, gaps longer than 1.5
    of that robot's median pose interval unknown); the recorded command is the robot's first twist
    received after the step, within one median odometry interval. The result axis: bins of the slowest
    robot's median odometry interval.
    """
    t0 = min(v[0][0] for v in rec.odom_rx.values())  # [ns]
    # poses as (t [s since t0], x, y, theta) rows; relative seconds keep full precision (Unix ns are ~1.8e18)
    rows = {
        n: np.array(sorted(((lt - t0) * 1e-9, *p) for lt, p in v.items()), dtype=float).reshape(-1, 4)
        for n, v in rec.pose_rx.items()
    }
    # per robot: the tracker's camera (~30 Hz) and the simulator (~15.6 Hz) publish at different rates
    gaps = {n: 1.5 * _period(v[:, 0]) for n, v in rows.items()}
    periods = {r: _period((np.array([lt for lt, _ in rec.odom_rx[r]], dtype=np.int64) - t0) * 1e-9) for r in rec.robots}
    width = max(periods.values()) or 1.0  # one odometry message each (a single message: one bin)
    steps: dict[str, list[Step]] = {}
    unused = 0
    t_max = 0.0
    for r in rec.robots:
        lt = np.array([m[0] for m in rec.odom_rx[r]], dtype=np.int64)
        t = (lt - t0) * 1e-9
        t_max = max(t_max, float(t[-1]))
        obs = rec.obs_rx.get(r, [])
        obs_lt = np.array([m[0] for m in obs], dtype=np.int64)
        upto = np.searchsorted(obs_lt, lt, side="right")  # readings messages received up to each step
        unused += len(obs) - int(upto[-1])
        truth = {n: poses_at(v, t, gaps[n]) for n, v in rows.items()}
        cmds = rec.cmd_rx.get(r, [])
        cmd_lt = np.array([m[0] for m in cmds], dtype=np.int64)
        nxt = np.searchsorted(cmd_lt, lt, side="right")  # the first twist received after each step
        steps[r] = []
        for k, (_, od) in enumerate(rec.odom_rx[r]):
            lo = int(upto[k - 1]) if k else 0
            known = {n: tuple(float(x) for x in p[k]) for n, (p, ok) in truth.items() if ok[k]}
            j = int(nxt[k])
            answered = j < len(cmds) and (cmd_lt[j] - lt[k]) * 1e-9 <= periods[r]
            steps[r].append(
                Step(
                    t=float(t[k]),
                    odom=(od["x"], od["y"], od["theta"]),
                    readings=[x for _, rd in obs[lo : int(upto[k])] for x in rd],
                    truth=known.pop(r, None),
                    others=known,
                    cmd=(cmds[j][1], cmds[j][2]) if answered else None,
                    row=int(t[k] // width),
                )
            )
    times = width * np.arange(int(t_max // width) + 1)
    return Timeline(RECEIVE, reason, times, steps, unused, width)


@dataclass
class VariantResult:
    name: str
    times: NDArray  # (T,)
    error: NDArray  # (T,) mean estimate error over robots and neighbours [m], NaN before any estimate
    du: NDArray  # (T,) RMS over robots of u - recorded u [m/s] (NaN where nothing recorded)
    dw: NDArray  # (T,) same for omega [rad/s]
    no_truth: int = 0  # steps at which the robot's or a neighbour's true pose is unknown
    steps: dict[str, int] = field(default_factory=dict)  # steps per robot


def run_variant(rec: Recording, controller: str, particles: int, seed: int) -> VariantResult:
    """One variant over every robot's steps (:attr:`Recording.timeline`).

    On the shared base a neighbour whose pose is unknown at a step is left out of that step's error;
    on the receive base the whole step is (its truth is interpolated: a step half-known is not trusted).
    Several steps of a robot on one row of the axis (receive base) are averaged: error as a mean,
    du and dw as an RMS, so that every robot weighs the same whatever its odometry rate.
    """
    scn = rec.scenario
    names = rec.robots
    tl = rec.timeline if rec.timeline is not None else _shared_timeline(rec, "")
    strict = tl.base == RECEIVE
    times = tl.times
    err = np.full((len(times), len(names)), np.nan)
    du = np.full((len(times), len(names)), np.nan)
    dw = np.full((len(times), len(names)), np.nan)
    no_truth = 0
    # the live agents' wiring: the scenario's graph when the robots are the scenario's, else neighbours as first seen
    graph = set(names) <= set(scn.robot_names())
    for i, r in enumerate(names):
        live = AgentSettings.from_scenario(scn, r, controller=controller, seed=seed, graph=graph)
        cfg = replace(live.agent, particles=particles)
        neighbors = Neighbors(r, cfg, live.neighbors, live.formation_distance)
        core, rng = neighbors.core, live.generator  # the live agent's own stream
        steps = tl.steps[r]
        e, a, b = (np.full(len(steps), np.nan) for _ in range(3))
        for k, st in enumerate(steps):
            o = neighbors.observations(st.readings)
            out = core.step(st.t, np.array([st.odom]), o, rng, want_belief=core.n_slots > 0)
            me = st.truth
            if me is None or any(nb not in st.others for nb in neighbors.slots):
                no_truth += 1
                if strict:
                    me = None
            if out.belief is not None and me is not None:
                es = []
                for nb, slot in neighbors.slots.items():
                    other = st.others.get(nb)
                    if other is None or not out.belief.valid[0, slot]:
                        continue
                    truth = np.array(relative_position(np.array(me), np.array(other)))
                    es.append(float(np.linalg.norm(out.belief.mean[0, slot] - truth)))
                if es:
                    e[k] = np.mean(es)
            if st.cmd is not None:
                a[k] = out.u[0] - st.cmd[0]
                b[k] = out.omega[0] - st.cmd[1]
        rows = np.array([st.row for st in steps], dtype=np.intp)
        if not strict:  # one step per row: the values as they are
            err[rows, i], du[rows, i], dw[rows, i] = e, a, b
        else:
            err[:, i] = _row_mean(rows, e, len(times))
            du[:, i] = np.sqrt(_row_mean(rows, a**2, len(times)))
            dw[:, i] = np.sqrt(_row_mean(rows, b**2, len(times)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: no estimate yet at that instant
        return VariantResult(
            f"{controller}/{particles}" if controller == "bayesian" else controller,
            times,
            np.nanmean(err, axis=1),
            np.sqrt(np.nanmean(du**2, axis=1)),
            np.sqrt(np.nanmean(dw**2, axis=1)),
            no_truth,
            {r: len(tl.steps[r]) for r in names},
        )


def _row_mean(rows: NDArray, values: NDArray, n: int) -> NDArray:
    """The mean (n,) of the finite ``values`` (K,) on each row ``rows`` (K,) of an axis of n; NaN on a row without any."""
    ok = np.isfinite(values)
    total = np.bincount(rows[ok], values[ok], minlength=n)
    count = np.bincount(rows[ok], minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def refilter(path: Path, controllers: list[str], particles: list[int], out: Path, seed: int | None = None, time_base: str | None = None) -> str:
    """Every variant over a recording; writes ``out``/refilter.csv and refilter.png, returns the report.

    time_base: SHARED, RECEIVE or None to decide from the recording (:func:`choose_time_base`).
    """
    from services.offline.plots import plot_refilter

    rec = load_recording(path, time_base)
    assert rec.timeline is not None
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
    skipped = f" ({say_rejected(rec.rejected)})" if rec.invalid else ""
    tl, v0 = rec.timeline, variants[0]
    total = sum(v0.steps.values())
    if tl.base == SHARED:
        lines = [f"{path}: {len(rec.robots)} robots, {len(v0.times)} steps{skipped}; estimate error vs the recorded poses:"]
        lines.append(f"time base: the messages' own stamps ({tl.reason}); {v0.no_truth} of {total} steps without every truth pose (the unknown ones left out)")
    else:
        per = ", ".join(f"{r} {n}" for r, n in v0.steps.items())
        lines = [f"{path}: {len(rec.robots)} robots, {total} steps ({per}){skipped}; estimate error vs the recorded poses:"]
        unused = f"; {tl.unused_readings} readings messages after a robot's last odometry unused" if tl.unused_readings else ""
        lines.append(
            f"time base: the recorder's receive times ({tl.reason}), t from the first odometry message, rows every {tl.row_width:.3f} s; "
            f"{v0.no_truth} of {total} steps without a truth pose (left out){unused}"
        )
    lines.append(f"{'variant':16s} {'mean err':>9s} {'median':>8s} {'last 10 s':>9s} {'RMS du':>8s} {'RMS dw':>8s}")
    for r in rows:
        lines.append(f"{r[0]:16s} {r[1]:9.3f} {r[2]:8.3f} {r[3]:9.3f} {r[4]:8.4f} {r[5]:8.4f}")
    lines.append(f"wrote {out / 'refilter.csv'}, {out / 'refilter.png'}")
    return "\n".join(lines)
