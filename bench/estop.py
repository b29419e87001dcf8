"""Emergency stop, measured: from a stop signal to the moment a fake Khepera III itself received zero wheel speeds.

Each trial runs the shipped example lab (``deploy/labs/mixed-2real-2sim.toml``: two Khepera III, two simulated
robots) as a dry run on this machine: the fake lab (:class:`services.real.fakes.lab.FakeLab`: two fake Khepera IIIs
on TCP and a fake SwisTrack streaming their true poses at 30 Hz) runs in this process, so that what each fake robot
received is read from the robot itself (its ``speed_log``: the monotonic time and wheel speeds of every ``D`` it
applied, the record the fault tests read), and ``swarm lab LAB.toml`` runs at its endpoints with everything else
exactly as in a lab: the embedded router, the tracker, a gateway per real robot (``odom_rate`` 20 Hz, ``cmd_timeout``
0.5 s: the defaults), the simulator, ``swarm sense`` and four agents, each its own process. (``swarm lab --fake``
starts the same fakes in a child process of its own, where their logs cannot be read; its stop order ends that child
last, after the gateways, so the figures are the same.)

Once every robot has been seen and both real robots are driving, one stop path is taken and the clock starts
(``time.monotonic()`` just before the signal, the fake robots' clock):

- ``sigint``:  SIGINT to the ``swarm lab`` process alone (``kill -INT PID``);
- ``ctrl-c``:  SIGINT to its whole process group (what Ctrl-C in the lab's terminal sends: every child gets it too);
- ``sigterm``: SIGTERM to the ``swarm lab`` process alone (``kill PID``, a service manager's stop);
- ``agent-kill``: SIGKILL of r0's agent process: r0's gateway hears no twist any more (its deadman), and the lab
  ends the run on the dead process (``run INCOMPLETE``);
- ``agent-stop``: SIGSTOP of r0's agent process (a hung agent: alive, silent): the deadman alone (the lab sees no
  exit). The agent is then given SIGCONT, and whether r0 drives again is recorded: the deadman does not latch;
- ``router``:  the lab joined an external ``swarm router`` with ``--connect``, and that router is SIGKILLed:
  every twist stops reaching the gateways (their deadman);
- ``lab-kill``: SIGKILL of ``swarm lab`` (``kill -9 PID``): its children see the launcher gone (the lifeline) and stop
  as on SIGTERM;
- ``gateway-kill``: SIGKILL of r0's gateway: its exit never runs, and a Khepera keeps its last speeds; ``swarm lab``
  sees the gateway gone and sends r0 zero speeds on its serial line itself (``stop_wheels``, through the drive
  model). Recorded: whether r0 still drives once the lab has ended, and, if it does, the remedy, timed: a new
  ``swarm gateway --robot r0 --khepera HOST:PORT`` (alone, no router) started, until r0 received its ``D,l0,l0``.
  (Before the launcher did this, 5 of 5 trials left r0 driving after the lab had ended.)

Figure per trial: the time from the signal to the first ``D,l0,l0`` the robot received (for the lab-wide paths, the
later of the two robots: both stopped), and what sent it: ``exit`` when it was the last command of the gateway's
connection (the gateway's zero on the way out); else the drive model while the gateway ran on: ``ramp`` when the
command before it was within one acceleration step of zero (the ramp down to an agent's zero twist), ``deadman``
when the wheels went to zero from farther at once (no twist for ``cmd_timeout``). Also: ``swarm lab``'s exit status,
when every process of the lab was gone (``swarm lab`` runs in a session of its own: it and all it started), and that
nothing is left running (anything left is reported, then killed).

    python bench/estop.py [--repeats 5] [--paths sigint,ctrl-c,sigterm,lab-kill,agent-kill,agent-stop,router,gateway-kill]
                           [--out bench/results/estop.txt]
"""

from __future__ import annotations

import argparse
import os
import platform
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import msgspec
import numpy as np

from services.config.lab import Lab, encode_lab, load_lab
from services.config.runtime import free_port_run, free_tcp_port
from services.config.settings import convert
from services.real.fakes.lab import FakeLab, FakeLabSettings

