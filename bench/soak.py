"""Soak: 256 robots in real time for 10 minutes, recorded, every process's memory watched.

The swarm is ``deploy/scenarios/grid-256.toml`` (256 robots on a jittered 1 m grid, range-limited graph
1.6 m: up to 8 neighbours, Bayesian, 512 particles per neighbour), run as a lab would run it for hours,
each part its own process on one router: ``swarm router``, ``swarm record`` (its own process, so that its
memory and backlog are its own) and ``swarm sim --realtime --agents-per-process 128 --connect`` (the
simulator and two agent hosts of 128 robots each: one per core). Nothing is injected: this is the swarm's
steady state over minutes.

Figures (written to ``--out``/soak.txt and printed):

- missed control periods (an agent loop waking a period or more late), from the agents' final status
  lines, as a share of all periods; the simulator's missing and stale twists and deadman stops;
- sequence gaps per key kind (``obs``, ``odom``, ``cmd_vel``, ``belief``, ``pose``, ``clock``), from the
  recorder's per-channel counts (a gap is a message the recorder never heard);
- resident memory (VmRSS, and its anonymous part RssAnon) of every process at start (once the simulator has heard
  every agent), middle and end of the run; the bound: **no process's anonymous memory grows by more than 10 % +
  16 MiB from the middle to the end** (the first half holds the warm-up: caches, the recorder's channels). File
  pages are left out of the bound, said beside it: the simulator's pose history is a mapped file (its page cache,
  which the kernel writes back and reclaims), the recorder's index a file it appends to;
- the recorder's backlog (samples received, not yet written; its status lines, every 10 s), the
  recording's size per minute.

Bounds (the verdict, exit 1 past any): missed periods <= 1 %, recording gaps <= 0.1 %, the memory bound
above, exit 0, no process left.

    python bench/soak.py [--minutes 10] [--robots 256] [--per-process 128] [--out bench/results/soak]
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from datetime import datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.config.runtime import free_tcp_port  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from procs import cpu_model, memory, proc_table, swarm_command, tree  # noqa: E402  (bench/procs.py)

SWARM = [sys.executable, "-m", "services.cli"]
SCENARIO = ROOT / "deploy" / "scenarios" / "grid-256.toml"
GROWTH_SHARE, GROWTH_BYTES = 0.10, 16 << 20  # the stated bound on the middle -> end growth of every process
MISSED_BOUND = 0.01  # the share of control periods the agents may miss
GAP_BOUND = 0.001  # the share of messages the recorder may never hear
KINDS = ("clock", "obs", "odom", "cmd_vel", "belief", "pose")








def soak_processes(roots: list[int]) -> dict[int, str]:
    """pid -> role of every live process the soak started (``roots``) and their descendants."""
    table = proc_table()
    out = {}
    for pid in tree(roots, table):
        words = table[pid][2]
        cmd = swarm_command(words)
        if cmd == "?":
            out[pid] = " ".join(words)[:36]
        elif cmd == "agent":
            robots = words[words.index("--robot") + 1] if "--robot" in words else "?"
            out[pid] = f"agent host {pid}" if robots == "?" else f"agent host ({len(robots.split(','))} robots from {robots.split(',')[0]})"
        else:
            out[pid] = {"sim": "swarm sim (launcher)", "simulator": "simulator"}.get(cmd, cmd)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--robots", type=int, default=256, help="256: deploy/scenarios/grid-256.toml; else the same grid, this many robots")
    ap.add_argument("--per-process", type=int, default=128, help="robots per agent host (default 128: two hosts at 256)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "soak")
    ap.add_argument("--sample-every", type=float, default=5.0, help="[s] between memory samples")
    a = ap.parse_args()
    seconds = a.minutes * 60.0
    a.out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="swarm-soak-"))
    rec_path = work / "soak.mcap"
    scenario = SCENARIO
    if a.robots != 256:  # the same jittered 1 m grid and range-limited graph, smaller
        from bus import realtime_scenario  # noqa: PLC0415  (bench/bus.py: the grid of the real-time figures)

        from services.config.scenario import encode_scenario

        scenario = work / f"grid-{a.robots}.toml"
        scenario.write_text(encode_scenario(realtime_scenario(a.robots)))
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    swarm = f"soak{os.getpid()}"
    bus = ["--connect", ep, "--mode", "client"]
    logs = {n: open(work / f"{n}.log", "w") for n in ("router", "record", "sim")}
    router = subprocess.Popen([*SWARM, "router", "--listen", ep], stdout=logs["router"], stderr=subprocess.STDOUT)
    time.sleep(2.0)
    recorder = subprocess.Popen([*SWARM, "record", str(rec_path), "--swarm", swarm, *bus], stdout=logs["record"], stderr=subprocess.STDOUT)
    sim = subprocess.Popen([*SWARM, "sim", "--scenario", str(scenario), "--realtime", "--duration", f"{seconds:g}", "--agents-per-process",
                            str(a.per_process), "--swarm", swarm, "--out", str(work / "sim"), "--force", "--quiet", "--log-level", "info",
                            "--connect", ep], stdout=logs["sim"], stderr=subprocess.STDOUT)  # fmt: skip
    procs = {"router": router, "record": recorder, "sim": sim}
    roots = [p.pid for p in procs.values()]
    t_start = time.monotonic()
    samples: list[tuple[float, dict[int, tuple[str, int, int]]]] = []  # (s since every host was up, pid -> (role, rss, anon))
    sizes: list[tuple[float, int]] = []
    up_at: float | None = None
    try:
        while sim.poll() is None:
            time.sleep(a.sample_every)
            if sim.poll() is not None:
                break  # a sample now would miss the swarm's processes: the end is the last sample with them
            now = time.monotonic()
            if up_at is not None and now - up_at > seconds - 2 * a.sample_every:
                continue  # the run's end is near: the launcher's plots and analysis after it are not the soak's steady state
            if up_at is None:
                text = (work / "sim.log").read_text(errors="replace")
                if re.search(r"all \d+ agents are up", text):
                    up_at = now
                    print(f"every agent host up after {now - t_start:.0f} s; soaking {seconds:.0f} s", flush=True)
                continue
            pids = soak_processes(roots)
            samples.append((now - up_at, {p: (role, *(memory(p) or (0, 0))) for p, role in pids.items()}))
            size = rec_path.stat().st_size if rec_path.exists() else 0
            sizes.append((now - up_at, size))
            if len(samples) % 12 == 0:
                total = sum(v[1] for v in samples[-1][1].values())
                print(f"  {now - up_at:5.0f} s: {len(pids)} processes, {total / 2**20:.0f} MiB resident, recording {size / 1e6:.1f} MB", flush=True)
            if now - t_start > seconds + 600:
                print("the run overran its duration by 10 minutes: stopping it", flush=True)
                break
    finally:
        for name in ("sim", "record", "router"):
            p = procs[name]
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(60)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
            time.sleep(1.0)  # the recorder hears the last messages before the router goes
        for f in logs.values():
            f.close()
        left = soak_processes(roots + [pid for _, smp in samples[-1:] for pid in smp])
        for pid in left:
            os.kill(pid, signal.SIGKILL)
    return report(a, work, samples, sizes, {n: p.returncode for n, p in procs.items()}, left)


def report(a: argparse.Namespace, work: Path, samples, sizes, codes: dict[str, int | None], left: dict[int, str]) -> int:  # type: ignore[no-untyped-def]
    sim_log = (work / "sim.log").read_text(errors="replace")
    rec_log = (work / "record.log").read_text(errors="replace")
    lines = [f"# python bench/soak.py --minutes {a.minutes:g} --robots {a.robots} --per-process {a.per_process}",
             f"{datetime.now():%Y-%m-%d %H:%M}; {cpu_model()}, {os.cpu_count()} cores; python {platform.python_version()}; "
             f"{a.robots} robots (grid, range-limited graph), real time, {a.minutes:g} min, recorded by its own swarm record"]  # fmt: skip
    ok = True
    # the agents' final status lines
    finals = re.findall(r"final periods (\d+), .*?missed periods (\d+), seq gaps (\d+)", sim_log)
    periods = sum(int(p) for p, _, _ in finals)
    missed = sum(int(m) for _, m, _ in finals)
    gaps_in = sum(int(g) for _, _, g in finals)
    verdict = [ln for ln in sim_log.splitlines() if ln.startswith("run ")]
    twists = re.search(r"twists (\d+), missing (\d+), stale (\d+), deadman stops (\d+)", sim_log)
    lines.append(f"swarm sim exit {codes['sim']}: {verdict[-1] if verdict else 'no verdict'}")
    if twists:
        lines.append(f"twists {twists[1]}, missing {twists[2]}, stale {twists[3]}, deadman stops {twists[4]}")
    share = missed / periods if periods else float("nan")
    lines.append(f"control periods {periods} over {len(finals)} agents, missed {missed} ({100 * share:.3f} %; bound {100 * MISSED_BOUND:g} %), "
                 f"input sequence gaps at the agents {gaps_in}")  # fmt: skip
    if not share <= MISSED_BOUND:
        ok = False
        lines.append("  MISSED PERIODS PAST THE BOUND: the machine does not keep this swarm in real time")
    # the recorder
    per_kind: dict[str, list[int]] = defaultdict(lambda: [0, 0])
    for topic, n, g in re.findall(r"^\s+(\S+): (\d+) messages, (\d+) sequence gaps", rec_log, re.M):
        kind = topic.rsplit("/", 1)[-1]
        per_kind[kind][0] += int(n)
        per_kind[kind][1] += int(g)
    lines.append(f"swarm record exit {codes['record']}; messages and sequence gaps per key kind (gap share):")
    for kind in KINDS:
        n, g = per_kind.get(kind, [0, 0])
        lines.append(f"  {kind:8s} {n:10d} messages {g:8d} gaps ({100 * g / max(n + g, 1):.3f} %)")
    n_all, g_all = sum(per_kind[k][0] for k in KINDS if k in per_kind), sum(per_kind[k][1] for k in KINDS if k in per_kind)
    gap_share = g_all / max(n_all + g_all, 1)
    lines.append(f"  all kinds: {n_all} messages, {g_all} never heard ({100 * gap_share:.3f} %; bound {100 * GAP_BOUND:g} %)")
    if gap_share > GAP_BOUND:
        ok = False
        lines.append("  RECORDING GAPS PAST THE BOUND: the recorder does not keep up with this swarm")
    backlogs = [int(b) for b in re.findall(r"backlog \d+ \(max (\d+) since the last status", rec_log)]
    if backlogs:
        lines.append(f"recorder backlog per 10 s window: median {statistics.median(backlogs):.0f}, max {max(backlogs)} samples "
                     f"({len(backlogs)} windows)")  # fmt: skip
    if sizes:
        per_min = []
        for m in range(1, int(sizes[-1][0] // 60) + 1):
            at = [s for t, s in sizes if t <= 60 * m]
            before = [s for t, s in sizes if t <= 60 * (m - 1)] or [0]
            per_min.append((at[-1] - before[-1]) / 1e6)
        lines.append(f"recording size per minute [MB]: {', '.join(f'{x:.1f}' for x in per_min)}; final {sizes[-1][1] / 1e6:.1f} MB")
    # memory
    if len(samples) >= 3:
        first, mid, last = samples[0], samples[len(samples) // 2], samples[-1]
        lines.append(f"memory [MiB] at {first[0]:.0f} s / {mid[0]:.0f} s / {last[0]:.0f} s, resident (of it anonymous); bound: "
                     f"anonymous middle -> end <= +{100 * GROWTH_SHARE:.0f} % + {GROWTH_BYTES >> 20} MiB")  # fmt: skip
        for pid, (role, r_end, a_end) in sorted(last[1].items(), key=lambda kv: kv[1][0]):
            _, r0, a0 = first[1].get(pid, (role, 0, 0))
            _, rm, am = mid[1].get(pid, (role, 0, 0))
            within = a_end <= am * (1 + GROWTH_SHARE) + GROWTH_BYTES
            ok &= within
            cells = "  ".join(f"{r / 2**20:6.1f} ({an / 2**20:6.1f})" for r, an in ((r0, a0), (rm, am), (r_end, a_end)))
            lines.append(f"  {role:36s} {cells}  {'within' if within else 'GROWS PAST THE BOUND'}")
    else:
        ok = False
        lines.append("too few memory samples (the run did not come up)")
    lines.append(f"processes left after the stop: {len(left)}" + (f" ({', '.join(left.values())}: killed)" if left else ""))
    ok &= not left and codes["sim"] == 0
    lines.append("soak: " + ("PASSED" if ok else "FAILED"))
    text = "\n".join(lines)
    print(text)
    (a.out / "soak.txt").write_text(text + "\n")
    for name in ("sim", "record"):
        (a.out / f"{name}.log.tail").write_text("\n".join((work / f"{name}.log").read_text(errors="replace").splitlines()[-60:]) + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
