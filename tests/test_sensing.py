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


# ------------------------------------------------------------------ what a pose can be

def test_impossible_poses_are_counted_and_dropped_and_a_track_can_move() -> None:
    """Found by a hostile operator: a Pose with x = 1e300 (finite, schema-valid) went through swarm sense as a range
    of 1e300 m, uncounted; 100 m teleports, stamps 1e9 s ahead or going backwards and a second pose source for one
    robot (last wins) were taken too. Now each is counted and dropped; two poses that continue each other from a new
    place (a robot carried across the arena, a publisher restarted with a new clock) move the robot's track."""
    core = VirtualSensing(settings(), np.random.default_rng(4), now=0.0)
    assert core.update("a", 0.0, 0.0, 0.0, 0.0, t=0.0, source="tracker")
    assert core.update("a", 0.01, 0.0, 0.0, 0.05, t=0.05, source="tracker")  # 0.2 m/s: a robot
    assert not core.update("a", 1e300, 0.0, 0.0, 0.10, t=0.10, source="tracker")
    assert not core.update("a", 100.0, 0.0, 0.0, 0.15, t=0.15, source="tracker")  # 100 m in 0.1 s
    assert not core.update("a", 0.02, 0.0, 0.0, 0.20, t=1e9, source="tracker")
    assert not core.update("a", 0.02, 0.0, 0.0, 0.25, t=0.01, source="tracker")  # earlier than the last kept (0.05)
    assert not core.update("a", 0.02, 0.0, 0.0, 0.30, t=0.30, source="replay")  # a second publisher of a's pose
    assert core.update("a", 0.03, 0.0, 0.0, 0.35, t=0.35, source="tracker")  # the track goes on from where it was
    st = core.stats
    assert (st["impossible_poses"], st["teleports"], st["future_stamps"], st["backwards_stamps"], st["second_source"]) == (1, 1, 1, 1, 1), st
    assert core.poses["a"][:2] == (0.03, 0.0) and st["relocations"] == 0
    # carried 2 m away and put down: the first pose there is a candidate, the second continues it: the track moves
    assert not core.update("a", 2.03, 0.0, 0.0, 0.40, t=0.40, source="tracker")
    assert core.update("a", 2.04, 0.0, 0.0, 0.45, t=0.45, source="tracker")
    assert core.poses["a"][:2] == (2.04, 0.0) and st["relocations"] == 1 and st["teleports"] == 2
    # readings are only ever made from poses kept: none from 1e300 m
    for r, p in POSES.items():
        core.update(r, *p, 10.0, t=10.0, source="tracker")
    assert all(rd.range < 10 for readings in core.readings(10.0 + 1.0).values() for rd in readings)


def test_an_agent_drops_a_reading_no_sensor_could_make() -> None:
    """Downstream of any publisher: a reading of 1e300 m once killed a Bayesian agent (`u must be finite`) and made a
    Basic one command u = 4.8e299 m/s. Now it is counted, rejected with its reason, and never reaches the filter."""
    from agents.core.agent_step import AgentConfig
    from agents.neighbors import MAX_RANGE, Neighbors
    from schemas.messages import Reading

    told: list[tuple[str, str]] = []
    nb = Neighbors("r0", AgentConfig(controller="basic", noise=RangeBearingNoise.diagonal(0.5, 0.14)), ["r1", "r2"], reject=lambda reason, detail: told.append((reason, detail)))
    obs = nb.observations([Reading(neighbor="r1", t=0.0, range=1e300, bearing=0.1), Reading(neighbor="r2", t=0.0, range=1.5, bearing=-0.2)])
    assert obs.z.tolist() == [[1.5, -0.2]] and obs.slot.tolist() == [1]
    assert nb.stats["implausible_readings"] == 1 and told == [("implausible-reading", f"reading of 'r1': range 1e+300 m (at most {MAX_RANGE:g})")]
