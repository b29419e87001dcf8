"""Benchmarks of the Zenoh runtime, each beside a raw Zenoh figure measured in the same run.

1. Raw Zenoh: a 64-byte put -> callback -> put back -> callback round trip between this process and
   a pong process, both peers of an embedded router (the topology of ``swarm sim`` up to 16 agent
   processes; more are the router's clients: ``services.launch.sim.agent_mode_for``).
2. Lockstep steps per second with 4, 16 and 32 agent processes (Bayesian, 512 particles).
3. Tick published -> twist received latency, p50 and p99 (each agent's whole step included); the same with
   2 agent processes (one per core on 2 cores), to tell the step and the hops from the cores 4 agents share.
4. Real time: agent processes at the 64 ms period, range-limited graph, and the share of missed
   periods once every agent is up.

    python bench/bus.py [--quick]
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from datetime import datetime
from pathlib import Path

import msgspec
import numpy as np
import zenoh

from figures import figure  # noqa: E402  (bench/figures.py; bench/ is this script's first path)
from procs import cpu_model  # noqa: E402  (bench/procs.py)

from agents.core.kinematics import DEFAULT_DT
from services.config.runtime import free_tcp_port
from services.config.scenario import PROFILES, Scenario, WorldSection
from services.config.zenoh_config import ZenohOptions, make_config
from services.launch.sim import LaunchSettings, launch


def _conf(mode: str, connect: str | None = None, listen: str | None = None) -> zenoh.Config:
    return make_config(ZenohOptions(mode=mode, connect=(connect,) if connect else (), listen=(listen,) if listen else ()))


def pong(endpoint: str) -> None:
    with zenoh.open(_conf("peer", connect=endpoint)) as s:  # a peer, as swarm sim's agents of a small swarm are
        pub = s.declare_publisher("bench/pong")
        s.declare_subscriber("bench/ping", lambda sample: pub.put(sample.payload))
        s.liveliness().declare_token("bench/alive/pong")
        sys.stdin.read()  # until the parent closes our stdin


def raw_round_trip(n: int = 2000) -> np.ndarray:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with zenoh.open(_conf("router", listen=endpoint)):
        proc = subprocess.Popen([sys.executable, __file__, "--pong", endpoint], stdin=subprocess.PIPE)
        try:
            with zenoh.open(_conf("peer", connect=endpoint)) as s:
                got = threading.Event()
                s.declare_subscriber("bench/pong", lambda sample: got.set())
                deadline = time.monotonic() + 30
                while not list(s.liveliness().get("bench/alive/pong")) and time.monotonic() < deadline:
                    time.sleep(0.05)
                pub = s.declare_publisher("bench/ping")
                payload = bytes(64)
                out = []
                for i in range(n + 100):
                    got.clear()
                    t0 = time.perf_counter()
                    pub.put(payload)
                    if not got.wait(2.0):
                        continue
                    if i >= 100:
                        out.append(time.perf_counter() - t0)
                return np.array(out)
        finally:
            proc.stdin.close()  # type: ignore[union-attr]
            proc.wait(timeout=20)


def lockstep(n_agents: int, steps: int) -> tuple[float, np.ndarray]:
    scn = msgspec.structs.replace(PROFILES["fig6b"], runs=1, duration=steps * DEFAULT_DT, world=WorldSection(robots=n_agents))
    stamps: dict[int, float] = {}
    with tempfile.TemporaryDirectory() as d:
        res = launch(LaunchSettings(scenario=scn, out=Path(d)), threading.Event(), progress=lambda k, t, p: stamps.__setitem__(k, time.perf_counter()))
    k0, k1 = 20, max(stamps)
    return (k1 - k0) / (stamps[k1] - stamps[k0]), np.array(res.latency)


def realtime_scenario(n: int, seed: int = 0) -> Scenario:
    """n robots on a jittered grid at 1 m spacing; range-limited graph (1.6 m: up to 8 neighbours)."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    ij = np.array([(i % side, i // side) for i in range(n)], float)
    xy = ij * 1.0 + rng.uniform(-0.15, 0.15, (n, 2))
    th = rng.uniform(-np.pi, np.pi, n)
    poses = [(float(x), float(y), float(t)) for (x, y), t in zip(xy, th)]
    return msgspec.structs.replace(
        PROFILES["fig6b"],
        runs=1,
        world=WorldSection(robots=n, arena=float(side), graph="range", graph_range=1.6, initial_poses=poses),
    )


STATUS = re.compile(r"^(\S+ \S+) swarm\.agent INFO (\S+): (?:status|final) periods (\d+), steps \d+, .* missed periods (\d+)")


