"""Chaos: a mixed swarm under seeded faults for minutes, and what it survived, read from the robots themselves.

The swarm: 2 Khepera IIIs (fake, in this process: :class:`services.real.fakes.lab.FakeLab`, seen by its fake
SwisTrack at 30 Hz) and 6 simulated robots, real time, Bayesian. It is run as a lab runs it, every part its
own process: ``swarm router`` (this driver's), ``swarm record`` (this driver's: a new file after each of its
faults), and ``swarm lab LAB.toml --connect ROUTER --restart 1000``: the tracker, a gateway per Khepera, the
simulator, ``swarm sense`` and eight agents, each started again by the lab when it exits. Between each
gateway and its robot sits a :class:`~services.real.fakes.proxy.CuttableLink` (the serial-to-TCP bridge).

A seeded driver injects, every ``--mean-gap`` seconds on average (uniform 0.5x..1.5x; faults overlap when one
outlasts the gap), one fault drawn at random (a part, each as likely; then which one of it; then how):

- a lab process (an agent, the simulator, the tracker, a gateway, ``swarm sense``): SIGKILL, SIGTERM (both:
  the lab starts it again after 1 s) or SIGSTOP for 1-4 s, then SIGCONT;
- the router: SIGKILL, started again on its port after 1-4 s; or SIGSTOP for 1-3 s;
- the recorder: SIGKILL or SIGTERM, a new one (a new file) after 1-3 s;
- a robot's link: cut for 1-5 s, then healed.

The last ``--tail`` seconds have no fault. Checked at the end (each a line of the report; any failure: exit 1):

- **processes left**: none of the lab's session, nor the router and recorders, once everything was stopped;
- **wheel commands over the limits** (read from each fake robot's own log of every ``D`` it received): above
  ``max_speed``, or a change between two commands above one acceleration step (``max_accel`` / ``odom_rate``)
  that is not a stop;
- **driving after a deadman**: while a real robot's commands could not reach its gateway (its agent killed or
  stopped, the router killed or stopped), every command from ``cmd_timeout`` + 0.3 s on is zero; (a robot whose
  own link or gateway is faulted receives nothing: it keeps its last speeds, as the firmware does; the longest
  such stretch while moving is reported as *unattended*);
- **every fault visible**: as a gap on its keys in the recording (for the recorder's own faults: a hole between
  two files), and in the counters: each kill of a lab process in the lab's restarts, each link cut in the
  gateway's ``links_lost``;
- **the recording recovers**: every file is read back (a killed recorder's with ``--recover``);
- **the swarm converges after the last fault**: the lab's final RMSE below ``--converged`` m;
- **the exit status says faults happened**: ``swarm lab`` exits 1, ``run INCOMPLETE`` with its restarts.

Figures: faults injected by kind, recovered, time to recover (from the fault's end: its restart, SIGCONT or
heal; to every affected key flowing again, heard live by this driver; for the recorder, from its successor's start to
its first message written) p50 and max, processes left, wheel
commands over the limit, messages lost by key kind (the recorder's sequence gaps and the holes between files).

    python bench/chaos.py [--minutes 5] [--seed 0] [--mean-gap 8] [--tail 60] [--out bench/results/chaos]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import random
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import msgspec  # noqa: E402
import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from schemas.keys import Keys  # noqa: E402
from services.config.lab import Lab, RobotEntry, encode_lab, load_lab  # noqa: E402
from services.config.runtime import free_port_run, free_tcp_port  # noqa: E402
from services.config.settings import convert  # noqa: E402
from services.config.zenoh_config import ZenohOptions, make_config  # noqa: E402
from services.real.fakes.lab import FakeLab, FakeLabSettings  # noqa: E402
from services.real.fakes.proxy import CuttableLink  # noqa: E402
from services.real.gateways.khepera import wheel_units  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from procs import cpu_model, proc_table  # noqa: E402  (bench/procs.py)

SWARM = [sys.executable, "-m", "services.cli"]
EXAMPLE = ROOT / "deploy" / "labs" / "mixed-2real-2sim.toml"
DEADMAN_SLACK = 0.3  # [s] past cmd_timeout: the gateway's period (50 ms) and a loaded machine's scheduling
GAP = 0.4  # [s] a key silent this long (every key here flows at >= 3 Hz) shows a fault
SIM_POSES = [(0.9, 1.0, -2.5), (-1.1, 0.9, -1.0), (0.1, 1.2, 1.0), (1.2, 0.1, 3.0), (-1.2, -0.1, 0.3), (0.2, -1.2, 1.6)]


@dataclass
class Fault:
    target: str  # "agent r3", "simulator", "tracker", "gateway r0", "sense", "router", "recorder", "link r0"
    kind: str  # SIGKILL, SIGTERM, SIGSTOP, cut
    length: float  # [s] SIGSTOP or cut: until SIGCONT or heal; router, recorder killed: until started again
    at: float = 0.0  # monotonic, injected
    wall: float = 0.0  # time.time() at ``at`` (the recording's clock)
    end: float | None = None  # monotonic: SIGCONT, heal, restart (a lab process: its new process seen)
    recovered: float | None = None  # monotonic: every affected key heard again after ``end``
    keys: list[str] = field(default_factory=list)  # "r3/cmd_vel", ...: what must stop and flow again
    skipped: str = ""  # why it was not injected (its process was being restarted)

    @property
    def label(self) -> str:
        return f"{self.kind} {self.target}"


@dataclass
class ChaosSettings:
    minutes: float = 5.0  # of faults, from when every robot is seen
    tail: float = 60.0  # [s] after the last fault, none
    mean_gap: float = 8.0  # [s] between faults
    seed: int = 0
    converged: float = 0.25  # [m] the final RMSE the swarm must be below
    out: Path = ROOT / "bench" / "results" / "chaos"
    restart: int = 1000
    work: Path | None = None  # logs and recordings (default: a new temporary folder)


def chaos_lab(example: Lab, swistrack: int, links: dict[str, int], swarm: str, duration: float) -> Lab:
    """The example lab's two Khepera IIIs (behind the links) and six simulated robots, at these endpoints."""
    robots = []
    for r in example.real():
        robots.append(msgspec.structs.replace(r, khepera=f"127.0.0.1:{links[r.name]}"))
    for i, pose in enumerate(SIM_POSES):
        robots.append(RobotEntry(name=f"r{len(robots)}", kind="sim", pose=pose))
    tracker = msgspec.structs.replace(example.tracker, swistrack=f"127.0.0.1:{swistrack}")
    return msgspec.structs.replace(example, name="chaos", robots=robots, tracker=tracker, swarm=swarm, duration=duration)


