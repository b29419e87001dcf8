"""``swarm refilter`` on a tracked, mixed recording: the clocks are not shared, the recorder's receive times are.

A real ``swarm lab --fake`` run (two fake Kheperas behind gateways and a fake camera, two simulated robots,
virtual sensing) is recorded, then re-filtered. Its odometry, readings and poses carry three clocks (Unix
time from the gateways and ``swarm sense``, camera frame times from the tracker, simulator time from 0),
so matching them by their own ``t`` finds nothing; on receive times the Bayesian variant's estimate error
is the one the live agents' own beliefs had.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from agents.core.range_bearing import relative_position
from services.offline.analysis import poses_at
from services.offline.refilter import RECEIVE, SHARED, Recording, load_recording, refilter, run_variant
from services.record.mcap_io import read_records
from test_lab import example_on_free_ports, run_lab

pytestmark = [pytest.mark.realtime, pytest.mark.slow]  # a real-time `swarm lab --fake` run recorded: ~30 s

BOUND = 0.6  # [m] the Bayesian re-run's mean estimate error; seen 0.21 (a 25 s run) and 0.25 (20 s), the live beliefs' 0.21 and 0.25


def live_belief_error(path: Path, rec: Recording) -> float:
    """The mean error [m] of the beliefs the live agents published, against the receive-time truth.

    The live agents step on their own timer, not on odometry messages, and their random streams differ
    from the re-run's: the same filter over the same readings should still land close to this."""
    t0 = min(v[0][0] for v in rec.odom_rx.values())  # [ns]: the re-run's time origin
    rows = {n: np.array(sorted(((lt - t0) * 1e-9, *p) for lt, p in v.items())) for n, v in rec.pose_rx.items()}
    gaps = {n: 1.5 * float(np.median(np.diff(v[:, 0]))) for n, v in rows.items()}
    errors = []
    for m in read_records(path):
        if m.schema != "swarm.Belief":
            continue
        t = np.array([(m.log_time - t0) * 1e-9])
        me, ok = poses_at(rows[m.data["robot"]], t, gaps[m.data["robot"]])
        es = []
        for nb in m.data["neighbors"]:
            other, ok_nb = poses_at(rows[nb["neighbor"]], t, gaps[nb["neighbor"]])
            if ok[0] and ok_nb[0]:
                truth = np.array(relative_position(me[0], other[0]))
                es.append(float(np.hypot(nb["x"] - truth[0], nb["y"] - truth[1])))
        if es:
            errors.append(np.mean(es))
    assert len(errors) > 100, len(errors)
    return float(np.mean(errors))


def test_refilter_aligns_a_mixed_lab_recording_on_receive_times(procs, tmp_path: Path) -> None:
    mcap = tmp_path / "lab.mcap"
    rc, p, _ = run_lab(procs, tmp_path, example_on_free_ports(duration=20.0), "--record", str(mcap), timeout=90.0)
    assert rc == 0, p.output()

    text = refilter(mcap, ["bayesian", "motion"], [512], tmp_path / "rf")
    print(text)
    assert "time base: the recorder's receive times (odometry without lockstep ticks, poses from sim, tracker)" in text, text
    rows = {r["variant"]: r for r in csv.DictReader(open(tmp_path / "rf" / "refilter.csv"))}
    assert list(rows) == ["bayesian/512", "motion"]
    assert (tmp_path / "rf" / "refilter.png").stat().st_size > 0

    rec = load_recording(mcap)
    assert rec.timeline is not None and rec.timeline.base == RECEIVE
    right = run_variant(rec, "bayesian", 512, seed=rec.scenario.seed)
    # every robot, real and simulated, contributes steps (20 s: ~400 at the gateways' 20 Hz, ~310 at the simulator's 15.6 Hz)
    assert set(right.steps) == {"r0", "r1", "r2", "r3"} and min(right.steps.values()) > 150, right.steps
    t = np.concatenate([[st.t for st in v] for v in rec.timeline.steps.values()])
    assert t.min() >= 0.0 and t.max() < 40.0  # seconds since the first odometry message, not Unix time
    for v in rec.timeline.steps.values():
        assert np.all(np.diff([st.t for st in v]) >= 0.0)
    # most steps have a truth: only the edges (the robots' streams start and stop at different times) and camera gaps do not
    assert right.no_truth < 0.25 * sum(right.steps.values()), (right.no_truth, right.steps)  # seen 4 % and 7 %
    mean = float(rows["bayesian/512"]["mean_error_m"])
    assert np.isfinite(mean) and 0.0 < mean < BOUND, text
    assert abs(float(np.nanmean(right.error)) - mean) < 1e-5  # the report's figure is this run's (same seed)
    assert np.isfinite(float(rows["motion"]["mean_error_m"]))
    # the recorded commands were matched: the re-run's bayesian agrees with what the live one sent, though not exactly
    assert np.isfinite(right.du).sum() > 0.5 * len(right.times) and np.nanmean(right.du) < 0.2

    # the same filter over the same readings lands where the live agents' own beliefs were
    live = live_belief_error(mcap, rec)
    print(f"mean estimate error: re-run {mean:.3f} m, live beliefs {live:.3f} m")
    assert abs(mean - live) < max(0.1, 0.5 * live), (mean, live)

    # the wrong alignment, each message's own t: the three clocks never meet, no truth and no readings at a step
    wrong = run_variant(load_recording(mcap, time_base=SHARED), "bayesian", 512, seed=rec.scenario.seed)
    wrong_mean = float(np.nanmean(wrong.error)) if np.isfinite(wrong.error).any() else float("nan")
    print(f"mean estimate error on the messages' own stamps: {wrong_mean:.3f} m")
    assert not np.isfinite(wrong_mean) or wrong_mean > 2.0 * mean, (wrong_mean, mean)