from procs import cpu_model  # noqa: E402  (bench/procs.py; bench/ is this script's first path)

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "deploy" / "labs" / "mixed-2real-2sim.toml"
SWARM = [sys.executable, "-m", "services.cli"]
PATHS = {
    "sigint": "SIGINT to swarm lab (kill -INT PID)",
    "ctrl-c": "Ctrl-C: SIGINT to its process group",
    "sigterm": "SIGTERM to swarm lab (kill PID)",
    "lab-kill": "SIGKILL of swarm lab (kill -9 PID)",
    "agent-kill": "SIGKILL of r0's agent",
    "agent-stop": "SIGSTOP of r0's agent",
    "router": "SIGKILL of the router (--connect)",
    "gateway-kill": "SIGKILL of r0's gateway",
}
DEFAULT_PATHS = tuple(PATHS)
UP_WITHIN = 120.0  # [s] eleven fresh interpreters on a loaded 2-core machine
STOP_WITHIN = 10.0  # [s] a zero command later than this is a failure, not a figure
EXIT_WITHIN = 60.0  # [s] for swarm lab to end after the stop




def session_members(sid: int) -> list[int]:
    """Every live process of session ``sid`` (swarm lab runs in a session of its own, so: it and all it started)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            rest = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if rest[0] not in "ZX" and int(rest[3]) == sid:
            out.append(int(d.name))
    return out


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def child_pid(sid: int, match) -> int:  # type: ignore[no-untyped-def]
    """The one process of session ``sid`` whose argument list ``match`` es."""
    for pid in session_members(sid):
        if pid != sid and match(cmdline(pid).split()):
            return pid
    raise RuntimeError("no such process in the lab")


@contextmanager
def fake_lab(lab: Lab) -> Iterator[tuple[FakeLab, int, int]]:
    """The lab's two real robots as fake Khepera IIIs and the fake camera, in this process: (lab, SwisTrack port, first Khepera port)."""
    real = lab.real()
    base = free_port_run(len(real))
    s = convert(
        {
            "robots": [r.name for r in real],
            "poses": {r.name: list(r.pose) for r in real if r.pose is not None},
            "swistrack_port": 0,
            "khepera_ports": {r.name: base + i for i, r in enumerate(real)},
            "ids": {r.name: r.tracker_id for r in real},
            "layout": lab.tracker.layout,
            "units": lab.tracker.units,
            **msgspec.to_builtins(lab.fake),
        },
        FakeLabSettings,
    )
    stop = threading.Event()
    with FakeLab(s, np.random.default_rng(lab.seed)) as fl:
        th = threading.Thread(target=fl.serve, args=(stop,), name="fake-lab", daemon=True)
        th.start()
        try:
            yield fl, fl.camera.port, base
        finally:
            stop.set()
            th.join(10)


def lab_at(example: Lab, swistrack: int, base: int) -> Lab:
    """The example at these endpoints, a swarm name of its own, no duration (until stopped)."""
    robots, i = [], 0
    for r in example.robots:
        if r.kind == "real":
            r = msgspec.structs.replace(r, khepera=f"127.0.0.1:{base + i}")
            i += 1
        robots.append(r)
    tracker = msgspec.structs.replace(example.tracker, swistrack=f"127.0.0.1:{swistrack}")
    return msgspec.structs.replace(example, robots=robots, tracker=tracker, swarm=f"estop{os.getpid()}", duration=None)


@dataclass
class Trial:
    path: str
    seconds: float | None = None  # signal -> the (last) robot's first zero command
    per_robot: dict[str, float | None] = field(default_factory=dict)
    how: dict[str, str] = field(default_factory=dict)  # robot -> exit | ramp | deadman
    speeds_at_signal: dict[str, tuple[int, int]] = field(default_factory=dict)
    exit_status: int | None = None
    gone_after: float | None = None  # [s] the stop (agent-stop, router: the SIGINT after it) -> every lab process gone
    drove_again: bool | None = None  # agent-stop: r0 driven again after SIGCONT
    left_driving: tuple[int, int] | None = None  # gateway-kill: r0's wheel speeds once the lab had ended
    recovered_after: float | None = None  # gateway-kill: a new gateway started -> r0 received D,l0,l0
    leftovers: list[str] = field(default_factory=list)
    note: str = ""