@contextmanager
def fake_lab(lab: Lab, seed: int) -> Iterator[tuple[FakeLab, dict[str, CuttableLink]]]:
    """The lab's real robots as fake Khepera IIIs and the fake camera, each robot behind a cuttable link."""
    real = lab.real()
    base = free_port_run(len(real))
    s = convert({"robots": [r.name for r in real], "poses": {r.name: list(r.pose) for r in real if r.pose is not None}, "swistrack_port": 0,
                 "khepera_ports": {r.name: base + i for i, r in enumerate(real)}, "ids": {r.name: r.tracker_id for r in real},
                 "layout": lab.tracker.layout, "units": lab.tracker.units, **msgspec.to_builtins(lab.fake)}, FakeLabSettings)  # fmt: skip
    stop = threading.Event()
    with ExitStack() as stack:
        fl = stack.enter_context(FakeLab(s, np.random.default_rng(seed)))
        links = {r.name: stack.enter_context(CuttableLink(("127.0.0.1", base + i))) for i, r in enumerate(real)}
        threads = [threading.Thread(target=fl.serve, args=(stop,), name="fake-lab", daemon=True)]
        threads += [threading.Thread(target=link.serve, args=(stop,), name=f"link-{n}", daemon=True) for n, link in links.items()]
        for t in threads:
            t.start()
        try:
            yield fl, links
        finally:
            stop.set()
            for t in threads:
                t.join(10)


