"""Virtual range-and-bearing sensing: readings from poses with the core's functions; stale poses make none."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh

from agents.core.range_bearing import RangeBearingNoise, range_bearing
from schemas.codec import CODECS
from schemas.messages import Pose, RangeBearing
from services.config.runtime import free_tcp_port
from services.config.zenoh_config import ZenohOptions, make_config
from services.sim.sensing import SenseOptions, SensingSettings, VirtualSensing

POSES = {"a": (0.0, 0.0, 0.0), "b": (1.0, 0.0, math.pi / 2), "c": (0.0, 2.0, -math.pi)}


def settings(**kw: object) -> SensingSettings:
    names = list(POSES)
    base = dict(robots=names, neighbors={r: [o for o in names if o != r] for r in names}, noise=RangeBearingNoise.diagonal(1e-9, 1e-9), obs_rate=10.0)
    base.update(kw)
    return SensingSettings(**base)  # type: ignore[arg-type]


def run_for(core: VirtualSensing, seconds: float, dt: float = 0.01, hide: str | None = None, t0: float = 0.0) -> list[tuple[str, object]]:
    out = []
    for k in range(int(seconds / dt)):
        now = t0 + k * dt
        for r, p in POSES.items():
            if r != hide:
                core.update(r, *p, now)
        for obs, readings in core.readings(now).items():
            out += [(obs, rd) for rd in readings]
    return out


def test_readings_are_the_core_range_and_bearing_at_the_rate() -> None:
    core = VirtualSensing(settings(), np.random.default_rng(1), now=0.0)
    got = run_for(core, 2.0)
    per = {}
    for obs, rd in got:
        per[(obs, rd.neighbor)] = per.get((obs, rd.neighbor), 0) + 1
        e, alpha = range_bearing(np.array(POSES[obs]), np.array(POSES[rd.neighbor]))
        assert rd.range == pytest.approx(float(e), abs=1e-6) and rd.bearing == pytest.approx(float(alpha), abs=1e-6)
    assert len(per) == 6 and all(19 <= n <= 21 for n in per.values()), per  # 10 Hz for 2 s, each pair


def test_a_robot_whose_pose_is_stale_is_neither_seen_nor_sees() -> None:
    core = VirtualSensing(settings(options=SenseOptions(max_pose_age=0.3)), np.random.default_rng(2), now=0.0)
    run_for(core, 1.0)
    got = run_for(core, 2.0, hide="c", t0=1.0)
    late = [(o, rd) for o, rd in got if rd.t > 1.0 + 0.3 + 0.01]
    assert late and all(o != "c" and rd.neighbor != "c" for o, rd in late)
    assert core.stats["stale_poses"] >= 4 * 10 * 1.5  # four pairs involve c, at 10 Hz, for the last ~1.7 s


def test_dropped_readings_follow_the_drop_probability() -> None:
    core = VirtualSensing(settings(drop_prob=0.7), np.random.default_rng(3), now=0.0)
    got = run_for(core, 20.0)
    made = len(got) + core.stats["dropped"]
    share = len(got) / made
    print(f"kept {len(got)} of {made} due readings ({share:.3f}; drop_prob 0.7)")
    assert abs(share - 0.3) < 4 * math.sqrt(0.3 * 0.7 / made)


def test_swarm_sense_on_the_bus(procs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    swarm = [sys.executable, "-m", "services.cli"]
    scn = tmp_path / "s.toml"
    scn.write_text("[world]\nrobots = 3\nobs_rate = 5.0\n[noise]\nsigma_range = 0.01\nsigma_bearing = 0.01\n")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    procs.start([*swarm, "router", "--listen", endpoint]).wait_for_line("listening", timeout=30)
    sense = procs.start([*swarm, "sense", "--scenario", str(scn), "--connect", endpoint, "--mode", "client"])
    sense.wait_for_line("sense:", timeout=30)
    truth = {"r0": (0.0, 0.0, 0.0), "r1": (1.0, 0.0, 0.0), "r2": (1.0, 1.0, 0.0)}
    got: list[RangeBearing] = []
    dec = msgspec.msgpack.Decoder(RangeBearing)
    with zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,)))) as s, s.declare_subscriber(
        "swarm/demo/*/obs", lambda x: got.append(dec.decode(x.payload.to_bytes()))
    ):
        pubs = {r: s.declare_publisher(f"swarm/demo/{r}/pose") for r in truth}
        t_end = time.monotonic() + 3.0
        k = 0
        while time.monotonic() < t_end:
            for r, (x, y, th) in truth.items():
                pubs[r].put(CODECS["pose"].encode(Pose(robot=r, t=time.time(), seq=k, x=x, y=y, theta=th, source="tracker")))
            k += 1
            time.sleep(1 / 30)  # the camera's pace, not synchronisation
    sense.send_signal(2)
    assert sense.wait(timeout=10) == 0
    pairs = {(m.robot, rd.neighbor) for m in got for rd in m.readings}
    assert pairs == {(a, b) for a in truth for b in truth if a != b}, pairs
    for m in got:
        for rd in m.readings:
            e, _ = range_bearing(np.array(truth[m.robot]), np.array(truth[rd.neighbor]))
            assert rd.range == pytest.approx(float(e), abs=0.06)
    print(f"{sum(len(m.readings) for m in got)} readings in {len(got)} messages; {sense.output().strip().splitlines()[-1]}")


def test_the_simulator_with_sensing_off_publishes_poses_and_no_readings(procs) -> None:  # type: ignore[no-untyped-def]
    swarm = [sys.executable, "-m", "services.cli"]
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    procs.start([*swarm, "router", "--listen", endpoint]).wait_for_line("listening", timeout=30)
    counts = {"pose": 0, "obs": 0, "odom": 0}

    def on(sample: zenoh.Sample) -> None:
        counts[str(sample.key_expr).rsplit("/", 1)[1]] += 1

    with zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,)))) as s, s.declare_subscriber("swarm/demo/*/*", on):
        sim = procs.start([*swarm, "simulator", "--realtime", "--sensing", "off", "--wait-agents", "0", "--duration", "1.5", "--connect", endpoint])
        assert sim.wait(timeout=30) == 0, sim.output()
    print(f"sensing off: {counts}")
    assert counts["obs"] == 0 and counts["pose"] > 4 * 20 and counts["odom"] > 4 * 20