def first_zero(log: list[tuple[float, int, int]], after: float, ramp_step: float) -> tuple[float | None, str]:
    """(time of the first zero D after ``after``, what sent it) from a fake robot's speed log: ``exit`` (the last
    command of the connection: the gateway's zero on its way out), ``ramp`` (the gateway ran on, and the command
    before was within one acceleration step [motor units] of zero: the ramp down to a zero twist), ``deadman`` (it
    ran on, and the wheels went to zero from farther at once)."""
    entries = list(log)
    for k, (t, left, right) in enumerate(entries):
        if t <= after or left or right:
            continue
        if k + 1 == len(entries):
            return t, "exit"
        before = max(abs(entries[k - 1][1]), abs(entries[k - 1][2])) if k > 0 else 0
        return t, ("ramp" if before <= ramp_step + 1 else "deadman")
    return None, ""


def wait_line(path: Path, text: str, proc: subprocess.Popen, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            raise RuntimeError(f"swarm lab exited with status {proc.returncode} before {text!r}:\n{path.read_text(errors='replace')[-2000:]}")
        time.sleep(0.1)
    raise RuntimeError(f"no {text!r} within {timeout:g} s:\n{path.read_text(errors='replace')[-2000:]}")


def wait_for(cond, timeout: float, what: str) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.01)
    raise RuntimeError(f"not within {timeout:g} s: {what}")


class GoneWatch:
    """From ``start`` (monotonic) on, polls (every 10 ms) for the moment no live process of session ``sid`` is left
    (swarm lab and everything it started): ``after`` [s] since ``start``, None until then."""

    def __init__(self, sid: int, start: float) -> None:
        self.sid, self.start = sid, start
        self.after: float | None = None
        self.done = threading.Event()
        threading.Thread(target=self._run, name="gone-watch", daemon=True).start()

    def _run(self) -> None:
        deadline = self.start + EXIT_WITHIN + STOP_WITHIN
        while time.monotonic() < deadline:
            if not session_members(self.sid):
                self.after = time.monotonic() - self.start
                break
            time.sleep(0.01)
        self.done.set()


def zero_after(log: list[tuple[float, int, int]], after: float) -> float | None:
    return next((t for t, left, right in list(log) if t > after and left == 0 and right == 0), None)


