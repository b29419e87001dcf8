"""SwisTrack ingest: blobs -> robot poses (sans-IO), and the whole path on real sockets and a real bus:
fake SwisTrack replaying the 2009 capture -> swarm tracker -> swarm record -> swarm analyze."""

from __future__ import annotations

import math
import re
import sys
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh

from schemas.messages import Pose
from services.config.runtime import free_tcp_port
from services.config.zenoh_config import ZenohOptions, make_config
from services.config.settings import SettingsError, convert
from services.real.protocols.swistrack import Frame, NmeaParser, Particle, encode_line
from services.real.trackers.swistrack import SwisTrackMapper, TrackerSettings

CAPTURE = Path(__file__).resolve().parent / "data" / "swistrack" / "swistrackplus-2009-04-16.nmea"
SWARM = [sys.executable, "-m", "services.cli"]


def blob(x: float, y: float, theta: float = 0.0, id: int = -1, x_img: float = 0.0, y_img: float = 0.0) -> Particle:
    return Particle(id=id, x_img=x_img, y_img=y_img, theta_img=theta, x_world=x, y_world=y)


def frame(*particles: Particle, number: int | None = None) -> Frame:
    return Frame(number=number, particles=tuple(particles))


def mapper(**settings: object) -> SwisTrackMapper:
    """The tracker's sans-IO mapping, with its settings validated as the command line and a lab file validate them."""
    return SwisTrackMapper(convert(settings, TrackerSettings))


def test_ids_units_origin_and_heading() -> None:
    m = mapper(ids={8: "r1", 11: "r2"}, units="mm", origin=(1.0, 0.5), heading_offset=math.pi / 2, heading_sign=-1)
    poses = dict((r, (x, y, th)) for r, x, y, th in m.map_frame(frame(blob(2343.5, 1965.5, 0.3, id=8), blob(10.0, 20.0, 3.0, id=11), blob(0, 0, id=99))))
    np.testing.assert_allclose(poses["r1"], (2.3435 - 1.0, 1.9655 - 0.5, math.pi / 2 - 0.3), atol=1e-12)
    # pi/2 - 3.0 = -1.43 rad: already in (-pi, pi]
    np.testing.assert_allclose(poses["r2"], (0.010 - 1.0, 0.020 - 0.5, math.pi / 2 - 3.0), atol=1e-12)
    assert m.stats["unknown_ids"] == 1 and m.stats["poses"] == 2


def test_pixels_negate_the_image_y_and_headings_wrap() -> None:
    m = mapper(ids={1: "r0"}, pixels_per_meter=200.0, heading_offset=3.0)
    ((r, x, y, th),) = m.map_frame(frame(blob(0, 0, theta=1.0, id=1, x_img=100.0, y_img=50.0)))
    assert (r, x, y) == ("r0", 0.5, -0.25)
    assert th == pytest.approx(4.0 - 2 * math.pi)


def test_two_robots_crossing_keep_their_identities() -> None:
    """Anonymous blobs (id -1), two robots passing 0.1 m apart at 0.3 m/s seen at 30 fps (1 cm per frame)."""
    m = mapper(associate=True, initial={"a": (0.0, 0.0), "b": (1.0, 0.1)}, gate=0.2)
    for k in range(101):
        s = k / 100
        out = dict((r, (x, y)) for r, x, y, _ in m.map_frame(frame(blob(1.0 - s, 0.1), blob(s, 0.0), number=k)))  # order swapped on purpose
        assert out["a"] == pytest.approx((s, 0.0)) and out["b"] == pytest.approx((1.0 - s, 0.1)), f"frame {k}: {out}"
    assert m.stats["unassociated"] == 0


def test_a_swap_happens_when_robots_move_farther_than_half_their_distance_between_frames() -> None:
    """The limit of nearest-neighbour association (said in the README): after a gap of several frames the nearer
    blob can be the other robot's."""
    m = mapper(associate=True, initial={"a": (0.0, 0.0), "b": (0.3, 0.0)}, gate=0.2)
    # both robots moved 0.2 m towards each other and past: a is now at 0.2, b at 0.1
    out = dict((r, (x, y)) for r, x, y, _ in m.map_frame(frame(blob(0.2, 0.0), blob(0.1, 0.0))))
    assert out == {"a": pytest.approx((0.1, 0.0)), "b": pytest.approx((0.2, 0.0))}  # swapped


