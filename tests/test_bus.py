"""Integration on real Zenoh sessions over loopback: an embedded router on a free port, the simulator,
and one agent *process* per robot. No multicast scouting, explicit endpoints."""

from __future__ import annotations

import os
import re
import signal
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh

from agents.core.world import pairwise_rmse
from services.offline.experiment import run_single
from services.launch.sim import LaunchSettings, launch
from services.config.scenario import PROFILES, WorldSection
from services.config.zenoh_config import ZenohOptions, make_config

FIG6B = PROFILES["fig6b"]


def _scn(duration: float, **kw: object):
    return msgspec.structs.replace(FIG6B, runs=1, duration=duration, **kw)


def _final_status(log: Path) -> str:
    lines = [ln for ln in log.read_text().splitlines() if " final periods " in ln]
    assert lines, f"no final status line in {log}:\n{log.read_text()[-2000:]}"
    return lines[-1]


@pytest.mark.parametrize(("robots", "per_process"), [pytest.param(4, 1, id="4x1", marks=pytest.mark.slow), pytest.param(6, 1, id="6x1", marks=pytest.mark.slow),
                                                     pytest.param(6, 3, id="6-in-2x3"), pytest.param(6, 6, id="6-in-1")])  # fmt: skip
def test_lockstep_swarm_of_processes_converges_and_reproduces_the_in_process_run(tmp_path: Path, robots: int, per_process: int) -> None:
    """One agent process per robot, or agent hosts of 3 robots, or every robot in one host: the same run, exactly."""
    scn = _scn(60.0, world=msgspec.structs.replace(FIG6B.world, robots=robots))
    res = launch(LaunchSettings(scenario=scn, controller="bayesian", out=tmp_path, agents_per_process=per_process), threading.Event())
    assert res.poses.shape == (scn.steps + 1, robots, 3)
    assert res.stats["missing_twists"] == 0 and res.stats["twists"] == robots * scn.steps
    assert res.rmse[-1] < 0.3, res.rmse[-1]
    ref = run_single(scn, "bayesian")
    diff = np.abs(res.poses - ref).max(axis=(1, 2))
    bad = np.flatnonzero(diff > 1e-12)
    assert bad.size == 0, f"bus run ({per_process} per process) departs from the in-process run at step {bad[0]} by {diff[bad[0]]:.3e} m"


RANGE_POSES = [(0.0, 0.0, 0.3), (1.0, 0.1, -2.0), (2.0, -0.1, 1.0), (0.9, 1.0, 2.5), (2.1, 1.1, -0.5), (0.1, 1.2, 0.0)]


@pytest.mark.parametrize("per_process", [pytest.param(1, marks=pytest.mark.slow), 3, 6])
def test_hosts_of_robots_with_different_neighbour_sets_reproduce_their_own_processes(tmp_path: Path, per_process: int) -> None:
    """A range-limited graph (2 or 3 neighbours each): in a host the rows are padded to the widest robot, and each
    robot still draws and sums exactly what its own process does, which ``run_single`` computes."""
    world = WorldSection(robots=6, arena=3.0, graph="range", graph_range=1.25, initial_poses=RANGE_POSES)
    scn = _scn(20.0, world=world)
    assert sorted(set(scn.world_config().adjacency.sum(axis=1))) == [2, 3]  # type: ignore[union-attr]
    res = launch(LaunchSettings(scenario=scn, controller="bayesian", out=tmp_path, agents_per_process=per_process), threading.Event())
    assert res.stats["missing_twists"] == 0 and res.stats["twists"] == 6 * scn.steps
    ref = run_single(scn, "bayesian")
    diff = np.abs(res.poses - ref).max(axis=(1, 2))
    bad = np.flatnonzero(diff > 1e-12)
    assert bad.size == 0, f"bus run ({per_process} per process) departs from its robots' own cores at step {bad[0]} by {diff[bad[0]]:.3e} m"


@pytest.mark.realtime
@pytest.mark.slow
def test_realtime_swarm_converges(tmp_path: Path) -> None:
    scn = _scn(15.0)
    res = launch(LaunchSettings(scenario=scn, controller="bayesian", clock="realtime", out=tmp_path), threading.Event())
    # paced by the wall clock: 15 s of simulation take about 15 s
    assert res.wall_seconds > 14.0
    assert res.stats["twists"] > 4 * scn.steps * 0.8
    assert res.rmse[-1] < 0.3, res.rmse[-1]