def trial(path: str, example: Lab, work: Path) -> Trial:
    res = Trial(path)
    g = example.gateway  # one acceleration step, in motor units: what a ramp's last command is within
    step = g.max_accel / g.odom_rate * 1000.0 * g.units_per_mms
    with fake_lab(example) as (fl, swistrack, base):
        lab = lab_at(example, swistrack, base)
        labfile = work / "lab.toml"
        labfile.write_text(encode_lab(lab))
        out, err = work / "out", work / "lab.stderr"
        router: subprocess.Popen | None = None
        proc: subprocess.Popen | None = None
        try:
            extra: list[str] = []
            if path == "router":
                endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
                router = subprocess.Popen([*SWARM, "router", "--listen", endpoint], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                          start_new_session=True)  # fmt: skip
                extra = ["--connect", endpoint]
                time.sleep(3.0)
            with open(err, "w") as f:
                proc = subprocess.Popen([*SWARM, "lab", str(labfile), "--out", str(out), "--quiet", "--log-level", "info", *extra],
                                        stdout=f, stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip
            sid = proc.pid
            wait_line(err, "every robot seen", proc, UP_WITHIN)
            robots = fl.kheperas
            wait_for(lambda: all(k.speeds != (0, 0) for k in robots.values()), 30.0, "both real robots driven")
            time.sleep(1.0)  # cruising: the agents' twists flow, the ramp is behind
            watched = ["r0"] if path.startswith(("agent", "gateway")) else list(robots)
            res.speeds_at_signal = {r: robots[r].speeds for r in robots}
            target = None
            if path.startswith("agent"):
                target = child_pid(sid, lambda a: "agent" in a and a[a.index("--robot") + 1] == "r0" if "--robot" in a else False)
            elif path == "gateway-kill":
                target = child_pid(sid, lambda a: "gateway" in a and any(x.endswith("gateway-r0.toml") for x in a))
            t0 = time.monotonic()
            if path == "sigint":
                os.kill(proc.pid, signal.SIGINT)
            elif path == "ctrl-c":
                os.killpg(proc.pid, signal.SIGINT)
            elif path == "sigterm":
                os.kill(proc.pid, signal.SIGTERM)
            elif path == "lab-kill":
                os.kill(proc.pid, signal.SIGKILL)
            elif path in ("agent-kill", "gateway-kill"):
                os.kill(target, signal.SIGKILL)  # type: ignore[arg-type]
            elif path == "agent-stop":
                os.kill(target, signal.SIGSTOP)  # type: ignore[arg-type]
            elif path == "router":
                router.kill()  # type: ignore[union-attr]
            gone = None if path in ("agent-stop", "router") else GoneWatch(sid, t0)  # these two runs go on: ended below
            # the zero command(s)
            deadline = t0 + STOP_WITHIN
            while time.monotonic() < deadline and not all(first_zero(robots[r].speed_log, t0, step)[0] is not None for r in watched):
                time.sleep(0.01)
            if path == "agent-stop":
                time.sleep(1.0)
                mark = time.monotonic()
                os.kill(target, signal.SIGCONT)  # type: ignore[arg-type]
                time.sleep(3.0)
                res.drove_again = any(t > mark and (left, right) != (0, 0) for t, left, right in list(robots["r0"].speed_log))
            if gone is None:
                gone = GoneWatch(sid, time.monotonic())
                os.kill(proc.pid, signal.SIGINT)  # the run goes on: end it
            gone.done.wait()
            res.gone_after = gone.after
            if gone.after is None:
                res.note = "swarm lab still running"
            try:
                res.exit_status = proc.wait(5.0)
            except subprocess.TimeoutExpired:
                pass
            for r in watched:
                t, how = first_zero(robots[r].speed_log, t0, step)
                res.per_robot[r] = None if t is None else t - t0
                res.how[r] = how
            times = [v for v in res.per_robot.values()]
            res.seconds = None if any(v is None for v in times) else max(times)  # type: ignore[type-var]
            if path == "gateway-kill":
                # its exit never ran: only swarm lab's own zero stops r0 (a Khepera keeps its last speeds). Still driving?
                res.left_driving = robots["r0"].speeds
                if res.left_driving == (0, 0) and res.per_robot.get("r0") is not None:
                    res.how["r0"] = "swarm lab"  # its gateway never ran its exit: the launcher's stop_wheels
            if path == "gateway-kill" and res.left_driving != (0, 0):
                # the remedy: a gateway of its own (no router: a session alone), whose first command is zero speeds
                t1 = time.monotonic()
                gw = subprocess.Popen([*SWARM, "gateway", "--robot", "r0", "--khepera", f"127.0.0.1:{base}"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
                try:
                    wait_for(lambda: zero_after(robots["r0"].speed_log, t1) is not None, 60.0, "a new gateway's zero command")
                    res.recovered_after = zero_after(robots["r0"].speed_log, t1) - t1  # type: ignore[operator]
                finally:
                    gw.send_signal(signal.SIGINT)
                    try:
                        gw.wait(20)
                    except subprocess.TimeoutExpired:
                        gw.kill()
                        gw.wait()
            for r in robots:  # once the lab is gone every robot's last command is zero (gateway-kill: after the remedy)
                last = robots[r].speed_log[-1] if robots[r].speed_log else None
                if last is None or last[1:] != (0, 0):
                    res.note += f"; {r}'s last command {last}"
        finally:  # whatever happened (an exception, Ctrl-C of this bench), nothing it started is left running
            if proc is not None:
                time.sleep(0.5)
                left = session_members(proc.pid)
                res.leftovers = [cmdline(p)[:80] for p in left]
                for p in left:
                    try:
                        os.kill(p, signal.SIGKILL)
                    except OSError:
                        pass
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
            if router is not None and router.poll() is None:
                router.kill()
                router.wait()
    return res


def fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5, help="trials per stop path (default 5)")
    ap.add_argument("--paths", default=",".join(DEFAULT_PATHS), help=f"comma-separated, of {', '.join(PATHS)} (default {','.join(DEFAULT_PATHS)})")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "estop.txt"), help="where the figures go (default bench/results/estop.txt)")
    args = ap.parse_args()
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # kill: the same clean-up as Ctrl-C
    paths = [p.strip() for p in args.paths.split(",") if p.strip()]
    for p in paths:
        if p not in PATHS:
            ap.error(f"unknown path {p!r}: one of {', '.join(PATHS)}")
    example = load_lab(EXAMPLE)
    g = example.gateway
    load = ", ".join(f"{v:.2f}" for v in os.getloadavg())
    head = [
        f"# python bench/estop.py --repeats {args.repeats} --paths {','.join(paths)}   ({datetime.now():%Y-%m-%d %H:%M})",
        f"machine: {cpu_model()}, {os.cpu_count()} cores, {platform.platform()}, python {platform.python_version()}; load average at start {load}",
        f"lab: {EXAMPLE.relative_to(ROOT)} (2 fake Khepera III in this process + 2 simulated robots; swarm lab and its 9 children); gateways at odom_rate {g.odom_rate:g} Hz, "
        f"cmd_timeout {g.cmd_timeout:g} s, max_accel {g.max_accel:g} m/s^2",
        "figure: signal -> the first D,l0,l0 the fake robot itself received (lab-wide paths: the later of r0 and r1); "
        "how: exit = the gateway's zero on its way out; while the gateway ran on: ramp = the acceleration ramp down to a zero twist, "
        "deadman = straight to zero, no twist for cmd_timeout",
    ]
    for line in head:
        print(line, flush=True)
    results: dict[str, list[Trial]] = {p: [] for p in paths}
    with tempfile.TemporaryDirectory(prefix="estop-") as tmp:
        for i in range(args.repeats):
            for p in paths:  # interleaved: a slow minute of the shared machine spreads over every path
                work = Path(tmp) / f"{p}-{i}"
                work.mkdir()
                t = trial(p, example, work)
                results[p].append(t)
                robots = ", ".join(f"{r} {fmt(v)} s ({t.how.get(r) or 'no zero'})" for r, v in t.per_robot.items())
                extra = f"; drove again after SIGCONT: {'yes' if t.drove_again else 'no'}" if t.drove_again is not None else ""
                if t.left_driving is not None:
                    extra += f"; r0 left at D,{t.left_driving[0]},{t.left_driving[1]} after the lab ended"
                if t.recovered_after is not None:
                    extra += f"; a new gateway zeroed it {fmt(t.recovered_after)} s after its start"
                gone = f"; swarm lab exit {t.exit_status}, every lab process gone {fmt(t.gone_after)} s after the {'SIGINT' if p in ('agent-stop', 'router') else 'signal'}"
                left = f"; LEFT RUNNING: {t.leftovers}" if t.leftovers else ""
                print(f"  [{i + 1}/{args.repeats}] {p:12s} {robots}{gone}{extra}{left}{'; ' + t.note.strip('; ') if t.note else ''}", flush=True)
    lines = [*head, "", f"{'stop path':40s} {'median':>7s} {'max':>7s}  n  {'what sent the zero':18s}  {'exit  all gone (median, max)':30s} samples [s]"]
    for p in paths:
        ts = results[p]
        vals = [t.seconds for t in ts if t.seconds is not None]
        failed = len(ts) - len(vals)
        hows = sorted({h for t in ts for h in t.how.values() if h})
        exits = sorted({t.exit_status for t in ts if t.exit_status is not None})
        after = [t.gone_after for t in ts if t.gone_after is not None]
        ex = f"{','.join(str(e) for e in exits):5s} " + (f"{statistics.median(after):.2f} s, {max(after):.2f} s" if after else "-")
        med = f"{statistics.median(vals):.3f}" if vals else "-"
        mx = f"{max(vals):.3f}" if vals else "-"
        again = [t.drove_again for t in ts if t.drove_again is not None]
        tail = (f"; no zero command within {STOP_WITHIN:g} s in {failed}/{len(ts)}" if failed else "")
        tail += f"; drove again after SIGCONT in {sum(again)}/{len(again)}" if again else ""
        driving = [t for t in ts if t.left_driving is not None and t.left_driving != (0, 0)]
        rec = [t.recovered_after for t in ts if t.recovered_after is not None]
        if p == "gateway-kill":
            tail += f"; r0 still at its last speeds after the lab ended in {len(driving)}/{len(ts)}"
            if rec:
                tail += f"; a new `swarm gateway` zeroed it {statistics.median(rec):.2f} s (median), {max(rec):.2f} s (max) after its start"
        left = sum(1 for t in ts if t.leftovers)
        tail += f"; processes left running in {left} trials" if left else ""
        lines.append(f"{PATHS[p]:40s} {med:>7s} {mx:>7s} {len(vals):2d}  {'/'.join(hows) or '-':18s}  {ex:30s} {' '.join(fmt(v) for v in vals)}{tail}")
    print("\n".join(lines[len(head):]))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