def test_gate_unassociated_blobs_and_lost_robots() -> None:
    m = mapper(associate=True, initial={"a": (0.0, 0.0)}, gate=0.2, lost_after=3)
    assert m.map_frame(frame(blob(0.5, 0.0))) == []  # farther than the gate from every robot
    assert m.stats["unassociated"] == 1
    for _ in range(5):
        m.map_frame(frame())
    assert m.stats["lost_robots"] == 1  # counted once, not per frame
    assert [r for r, *_ in m.map_frame(frame(blob(0.1, 0.0)))] == ["a"]  # found again within the gate
    assert "a" not in m.lost


def test_settings_refuse_what_cannot_work() -> None:
    for settings, needle in (
        ({}, "--ids"),
        ({"associate": True}, "--initial"),
        ({"ids": {1: "r/1"}}, "ids"),
        ({"ids": {8: "r1", 11: "r1"}}, "robot r1 has two tracker ids (8, 11)"),
        ({"ids": {8: "r1"}, "heading_offset": math.nan}, "heading_offset"),
        ({"ids": {8: "r1"}, "heading_offset": math.inf}, "heading_offset"),
        ({"ids": {8: "r1"}, "origin": (math.nan, 0.0)}, "origin"),
        ({"associate": True, "initial": {"r1": (math.nan, 0.0)}}, "initial"),
        ({"ids": {8: "r1"}, "pixels_per_meter": math.inf}, "pixels_per_meter"),
        ({"ids": {8: "r1"}, "gate": 0.0}, "gate"),
    ):
        with pytest.raises(SettingsError, match=re.escape(needle)):
            convert(settings, TrackerSettings)


def test_a_pose_that_overflows_is_counted_and_dropped_never_raised() -> None:
    """$PARTICLE,8,1e308,5,... with --pixels --pixels-per-meter 0.5: x = 2e308 = inf. The frame's other robot
    is published; the tracker goes on with the next frame."""
    m = mapper(ids={8: "r1", 11: "r2"}, pixels_per_meter=0.5)
    out = m.map_frame(frame(blob(0, 0, 0.1, id=8, x_img=1e308, y_img=5.0), blob(0, 0, 0.2, id=11, x_img=1.0, y_img=1.0), number=0))
    assert [r for r, *_ in out] == ["r2"] and m.stats["non_finite"] == 1
    assert [r for r, *_ in m.map_frame(frame(blob(0, 0, 0.1, id=8, x_img=2.0, y_img=5.0), number=1))] == ["r1"]


def test_an_id_twice_in_one_frame_is_a_duplicate_not_an_unknown_id() -> None:
    m = mapper(ids={8: "r1", 11: "r2"})
    out = m.map_frame(frame(blob(1.0, 1.0, id=8), blob(2.0, 2.0, id=8), blob(3.0, 3.0, id=11)))
    assert dict((r, (x, y)) for r, x, y, _ in out) == {"r1": (1.0, 1.0), "r2": (3.0, 3.0)}  # the first blob of an id is kept
    assert m.stats["duplicate_ids"] == 1 and m.stats["unknown_ids"] == 0


def test_frame_numbers_going_backwards_are_counted_repeats_dropped_negatives_refused() -> None:
    """5, 3, 3, -7 on one connection: 3 after 5 went back (counted, used: a restarted tracking run), the second 3 is
    the same step again (counted, dropped), -7 is no frame number (the parser refuses the line)."""
    m = mapper(ids={8: "r1"})
    parser = NmeaParser("2011")
    data = b"".join(
        encode_line("STEP_START") + encode_line("FRAMENUMBER", n) + encode_line("PARTICLE", 8, 0.0, 0.0, 0.0, 1.0, 1.0) + encode_line("STEP_STOP")
        for n in (5, 3, 3, -7)
    )
    published = [m.map_frame(f) for f in parser.feed(data)]
    assert [len(p) for p in published] == [1, 1, 0, 1]  # the -7 step arrives without a number: used as unnumbered
    assert m.stats["backwards_frames"] == 1 and m.stats["repeated_frames"] == 1 and parser.stats["malformed"] == 1
    m.new_connection()  # a new connection numbers its frames afresh
    assert len(m.map_frame(frame(blob(1.0, 1.0, id=8), number=0))) == 1 and m.stats["backwards_frames"] == 1