def test_malformed_payloads_are_counted_and_the_swarm_still_converges(tmp_path: Path) -> None:
    scn = _scn(30.0)
    names = scn.robot_names()
    sent = {"n": 0, "rounds": 0}
    garbage_session: dict[str, zenoh.Session] = {}

    def progress(k: int, t: float, pose: np.ndarray) -> None:
        if k % 25 or k > 400:
            return
        if "s" not in garbage_session:
            garbage_session["s"] = zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,))))
        session = garbage_session["s"]

        def put(key: str, payload: bytes) -> None:
            # the counts below are exact: the garbage must not be dropped under congestion (reliable is zenoh's default)
            session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

        sent["rounds"] += 1
        rng = np.random.default_rng(k)
        enc = msgspec.msgpack.encode
        for r in names:
            for kind in ("obs", "odom", "cmd_vel"):
                key = f"swarm/demo/{r}/{kind}"
                put(key, rng.bytes(17))  # random bytes
                put(key, enc({"robot": r, "t": "soon", "seq": 1}))  # wrong types
                put(key, enc({"robot": r, "t": float("nan"), "seq": 1, "u": 0.0, "omega": 0.0, "x": 0.0, "y": 0.0, "theta": 0.0}))
                other = names[(names.index(r) + 1) % len(names)]
                put(key, enc({"robot": other, "t": 1.0, "seq": 1, "u": 0.1, "omega": 0.0, "x": 0.0, "y": 0.0, "theta": 0.0}))
                sent["n"] += 4
            put(f"swarm/demo/{r}/obs", enc({"robot": r, "t": 1.0, "seq": 2, "readings": [{"neighbor": "r1", "t": 1.0, "range": -2.0, "bearing": 0.0}]}))
            sent["n"] += 1

    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    logs = {r: open(tmp_path / f"{r}.log", "w") for r in names}
    try:
        res = launch(
            LaunchSettings(scenario=scn, controller="bayesian", out=tmp_path, listen=(endpoint,), log_level="info"),
            threading.Event(),
            progress=progress,
            agent_output=lambda r: logs[r],
        )
    finally:
        for f in logs.values():
            f.close()
        if "s" in garbage_session:
            garbage_session["s"].close()
    rounds = sent["rounds"]
    assert rounds == 16
    # every bad twist was counted by the simulator: 4 per robot and round (bytes, types, NaN, other robot's id)
    assert sum(res.rejections.values()) == 4 * len(names) * rounds, res.rejections
    assert res.rejections.get("robot-mismatch") == len(names) * rounds
    assert res.stats["missing_twists"] == 0
    for r in names:
        line = _final_status(tmp_path / f"{r}.log")
        rejected = dict((k, int(v)) for k, v in re.findall(r"'([a-z-]+)': (\d+)", line))
        # per round: obs 4 + a negative range, odom 4; random bytes are "malformed" or, when they happen to
        # be valid msgpack, "invalid": each payload is counted exactly once either way
        assert sum(rejected.values()) == 9 * rounds, line
        assert rejected["robot-mismatch"] == 2 * rounds, line
    assert res.rmse[-1] < 0.3


def test_agent_killed_mid_run_is_dropped_and_the_others_gather(tmp_path: Path) -> None:
    scn = _scn(40.0)
    holder: dict[str, list] = {}
    killed_at = {"step": None}

    def progress(k: int, t: float, pose: np.ndarray) -> None:
        if k == 150 and killed_at["step"] is None:
            os.kill(holder["procs"][1].pid, signal.SIGKILL)
            killed_at["step"] = k

    t0 = time.monotonic()
    res = launch(
        LaunchSettings(scenario=scn, controller="bayesian", out=tmp_path, tick_timeout=5.0),
        threading.Event(),
        progress=progress,
        on_agents=lambda procs: holder.__setitem__("procs", procs),
    )
    wall = time.monotonic() - t0
    assert killed_at["step"] == 150
    assert res.poses.shape[0] == scn.steps + 1, "the simulator finished the run"
    assert res.dropped_agents == ["r1"]
    assert wall < 60, "no hang on the lost agent"
    # r1 stands still once its agent is gone (within a couple of steps of the kill)
    r1 = res.poses[170:, 1]
    np.testing.assert_array_equal(r1, np.broadcast_to(r1[0], r1.shape))
    # the other three gather (around the stopped robot: the graph is complete)
    others = res.poses[-1][[0, 2, 3]][None]
    assert pairwise_rmse(others)[0] < 0.3


def _free_port() -> int:
    from services.config.runtime import free_tcp_port

    return free_tcp_port()
