"""Agent hosts: lockstep steps per second at 32, 64 and 128 robots, several robots' agents per process,
beside one agent process per robot measured in the same run.

The swarm of ``bench/bus.py``'s real-time figure: robots on a jittered 1 m grid, range-limited graph
(1.6 m: up to 8 neighbours), Bayesian, 512 particles per neighbour; lockstep through an embedded router
(``swarm sim``'s topology: ``services.launch.sim.launch``). For each swarm size, the rate with each
``--agents-per-process`` K tried (N, N/2, N/4: the best is reported) and with K = 1. A measurement starts
once every agent is up and ``WARMUP`` steps are done, and lasts at most ``--cap`` seconds of wall time (the
run is stopped there); start-up is not counted. Beside each rate: CPU per step of the launcher (simulator
and embedded router) and of the agent processes (steadier than the rate on a shared machine), and the
load average.

With ``--realtime``: real time at the 64 ms period instead, the share of missed control periods (an agent
loop waking a period or more late) at 64, 128 and 256 robots with K = N/2 (two agent processes, one per
core), beside one process per robot at 64 (larger swarms of one process per robot do not come up on
2 cores); counted once every robot's agent has logged its first status line. Target: 256 robots under 1 %.

    python bench/agent_host.py [--quick] [--robots 32,64,128] [--per-process auto|K,K,...] [--cap 30]
    python bench/agent_host.py --realtime [--robots 64,128,256] [--seconds 30]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgspec
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bus import realtime, realtime_scenario  # noqa: E402  (the same swarm as bus.py's real-time figure)
from figures import figure  # noqa: E402  (bench/figures.py)
from procs import cpu_model  # noqa: E402  (bench/procs.py)

from agents.core.kinematics import DEFAULT_DT  # noqa: E402
from services.launch.sim import LaunchSettings, launch  # noqa: E402

WARMUP = 20  # steps before the measurement starts
TARGETS = {32: 200.0, 64: 100.0}  # [steps/s]


def _cpu(pid: int) -> float:
    """User + system CPU seconds of a process so far (0 once it is gone)."""
    try:
        fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _own_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def lockstep_rate(n: int, per_process: int, cap: float) -> dict[str, float]:
    """Steps/s of a lockstep run of ``n`` robots, ``per_process`` per agent process, and CPU per step [ms] of the
    launcher (simulator + embedded router) and of the agent processes, over the measured window."""
    scn = realtime_scenario(n)
    scn = msgspec.structs.replace(scn, duration=20_000 * DEFAULT_DT)  # more than any cap: the run is stopped
    stop = threading.Event()
    stamps: dict[int, float] = {}
    pids: list[int] = []
    cpu: dict[int, tuple[float, float]] = {}

    def progress(k: int, t: float, pose: np.ndarray) -> None:
        now = time.perf_counter()
        stamps[k] = now
        if k == WARMUP:
            cpu[k] = (_own_cpu(), sum(_cpu(p) for p in pids))
        elif k > WARMUP and now - stamps[WARMUP] >= cap:
            cpu[k] = (_own_cpu(), sum(_cpu(p) for p in pids))
            stop.set()

    with tempfile.TemporaryDirectory() as d:
        res = launch(LaunchSettings(scenario=scn, out=Path(d), agents_per_process=per_process, wait_agents=300.0), stop, progress=progress,
                     on_agents=lambda procs: pids.extend(p.pid for p in procs))  # fmt: skip
    missing = res.stats.get("missing_twists", 0)
    if missing:
        print(f"  (n={n}, K={per_process}: {missing} twists missing)", flush=True)
    k1 = max(stamps)
    if k1 <= WARMUP or k1 not in cpu:
        return {"rate": 0.0, "steps": 0, "seconds": 0.0, "sim_cpu": float("nan"), "agents_cpu": float("nan")}
    steps = k1 - WARMUP
    seconds = stamps[k1] - stamps[WARMUP]
    (s0, a0), (s1, a1) = cpu[WARMUP], cpu[k1]
    return {"rate": steps / seconds, "steps": steps, "seconds": seconds, "sim_cpu": 1e3 * (s1 - s0) / steps, "agents_cpu": 1e3 * (a1 - a0) / steps}


def _line(n: int, k: int, m: dict[str, float]) -> str:
    procs = -(-n // k)
    who = "one process per robot" if k == 1 else f"{k:3d} per process ({procs} processes)"
    return (f"  {n} robots, {who}: {m['rate']:7.1f} steps/s ({m['steps']} steps in {m['seconds']:.1f} s); CPU per step: "
            f"simulator + router {m['sim_cpu']:.1f} ms, agents {m['agents_cpu']:.1f} ms; load average {os.getloadavg()[0]:.1f}")  # fmt: skip


def neighbours(n: int) -> str:
    a = realtime_scenario(n).world_config().adjacency
    deg = a.sum(axis=1)  # type: ignore[union-attr]
    return f"{deg.mean():.1f} neighbours on average (max {deg.max()}, {int(deg.sum())} filters of 512 particles)"


def realtime_figures(sizes: list[int], seconds: float, baseline: bool, per_process: str) -> None:
    """Missed periods at the 64 ms period per swarm size, hosted (K = N/2 unless given) and one process per robot at 64."""
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores, python {sys.version.split()[0]}, numpy {np.__version__}; real time, {seconds:g} s per run", flush=True)
    rows = []
    for n in sizes:
        print(f"{n} robots: {neighbours(n)}", flush=True)
        ks = [max(2, n // 2)] if per_process == "auto" else [int(x) for x in per_process.split(",")]
        for k in ks + ([1] if baseline and n <= 64 else []):
            t0 = time.perf_counter()
            share, periods, missed = realtime(n, seconds, per_process=k)
            who = "one process per robot" if k == 1 else f"{k:3d} per process ({-(-n // k)} processes)"
            print(f"  {n} robots, {who}: {100 * share:.2f}% missed periods ({missed} of {periods}); "
                  f"{time.perf_counter() - t0:.0f} s wall; load average {os.getloadavg()[0]:.1f}", flush=True)  # fmt: skip
            rows.append((n, k, share))
    print("\nsummary (missed control periods at 64 ms)")
    for n, k, share in rows:
        who = "one process per robot" if k == 1 else f"K = {k}"
        target = f"; target < 1%: {'met' if share < 0.01 else 'MISSED'}" if n == 256 and k > 1 else ""
        print(f"  {n:3d} robots, {who}: {100 * share:.2f}%{target}")
        if k > 1:
            figure(f"real time, {n} hosted robots, {-(-n // k)} processes, missed control periods", 100 * share, "%",
                   target="< 1 %" if n == 256 else "", met=share < 0.01 if n == 256 else None)  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="32 and 64 robots, 10 s per measurement")
    ap.add_argument("--robots", default=None, help="swarm sizes (default 32,64,128)")
    ap.add_argument("--per-process", default="auto", help="K values to try (default: N, N/2 and N/4)")
    ap.add_argument("--cap", type=float, default=None, help="wall seconds per measurement (default 30; --quick 10)")
    ap.add_argument("--no-baseline", action="store_true", help="skip one process per robot")
    ap.add_argument("--realtime", action="store_true", help="missed periods in real time (default sizes 64,128,256)")
    ap.add_argument("--seconds", type=float, default=30.0, help="--realtime: simulated seconds per run (default 30)")
    args = ap.parse_args()
    if args.realtime:
        realtime_figures([int(x) for x in (args.robots or "64,128,256").split(",")], args.seconds, not args.no_baseline, args.per_process)
        return
    sizes = [int(x) for x in (args.robots or ("32,64" if args.quick else "32,64,128")).split(",")]
    cap = args.cap or (10.0 if args.quick else 30.0)
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores, python {sys.version.split()[0]}, numpy {np.__version__}; cap {cap:g} s per measurement", flush=True)
    rows = []
    for n in sizes:
        print(f"{n} robots: {neighbours(n)}", flush=True)
        ks = sorted({n, max(2, n // 2), max(2, n // 4)}, reverse=True) if args.per_process == "auto" else [int(x) for x in args.per_process.split(",")]
        best = (0.0, 0)
        for k in ks:
            m = lockstep_rate(n, k, cap)
            print(_line(n, k, m), flush=True)
            best = max(best, (m["rate"], k))
        base = None
        if not args.no_baseline:
            m = lockstep_rate(n, 1, cap)
            print(_line(n, 1, m), flush=True)
            base = m["rate"]
        rows.append((n, best, base))
    print("\nsummary (lockstep steps/s; x real time at dt 64 ms)")
    for n, (rate, k), base in rows:
        target = TARGETS.get(n)
        verdict = f"; target >= {target:g}: {'met' if rate >= target else 'MISSED'}" if target else ""
        vs = f", one process per robot {base:.1f} ({rate / base:.1f}x)" if base else ""
        print(f"  {n:3d} robots: best K = {k} ({-(-n // k)} processes) {rate:.1f} steps/s = {rate * DEFAULT_DT:.1f}x real time{vs}{verdict}")
        figure(f"lockstep, {n} hosted robots, the best K of N, N/2, N/4", rate, "steps/s", baseline=base, baseline_name="one process per robot",
               ratio=rate / base if base else None, ratio_name="one process per robot",
               target=f">= {target:g} steps/s" if target else "", met=rate >= target if target else None)  # fmt: skip


if __name__ == "__main__":
    main()