def test_the_capture_through_the_mapper() -> None:
    # the capture ends inside its 36th step (no $STEP_STOP): closed here as a live server would have
    frames = NmeaParser("2011").feed(CAPTURE.read_bytes() + b"$STEP_STOP*55\r\n")
    m = mapper(ids={8: "r0", 11: "r1", 12: "r2"}, units="mm")
    per = {r: 0 for r in ("r0", "r1", "r2")}
    for f in frames:
        for r, x, y, th in m.map_frame(f):
            per[r] += 1
            assert 0 < x < 10 and 0 < y < 10  # millimetres became metres (the arena is a few metres wide)
    assert per == {"r0": 36, "r1": 36, "r2": 36}


def test_fake_swistrack_to_tracker_to_recording_to_analysis(procs, tmp_path: Path) -> None:
    """Real TCP (fake SwisTrack server <- tracker client) and a real bus (router, tracker, recorder)."""
    from services.cli import main
    from services.record.mcap_io import read_records

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    procs.start([*SWARM, "router", "--listen", endpoint]).wait_for_line("listening", timeout=30)
    fake = procs.start([*SWARM, "fake-swistrack", "--replay", str(CAPTURE), "--port", "0", "--rate", "60"])
    line = fake.wait_for_line("listening on", timeout=30)
    port = int(line.split("listening on ")[1].split(",")[0].rsplit(":", 1)[1])
    rec = procs.start([*SWARM, "record", str(tmp_path / "tracked.mcap"), "--connect", endpoint, "--mode", "client"])
    rec.wait_for_line("recording", timeout=30)
    got: dict[str, list[Pose]] = {}
    lock = threading.Lock()
    dec = msgspec.msgpack.Decoder(Pose)

    def on_pose(sample: zenoh.Sample) -> None:
        with lock:
            p = dec.decode(sample.payload.to_bytes())
            got.setdefault(p.robot, []).append(p)

    with zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,)))) as s, s.declare_subscriber("swarm/demo/*/pose", on_pose):
        tracker = procs.start(
            [*SWARM, "tracker", "--swistrack", f"127.0.0.1:{port}", "--ids", "8=r0,11=r1,12=r2", "--units", "mm", "--connect", endpoint, "--mode", "client"]
        )
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            with lock:
                if sum(len(v) for v in got.values()) >= 3 * 36:
                    break
            time.sleep(0.05)
    tracker.send_signal(2)
    assert tracker.wait(timeout=10) == 0
    assert "bad_checksum 0" in tracker.output() or "nmea_bad_checksum 0" in tracker.output(), tracker.output()
    rec.send_signal(2)
    assert rec.wait(timeout=10) == 0
    print(f"tracker: {({r: len(v) for r, v in got.items()})} poses; recorder: {rec.output().strip().splitlines()[-5:]}")
    assert {r: len(v) for r, v in got.items()} == {"r0": 36, "r1": 36, "r2": 36}
    assert all(p.source == "tracker" for v in got.values() for p in v)
    assert all([p.seq for p in v] == list(range(36)) for v in got.values())
    recorded = [r for r in read_records(tmp_path / "tracked.mcap") if r.topic.endswith("/pose")]
    assert len(recorded) == 3 * 36
    assert main(["analyze", str(tmp_path / "tracked.mcap"), "--out", str(tmp_path / "analysis")]) == 0
    rows = (tmp_path / "analysis" / "rmse.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 36  # one RMSE sample per frame: the frame's poses share its time stamp