class Heard:
    """Every key of the swarm heard by this driver (a session of its own on the router): receive times per key."""

    def __init__(self, keys: Keys) -> None:
        self.keys = keys
        self.times: dict[str, list[float]] = defaultdict(list)
        self._lock = threading.Lock()

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            robot, kind = self.keys.parse(str(sample.key_expr))
        except ValueError:
            return
        with self._lock:
            self.times[f"{robot}/{kind}"].append(time.monotonic())

    def first_after(self, key: str, t: float) -> float | None:
        with self._lock:
            ts = self.times.get(key, [])
            i = np.searchsorted(ts, t, side="right") if ts else 0
            return ts[i] if i < len(ts) else None

    def seen(self, key: str) -> bool:
        with self._lock:
            return bool(self.times.get(key))




def lab_child(lab_pid: int, target: str) -> int | None:
    """The pid of the lab's process for ``target`` ("agent r3", "gateway r0", "simulator", "tracker", "sense")."""
    what, _, robot = target.partition(" ")
    for pid, (ppid, _, args) in proc_table().items():
        if ppid != lab_pid or "services.cli" not in args:
            continue
        cmd = args[args.index("services.cli") + 1]
        if what == "agent" and cmd == "agent" and args[args.index("--robot") + 1] == robot:
            return pid
        if what == "gateway" and cmd == "gateway" and any(a.endswith(f"gateway-{robot}.toml") for a in args):
            return pid
        if what == cmd and what in ("simulator", "tracker", "sense"):
            return pid
    return None


def affected_keys(target: str, lab: Lab) -> list[str]:
    """The keys a fault of ``target`` silences (heard again: recovered)."""
    real = [r.name for r in lab.real()]
    sim = [r.name for r in lab.simulated()]
    what, _, robot = target.partition(" ")
    if what == "agent":
        return [f"{robot}/cmd_vel"]
    if what == "gateway" or what == "link":
        return [f"{robot}/odom"]
    if what == "tracker":
        return [f"{r}/pose" for r in real]
    if what == "simulator":
        return [f"{r}/pose" for r in sim]
    if what == "sense":
        return [f"{r}/obs" for r in lab.names()]
    return [f"{r}/cmd_vel" for r in lab.names()] + [f"{r}/pose" for r in lab.names()]  # router, recorder: everything