def realtime(n: int, seconds: float, per_process: int = 1) -> tuple[float, int, int]:
    """(share of missed periods, periods, missed) over the window after every robot's agent logged its first
    status; ``per_process`` robots per agent process (an agent host logs a status line per robot)."""
    scn = msgspec.structs.replace(realtime_scenario(n), duration=seconds)
    series: dict[str, list[tuple[float, int, int]]] = {r: [] for r in scn.robot_names()}
    with tempfile.TemporaryDirectory() as d:
        logs: dict[str, object] = {}

        def output(process: str):
            logs[process] = open(Path(d) / f"{process}.log", "w")
            return logs[process]

        try:
            launch(
                LaunchSettings(scenario=scn, clock="realtime", out=Path(d), log_level="info", status_every=2.0, agents_per_process=per_process),
                threading.Event(),
                agent_output=output,
            )
        finally:
            for f in logs.values():
                f.close()  # type: ignore[attr-defined]
        for process in logs:
            for line in (Path(d) / f"{process}.log").read_text().splitlines():
                m = STATUS.match(line)
                if m and m.group(2) in series:
                    stamp = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()
                    series[m.group(2)].append((stamp, int(m.group(3)), int(m.group(4))))
    if not all(series.values()):
        raise RuntimeError(f"no status line from {sorted(r for r, rows in series.items() if not rows)}: their agents never ran")
    start = max(rows[0][0] for rows in series.values())  # every agent running by then
    periods = missed = 0
    for rows in series.values():
        after = [row for row in rows if row[0] >= start]
        if len(after) >= 2:
            periods += after[-1][1] - after[0][1]
            missed += after[-1][2] - after[0][2]
    return missed / max(periods, 1), periods, missed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer steps and sizes")
    ap.add_argument("--pong", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.pong:
        pong(args.pong)
        return
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores, python {sys.version.split()[0]}, zenoh {getattr(zenoh, '__version__', '1.x')}")
    raw = raw_round_trip(500 if args.quick else 2000)
    print(f"raw zenoh 64 B round trip through a router (2 hops each way): p50 {np.median(raw) * 1e6:.0f} us, p99 {np.percentile(raw, 99) * 1e6:.0f} us")
    for n, target in ((4, 200), (16, None), (32, 50)):
        rate, lat = lockstep(n, 150 if args.quick else 400)
        t = f" (target >= {target}: {'met' if rate >= target else 'MISSED'})" if target else ""
        print(
            f"lockstep, {n:2d} agent processes: {rate:6.1f} steps/s = {rate * DEFAULT_DT:5.1f}x real time{t}; "
            f"tick -> twist p50 {np.median(lat) * 1e3:.2f} ms, p99 {np.percentile(lat, 99) * 1e3:.2f} ms "
            f"(raw round trip p50 {np.median(raw) * 1e3:.2f} ms)"
        )
        figure(f"lockstep, {n} agent processes", rate, "steps/s", target=f">= {target} steps/s" if target else "", met=rate >= target if target else None)
        if n == 4:
            tick = float(np.median(lat)) * 1e3
            figure("lockstep tick -> twist, 4 agent processes, p50", tick, "ms", baseline=float(np.median(raw)) * 1e3, baseline_name="raw Zenoh round trip",
                   ratio=tick / (float(np.median(raw)) * 1e3), ratio_name="the raw round trip", target="p50 <= 1 ms", met=tick <= 1.0)  # fmt: skip
    # where the 4-agent tick goes: the same tick with fewer agents sharing the 2 cores (the step and the hops stay)
    alone = {}
    for n in (2,):  # (a swarm has at least 2 robots)
        rate, lat = lockstep(n, 150 if args.quick else 400)
        alone[n] = float(np.median(lat)) * 1e3
        print(f"lockstep, {n:2d} agent processes: {rate:6.1f} steps/s; tick -> twist p50 {alone[n]:.2f} ms, "
              f"p99 {np.percentile(lat, 99) * 1e3:.2f} ms (one agent per core: the tick without two more agents' steps on {os.cpu_count()} cores)")  # fmt: skip
        figure(f"lockstep tick -> twist, {n} agent processes, p50", alone[n], "ms", baseline=float(np.median(raw)) * 1e3,
               baseline_name="raw Zenoh round trip", ratio=alone[n] / (float(np.median(raw)) * 1e3), ratio_name="the raw round trip")  # fmt: skip
    for n in (16, 32) if args.quick else (16, 32, 48, 64):
        share, periods, missed = realtime(n, 12.0 if args.quick else 25.0)
        print(f"real time, {n:3d} agent processes at 64 ms: {100 * share:.2f}% missed periods ({missed} of {periods}) {'OK' if share < 0.01 else 'over 1%'}")
        figure(f"real time, {n} agent processes, missed control periods", 100 * share, "%", target="< 1 %", met=share < 0.01)


if __name__ == "__main__":
    main()
