"""Poses recorded at different instants per robot (a tracker's camera times) are put on common instants
before the paper's metric is computed; a simulated run's shared instants are kept as they are."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest

from services.offline.analysis import align_poses


def rows(t: np.ndarray, x: np.ndarray, y: np.ndarray | None = None, th: np.ndarray | None = None) -> np.ndarray:
    z = np.zeros_like(t)
    return np.stack([t, x, z if y is None else y, z if th is None else th], axis=-1)


def test_shared_instants_are_kept_exactly() -> None:
    t = np.arange(10) * 0.064
    per = {"r0": rows(t, t * 0.1 + 1e-17), "r1": rows(t, -t)}
    times, poses, dropped, _ = align_poses(per)
    assert np.array_equal(times, t) and dropped == 0
    assert np.array_equal(poses[:, 0, 0], per["r0"][:, 1]) and np.array_equal(poses[:, 1, 0], per["r1"][:, 1])


def test_camera_times_are_resampled_linearly_and_headings_along_the_short_arc() -> None:
    t0 = np.arange(0.0, 2.0, 0.1)
    t1 = t0 + 0.05  # the second robot seen half a frame later
    per = {
        "a": rows(t0, 0.3 * t0, th=np.full_like(t0, 0.5)),
        "b": rows(t1, 2.0 - 0.3 * t1, th=np.where(t1 < 1.0, 3.1, -3.1)),  # heading crosses +-pi
    }
    times, poses, dropped, step = align_poses(per)
    assert step == pytest.approx(0.1) and dropped == 0
    assert times[0] == pytest.approx(0.05) and times[-1] <= 1.9 + 1e-9
    np.testing.assert_allclose(poses[:, 0, 0], 0.3 * times, atol=1e-12)  # linear motion: interpolation is exact
    np.testing.assert_allclose(poses[:, 1, 0], 2.0 - 0.3 * times, atol=1e-12)
    th = poses[:, 1, 2]
    assert np.all(np.abs(np.abs(th) - 3.1) < 0.09), th  # near +-pi between 3.1 and -3.1, never near 0
    assert np.all(np.abs(th) <= math.pi)


def test_instants_inside_a_gap_are_left_out_not_interpolated() -> None:
    t = np.arange(0.0, 3.0, 0.1)
    hidden = (t > 1.0) & (t < 1.6)  # the tracker lost robot b for half a second
    per = {"a": rows(t + 0.02, t), "b": rows(t[~hidden], t[~hidden])}
    times, poses, dropped, step = align_poses(per)
    assert dropped >= 4
    assert not np.any((times > 1.05) & (times < 1.55)), times
    np.testing.assert_allclose(poses[:, 1, 0], times, atol=1e-9)


def test_robots_of_different_rates_meet_at_the_slower_ones_instants() -> None:
    # three tracked at 30 Hz, two simulated at 15.6 Hz: the simulated robots' own spacing is no gap
    cam = np.arange(0.0, 3.0, 1 / 30)
    sim = np.arange(0.01, 3.0, 0.064)
    per = {**{f"t{i}": rows(cam, cam + i) for i in range(3)}, **{f"s{i}": rows(sim, -sim - i) for i in range(2)}}
    times, poses, dropped, step = align_poses(per)
    assert step == pytest.approx(0.064) and dropped == 0 and len(times) >= 40
    np.testing.assert_allclose(poses[:, 0, 0], times, atol=1e-12)
    np.testing.assert_allclose(poses[:, 4, 0], -times - 1, atol=1e-12)
    # a 30 Hz robot hidden for 0.2 s (6 frames) is a gap, judged by its own rate
    hidden = (cam > 1.0) & (cam < 1.2)
    per["t1"] = rows(cam[~hidden], cam[~hidden] + 1)
    times, poses, dropped, _ = align_poses(per)
    assert dropped >= 2 and not np.any((times > 1.04) & (times < 1.16)), times


def test_robots_never_seen_together_are_refused() -> None:
    with pytest.raises(ValueError, match="do not overlap"):
        align_poses({"a": rows(np.array([0.0, 0.1]), np.zeros(2)), "b": rows(np.array([0.5, 0.6]), np.zeros(2))})


def test_analyze_a_recording_at_camera_times(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from schemas.codec import encode
    from schemas.messages import Pose
    from services.cli import main
    from services.record.recorder import McapSink, Recorder, RecorderSettings

    rec = Recorder(None, RecorderSettings(out=tmp_path / "tracked.mcap"))  # type: ignore[arg-type]
    sink = McapSink(rec.s)
    for k in range(60):
        for i, r in enumerate(("r0", "r1")):
            t = 1000.0 + k / 30 + 0.004 * i  # 30 fps, the robots a few ms apart within a frame
            x = (1.0 - k / 60) * (1 if i == 0 else -1)  # they meet at the origin
            rec._write(sink, f"swarm/demo/{r}/pose", encode(Pose(robot=r, t=t, seq=k, x=x, y=0.0, theta=0.0, source="tracker")), time.time_ns())
    sink.close()
    assert main(["analyze", str(tmp_path / "tracked.mcap"), "--out", str(tmp_path / "a")]) == 0
    out = capsys.readouterr().out
    assert "resampled every 0.033 s" in out, out
    rmse = [float(line.split(",")[2]) for line in (tmp_path / "a" / "rmse.csv").read_text().splitlines()[1:]]
    assert len(rmse) >= 58 and rmse[0] > 1.9 and rmse[-1] < 0.1