class Chaos:
    def __init__(self, s: ChaosSettings) -> None:
        self.s = s
        self.rng = random.Random(s.seed)
        self.work = s.work or Path(tempfile.mkdtemp(prefix="swarm-chaos-"))
        self.work.mkdir(parents=True, exist_ok=True)
        self.faults: list[Fault] = []
        self.recordings: list[tuple[Path, subprocess.Popen, float, float | None]] = []  # (file, process, started wall, ended wall)
        self.router: subprocess.Popen | None = None
        self.routers: list[subprocess.Popen] = []
        self.recorder: subprocess.Popen | None = None
        self.lock = threading.Lock()
        self.recorder_restarts = 0  # recorders that ended on their own (one started while the router was down) and were started again
        self._ending = threading.Event()

    # -- the driver's own processes -------------------------------------------------------------------------------
    def start_router(self) -> None:
        with open(self.work / "router.log", "a") as f:
            self.router = subprocess.Popen([*SWARM, "router", "--listen", self.endpoint], stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
        self.routers.append(self.router)

    def start_recorder(self) -> None:
        path = self.work / f"rec-{len(self.recordings):03d}.mcap"
        with open(self.work / "record.log", "a") as f:
            p = subprocess.Popen([*SWARM, "record", str(path), "--swarm", self.swarm, "--connect", self.endpoint, "--mode", "client"],
                                 stdout=f, stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip
        self.recorder = p
        self.recordings.append((path, p, time.time(), None))

    def supervise_recorder(self) -> None:
        """As a service manager would: a recorder that ended on its own (a client session cannot open while the router
        is down: exit 2) is started again after 1 s, until the run ends."""
        while not self._ending.wait(1.0):
            with self.lock:
                if self._ending.is_set() or self.recorder is None or self.recorder.poll() is None:
                    continue
                path, p, started, _ = self.recordings[-1]
                self.recordings[-1] = (path, p, started, time.time())
                self.recorder_restarts += 1
                self.start_recorder()

    def end_recorder(self, sig: int) -> None:
        assert self.recorder is not None
        self.recorder.send_signal(sig)
        path, p, started, _ = self.recordings[-1]
        self.recordings[-1] = (path, p, started, time.time())
        try:
            p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()

    # -- faults ---------------------------------------------------------------------------------------------------
    def draw(self, lab: Lab) -> Fault:
        r = self.rng
        real = [x.name for x in lab.real()]
        # a part first, then which one: eight agents do not make an agent's fault eight times as likely as the router's
        part = r.choice(["agent", "simulator", "tracker", "sense", "gateway", "router", "recorder", "link"])
        target = {"agent": f"agent {r.choice(lab.names())}", "gateway": f"gateway {r.choice(real)}", "link": f"link {r.choice(real)}"}.get(part, part)
        if target.startswith("link"):
            return Fault(target, "cut", r.uniform(1.0, 5.0))
        if target == "router":
            return Fault(target, r.choice(["SIGKILL", "SIGSTOP"]), r.uniform(1.0, 4.0) if r.random() < 0.5 else r.uniform(1.0, 3.0))
        if target == "recorder":
            return Fault(target, r.choice(["SIGKILL", "SIGTERM"]), r.uniform(1.0, 3.0))
        kind = r.choice(["SIGKILL", "SIGTERM", "SIGSTOP"])
        return Fault(target, kind, r.uniform(1.0, 4.0) if kind == "SIGSTOP" else 0.0)

    def inject(self, f: Fault, lab: Lab, lab_pid: int, links: dict[str, CuttableLink]) -> None:
        f.keys = affected_keys(f.target, lab)
        what, _, robot = f.target.partition(" ")
        sig = getattr(signal, f.kind, None)
        if what == "link":
            f.at, f.wall = time.monotonic(), time.time()
            links[robot].cut()
            threading.Timer(f.length, self._heal, args=(f, links[robot])).start()
        elif what == "router":
            assert self.router is not None
            f.at, f.wall = time.monotonic(), time.time()
            self.router.send_signal(sig)
            threading.Timer(f.length, self._router_back, args=(f,)).start()
        elif what == "recorder":
            f.at, f.wall = time.monotonic(), time.time()
            threading.Thread(target=self._recorder_fault, args=(f, sig), daemon=True).start()
        else:
            pid = lab_child(lab_pid, f.target)
            if pid is None:
                f.skipped = "its process was not running (being restarted)"
                return
            f.at, f.wall = time.monotonic(), time.time()
            os.kill(pid, sig)
            if f.kind == "SIGSTOP":
                threading.Timer(f.length, self._cont, args=(f, pid)).start()
            else:
                threading.Thread(target=self._await_restart, args=(f, lab_pid, pid), daemon=True).start()

    def _heal(self, f: Fault, link: CuttableLink) -> None:
        link.heal()
        f.end = time.monotonic()

    def _cont(self, f: Fault, pid: int) -> None:
        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass
        f.end = time.monotonic()

    def _router_back(self, f: Fault) -> None:
        assert self.router is not None
        if f.kind == "SIGSTOP":
            self.router.send_signal(signal.SIGCONT)
        else:
            self.router.wait()
            self.start_router()
        f.end = time.monotonic()

    def _recorder_fault(self, f: Fault, sig: int) -> None:
        with self.lock:
            self.end_recorder(sig)
            time.sleep(f.length)
            self.start_recorder()
            f.end = time.monotonic()

    def _await_restart(self, f: Fault, lab_pid: int, old: int) -> None:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            pid = lab_child(lab_pid, f.target)
            if pid is not None and pid != old:
                f.end = time.monotonic()
                return
            time.sleep(0.05)

    # -- the run --------------------------------------------------------------------------------------------------
    def run(self) -> int:
        s = self.s
        self.swarm = f"chaos{os.getpid()}"
        self.endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        example = load_lab(EXAMPLE)
        seconds = s.minutes * 60.0
        lab_proc: subprocess.Popen | None = None
        t0: float | None = None
        with fake_lab(example, s.seed) as (fl, links):
            lab = chaos_lab(example, fl.camera.port, {n: link.port for n, link in links.items()}, self.swarm, seconds + s.tail)
            self.lab = lab
            (self.work / "lab.toml").write_text(encode_lab(lab))
            self.start_router()
            time.sleep(2.0)
            heard = Heard(Keys(self.swarm))
            cfg = make_config(ZenohOptions(mode="client", connect=(self.endpoint,)))
            sess = zenoh.open(cfg)
            sub = sess.declare_subscriber(f"swarm/{self.swarm}/**", heard.on_sample)
            try:
                self.start_recorder()
                threading.Thread(target=self.supervise_recorder, name="recorder-supervisor", daemon=True).start()
                with open(self.work / "lab.out", "w") as out:
                    lab_proc = subprocess.Popen([*SWARM, "lab", str(self.work / "lab.toml"), "--connect", self.endpoint, "--restart", str(s.restart),
                                                 "--out", str(self.work / "lab"), "--quiet", "--log-level", "info"], stdout=out,
                                                stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip
                deadline = time.monotonic() + 180
                while not all(heard.seen(f"{n}/pose") and heard.seen(f"{n}/cmd_vel") for n in lab.names()):
                    if lab_proc.poll() is not None or time.monotonic() > deadline:
                        raise RuntimeError(f"the lab did not come up (status {lab_proc.poll()}): {(self.work / 'lab.out').read_text()[-3000:]}")
                    time.sleep(0.2)
                t0 = time.monotonic()
                print(f"every robot heard after {t0 - (deadline - 180):.0f} s; {seconds:.0f} s of faults, then {s.tail:.0f} s without", flush=True)
                next_at = t0 + self.rng.uniform(0.5, 1.5) * s.mean_gap
                while time.monotonic() < t0 + seconds:
                    if lab_proc.poll() is not None:
                        break
                    if time.monotonic() >= next_at:
                        f = self.draw(lab)
                        self.inject(f, lab, lab_proc.pid, links)
                        self.faults.append(f)
                        print(f"  {time.monotonic() - t0:6.1f} s: {f.label}" + (f" for {f.length:.1f} s" if f.length else "")
                              + (f" (skipped: {f.skipped})" if f.skipped else ""), flush=True)  # fmt: skip
                        next_at += self.rng.uniform(0.5, 1.5) * s.mean_gap
                    time.sleep(0.05)
                print("faults over; the tail", flush=True)
                lab_proc.wait(timeout=s.tail + 180)
            finally:
                if lab_proc is not None and lab_proc.poll() is None:
                    lab_proc.send_signal(signal.SIGINT)
                    try:
                        lab_proc.wait(60)
                    except subprocess.TimeoutExpired:
                        lab_proc.kill()
                        lab_proc.wait()
                time.sleep(2.0)  # every fault's timer has fired (none is longer than 5 s)
                self._ending.set()
                with self.lock:
                    if self.recorder is not None and self.recorder.poll() is None:
                        self.end_recorder(signal.SIGINT)
                sub.undeclare()
                sess.close()
                for r in self.routers:
                    if r.poll() is None:
                        r.send_signal(signal.SIGCONT)
                        r.send_signal(signal.SIGINT)
                        try:
                            r.wait(20)
                        except subprocess.TimeoutExpired:
                            r.kill()
                            r.wait()
            self.lab_status = lab_proc.returncode
            self.speed_logs = {n: list(k.speed_log) for n, k in fl.kheperas.items()}
            self.link_stats = {n: (link.cuts, link.connections, link.refused) for n, link in links.items()}
        self.heard = heard
        self.t0 = t0
        left = self.leftovers(lab_proc.pid)
        return self.report(left)

    def leftovers(self, lab_sid: int) -> list[str]:
        """Every process of the lab's session, the routers' and the recorders' still alive (each killed, after)."""
        sids = {lab_sid} | {p.pid for p in self.routers} | {p.pid for _, p, _, _ in self.recordings}
        out = []
        for pid, (_, sid, args) in proc_table().items():
            if sid in sids:
                out.append(f"{pid} {' '.join(args)[:120]}")
                os.kill(pid, signal.SIGKILL)
        return out

    # -- the report -----------------------------------------------------------------------------------------------
    def report(self, left: list[str]) -> int:
        s, lab = self.s, self.lab
        lines = [f"# python bench/chaos.py --minutes {s.minutes:g} --seed {s.seed} --mean-gap {s.mean_gap:g} --tail {s.tail:g}",
                 f"{datetime.now():%Y-%m-%d %H:%M}; {cpu_model()}, {os.cpu_count()} cores; python {platform.python_version()}",
                 f"swarm: {len(lab.real())} fake Khepera III + {len(lab.simulated())} simulated, {lab.controller}, real time; lab --restart {s.restart}"]  # fmt: skip
        failures: list[str] = []
        injected = [f for f in self.faults if not f.skipped]
        for f in injected:
            if f.end is not None:
                f.recovered = self.recovered_at(f)
        # first: a recorder's recovery is its successor's first message written (set there), not the bus's
        lost, holes, visible_missing, read_msgs = self.recording_checks(injected)
        lab_out = (self.work / "lab.out").read_text(errors="replace")
        verdict = next((ln for ln in reversed(lab_out.splitlines()) if ln.startswith("run ")), "no verdict")
        # faults by kind
        lines.append(f"faults injected: {len(injected)} ({len(self.faults) - len(injected)} skipped: their process was being restarted)")
        lines.append(f"  {'fault':22s} {'n':>3s} {'recovered':>9s} {'p50 [s]':>8s} {'max [s]':>8s}")
        groups: dict[str, list[Fault]] = defaultdict(list)
        for f in injected:
            groups[f"{f.kind} {f.target.split(' ')[0]}"].append(f)
        for name, fs in sorted(groups.items()):
            rec = [f.recovered - f.end for f in fs if f.recovered is not None and f.end is not None]
            lines.append(f"  {name:22s} {len(fs):3d} {len(rec):9d} {statistics.median(rec) if rec else math.nan:8.2f} {max(rec) if rec else math.nan:8.2f}")
        unrecovered = [f for f in injected if f.recovered is None]
        if unrecovered:
            failures.append("not recovered: " + ", ".join(f"{f.label} at {f.at - self.t0:.1f} s" for f in unrecovered))
        # processes left
        lines.append(f"processes left: {len(left)}")
        if left:
            failures.append("processes left: " + "; ".join(left))
        # the wheels
        over, unattended, after_deadman = self.wheels()
        lines.append(f"wheel commands over the limits: {over}; after a deadman: {after_deadman}; "
                     f"longest unattended drive (own link or gateway faulted, the firmware keeps its speeds): {unattended:.2f} s")  # fmt: skip
        if over:
            failures.append(f"{over} wheel commands over the limits")
        if after_deadman:
            failures.append(f"{after_deadman} wheel commands after a deadman")
        # the recording
        lines.append(f"recording: {len(self.recordings)} recorders, {read_msgs} messages read back; holes between files {holes}; "
                     f"recorders that ended on their own and were started again {self.recorder_restarts}")  # fmt: skip
        lines.append("messages lost by key kind (the recorder's sequence gaps): " + ", ".join(f"{k} {v}" for k, v in sorted(lost.items())))
        lines.append("messages sent while no recorder ran (the holes between files), by key kind: "
                     + (", ".join(f"{k} {v}" for k, v in sorted(self.in_holes.items())) or "none"))  # fmt: skip
        if visible_missing:
            failures.append("faults with no gap in the recording: " + ", ".join(visible_missing))
        # the counters
        counted = self.counter_checks(injected, lab_out)
        lines.extend(counted[0])
        failures.extend(counted[1])
        # convergence and the exit status
        rmse = self.final_rmse()
        lines.append(f"swarm lab: exit {self.lab_status}; {verdict[:300]}")
        lines.append(f"final RMSE {rmse:.3f} m (converged below {s.converged:g} m: {'yes' if rmse < s.converged else 'NO'})")
        if not rmse < s.converged:
            failures.append(f"final RMSE {rmse:.3f} m, not below {s.converged:g} m")
        if injected and not (self.lab_status == 1 and "run INCOMPLETE" in verdict):
            failures.append(f"swarm lab exited {self.lab_status} ({verdict[:120]}) after {len(injected)} faults")
        lines.append("chaos: " + ("PASSED" if not failures else "FAILED: " + "; ".join(failures)))
        text = "\n".join(lines)
        print(text)
        s.out.mkdir(parents=True, exist_ok=True)
        (s.out / "chaos.txt").write_text(text + "\n")
        (s.out / "faults.json").write_text(json.dumps([{"label": f.label, "at": f.at - self.t0, "length": f.length, "skipped": f.skipped,
            "end": None if f.end is None else f.end - self.t0, "recovered": None if f.recovered is None else f.recovered - self.t0}
            for f in self.faults], indent=1))  # fmt: skip
        self.failures = failures
        return 0 if not failures else 1

    def recovered_at(self, f: Fault) -> float | None:
        times = [self.heard.first_after(k, f.end) for k in f.keys]  # type: ignore[arg-type]
        return None if any(t is None for t in times) else max(times)  # type: ignore[type-var]

    def wheels(self) -> tuple[int, float, int]:
        """(commands over the speed or acceleration limit, longest unattended drive [s], nonzero commands after a deadman)."""
        g = self.lab.gateway_settings(self.lab.real()[0])
        vmax = max(abs(v) for v in wheel_units(g, (g.max_speed, g.max_speed)))
        step = g.max_accel / g.odom_rate * 1000.0 * g.units_per_mms
        over = 0
        after = 0
        unattended = 0.0
        for robot, log in self.speed_logs.items():
            prev = (0, 0)
            for _, left, right in log:
                if max(abs(left), abs(right)) > vmax + 1:
                    over += 1
                if (left, right) != (0, 0) and max(abs(left - prev[0]), abs(right - prev[1])) > step + 1:
                    over += 1
                prev = (left, right)
            own = [f for f in self.faults if not f.skipped and f.target in (f"link {robot}", f"gateway {robot}")]
            silencing = [f for f in self.faults if not f.skipped and (f.target == f"agent {robot}" or f.target == "router") and f.end is not None]
            for f in silencing:
                a, b = f.at + g.cmd_timeout + DEADMAN_SLACK, f.end
                if b <= a or any(o.at < b and (o.end or math.inf) > f.at - 1.0 for o in own):
                    continue
                before = [x for x in log if x[0] <= a]
                inside = [x for x in log if a < x[0] <= b]
                if before and before[-1][1:] != (0, 0):
                    after += 1
                after += sum(1 for x in inside if x[1:] != (0, 0))
            for o in own:
                before = [x for x in log if x[0] <= o.at]
                if before and before[-1][1:] != (0, 0):
                    nxt = next((x[0] for x in log if x[0] > o.at), o.end or o.at)
                    unattended = max(unattended, nxt - o.at)
        return over, unattended, after

    def recording_checks(self, injected: list[Fault]) -> tuple[Counter[str], int, list[str], int]:
        from services.record.mcap_io import RecordingError, read_metadata, read_records

        lost: Counter[str] = Counter()
        in_holes: Counter[str] = Counter()  # messages sent while no recorder ran: the sequence jump from one file to the next
        last_seq: dict[str, int] = {}
        times: dict[str, list[float]] = defaultdict(list)
        n = 0
        spans = []
        for path, p, started, ended in self.recordings:
            recover = p.returncode == -signal.SIGKILL
            try:
                recs = list(read_records(path, recover=recover))
                meta = {} if recover else read_metadata(path)
            except RecordingError as exc:
                print(f"  {path.name}: {exc}")
                continue
            n += len(recs)
            first: dict[str, int] = {}
            for r in recs:
                times[r.topic].append(r.log_time / 1e9)
                first.setdefault(r.topic, r.sequence)
            for topic, seq in first.items():
                if topic in last_seq and seq > last_seq[topic] + 1:  # a publisher that restarted meanwhile counts from 0: no jump
                    in_holes[topic.rsplit("/", 1)[-1]] += seq - last_seq[topic] - 1
            for r in recs:
                last_seq[r.topic] = r.sequence
            stats = meta.get("recorder-stats", {})
            for topic, v in stats.items():
                lost[topic.rsplit("/", 1)[-1]] += json.loads(v)["gaps"]
            if recs:
                spans.append((min(r.log_time for r in recs) / 1e9, max(r.log_time for r in recs) / 1e9))
            else:
                spans.append((math.inf, -math.inf))
        holes = sum(1 for (_, e), (b, _) in zip(spans, spans[1:]) if b - e > GAP)
        missing = []
        for f in injected:
            if f.target == "recorder":
                ok = any(e <= f.wall + 0.5 and b >= f.wall for (_, e), (b, _) in zip(spans, spans[1:]))
                after = [b for b, _ in spans if b > f.wall]  # the next recorder's first message: the recording is back
                f.recovered = None if not after or f.end is None else f.at + (min(after) - f.wall)
            else:
                end_wall = f.wall + ((f.end or f.at) - f.at)
                ok = False
                for k in f.keys:
                    ts = np.array(sorted(times.get(f"swarm/{self.swarm}/{k}", [])))
                    # from the last message 2 s before the fault to the first message 3 s after its end (a gap may
                    # outlast the window, or have begun before it: another fault's, such as the recorder's, covering this one)
                    lo, hi = max(np.searchsorted(ts, f.wall - 2.0) - 1, 0), np.searchsorted(ts, end_wall + 3.0) + 1
                    around = ts[lo:hi]
                    if len(around) < 2 or around[-1] < end_wall or np.diff(around).max() > GAP:
                        ok = True
                        break
                if f.kind == "SIGTERM" and f.target.startswith("agent"):
                    ok = True  # an agent stopped with SIGTERM sends its zero twist on the way out: its gap is the restart's
            if not ok:
                missing.append(f"{f.label} at {f.at - self.t0:.1f} s")
        self.in_holes = in_holes
        return lost, holes, missing, n

    def counter_checks(self, injected: list[Fault], lab_out: str) -> tuple[list[str], list[str]]:
        lines, failures = [], []
        restarts = Counter(re.findall(r"(\S+) exited during the run with status -?\d+: restarting it", (self.work / "lab.out").read_text(errors="replace")))
        names = {"agent": lambda r: r, "gateway": lambda r: f"gateway-{r}"}
        for target in sorted({f.target for f in injected if f.kind in ("SIGKILL", "SIGTERM") and f.target not in ("router", "recorder")}):
            what, _, robot = target.partition(" ")
            name = names.get(what, lambda r: what)(robot)
            kills = sum(1 for f in injected if f.target == target and f.kind in ("SIGKILL", "SIGTERM"))
            if restarts.get(name, 0) < kills:
                failures.append(f"{target}: killed {kills}x, the lab counted {restarts.get(name, 0)} restarts")
        lines.append(f"lab restarts counted: {sum(restarts.values())} ({', '.join(f'{k} {v}' for k, v in sorted(restarts.items()))})")
        for robot, (cuts, conns, refused) in self.link_stats.items():
            log = (self.work / "lab" / "logs" / f"gateway-{robot}.log")
            text = log.read_text(errors="replace") if log.exists() else ""
            # per incarnation (the lab appends a restarted process's log), the last count it logged (status or final line)
            lost = sum(max((int(x) for x in re.findall(r"'links_lost': (\d+)", part)), default=0) for part in text.split("--- swarm lab:"))
            lines.append(f"link {robot}: cut {cuts}x, {conns} connections, {refused} refused; the gateways' final counters: links_lost {lost}")
            if cuts and not lost:
                failures.append(f"link {robot} cut {cuts}x, and no gateway of {robot} counted a lost link")
        return lines, failures

    def final_rmse(self) -> float:
        path = self.work / "lab" / "rmse.csv"
        if not path.exists():
            return math.inf
        head, *rows = [ln.split(",") for ln in path.read_text().splitlines() if ln.strip()]
        return float(rows[-1][head.index("mean")]) if rows else math.inf




def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=5.0, help="of faults (default 5)")
    ap.add_argument("--tail", type=float, default=60.0, help="[s] without faults after them (default 60)")
    ap.add_argument("--mean-gap", type=float, default=8.0, help="[s] between faults on average (default 8)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--converged", type=float, default=0.25, help="[m] the final RMSE must be below (default 0.25)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "chaos")
    a = ap.parse_args()
    c = Chaos(ChaosSettings(minutes=a.minutes, tail=a.tail, mean_gap=a.mean_gap, seed=a.seed, converged=a.converged, out=a.out))
    rc = c.run()
    print(f"logs and recordings in {c.work}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
