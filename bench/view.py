"""Benchmark of ``swarm view``: the viewer's CPU per second of swarm at 16 and 64 robots, beside an idle
subscriber's in the same run, and the page's frame rate in headless Chromium at 64 robots.

Per swarm size, all on loopback, each its own process: ``swarm router``; ``swarm simulator --realtime``
(N robots: every pose, odometry and reading at the real rates, 64 ms steps, readings at 0.5 Hz per pair);
a stand-in for N agents in one process (this file, ``--fake-agents``: N liveliness tokens, a twist per
robot every 64 ms toward the others' centroid and a belief with every neighbour every 256 ms, as a
real-time agent's ``belief_every = 4``; N particle-filter agents do not fit on this machine); the
baseline, an idle subscriber (``--idle``: the viewer's own subscriptions, the whole swarm's keys
and the liveliness tokens, into the same ring channels drained every 50 ms, nothing done with the
samples); and ``swarm view`` with one page in headless Chromium connected to it. CPU is utime + stime
from ``/proc/<pid>/stat`` over the measured window, divided by the swarm seconds the window covered
(the viewer's own swarm time, so "per second of swarm" even if the simulator lags real time).

The page's frame rate: frames drawn per second as the page counts them (it draws when a frame arrives,
at most 20 a second: the stream's rate), the time one draw takes (mean and p95, in the page), and the
rate a second page reaches drawing on every animation frame (``?render=continuous``: the ceiling).

    python bench/view.py [--robots 16,64] [--seconds 20] [--no-browser]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import msgspec
import numpy as np

SWARM_CMD = [sys.executable, "-m", "services.cli"]
TICK = os.sysconf("SC_CLK_TCK")
PERIOD = 0.064  # [s] a real-time agent's control period
BELIEF_EVERY = 4


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK  # utime, stime


# ---------------------------------------------------------------------------------------------- helper processes


def _session(endpoint: str):  # type: ignore[no-untyped-def]
    import zenoh

    from services.config.zenoh_config import ZenohOptions, make_config

    return zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,))))


def idle_subscriber(endpoint: str, swarm: str) -> None:
    """The baseline: the viewer's subscriptions, drained every 50 ms, nothing done with the samples."""
    import zenoh

    stop = False

    def on_term(*_: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    with _session(endpoint) as s:
        data = s.declare_subscriber(f"swarm/{swarm}/**", zenoh.handlers.RingChannel(65536))
        tokens = s.liveliness().declare_subscriber(f"swarm/{swarm}/*/alive/*", zenoh.handlers.FifoChannel(4096), history=True)
        print("idle subscriber up", flush=True)
        n = 0
        while not stop:
            while tokens.try_recv() is not None:
                pass
            while data.try_recv() is not None:
                n += 1
            time.sleep(0.05)
    print(f"idle subscriber: {n} samples", flush=True)


def fake_agents(endpoint: str, swarm: str, robots: int) -> None:
    """N agents' traffic: tokens, twists every PERIOD toward the centroid, beliefs every BELIEF_EVERY periods."""
    from schemas.codec import CODECS
    from schemas.messages import Belief, NeighborBelief, Twist

    stop = False

    def on_term(*_: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    names = [f"r{i}" for i in range(robots)]
    poses: dict[str, tuple[float, float, float]] = {}
    dec = msgspec.msgpack.Decoder()
    with _session(endpoint) as s:
        s.declare_subscriber(f"swarm/{swarm}/*/pose", lambda sample: poses.__setitem__(str(sample.key_expr).split("/")[2], tuple(dec.decode(sample.payload.to_bytes())[k] for k in ("x", "y", "theta"))))
        cmd = {n: s.declare_publisher(f"swarm/{swarm}/{n}/cmd_vel") for n in names}
        bel = {n: s.declare_publisher(f"swarm/{swarm}/{n}/belief") for n in names}
        tokens = [s.liveliness().declare_token(f"swarm/{swarm}/{n}/alive/agent") for n in names]
        print("fake agents up", flush=True)
        k = 0
        t0 = time.monotonic()
        while not stop:
            t = time.monotonic() - t0
            have = [n for n in names if n in poses]
            if len(have) == robots:
                p = np.array([poses[n] for n in names])
                centre = p[:, :2].mean(axis=0)
                for i, n in enumerate(names):
                    x, y, th = (float(v) for v in p[i])
                    dx, dy = float(centre[0]) - x, float(centre[1]) - y
                    fwd, left = math.cos(th) * dx + math.sin(th) * dy, -math.sin(th) * dx + math.cos(th) * dy
                    cmd[n].put(CODECS["cmd_vel"].encode(Twist(robot=n, t=t, seq=k, u=max(-0.2, min(0.2, 0.5 * fwd)), omega=max(-2.0, min(2.0, 2.0 * left)))))
                    if k % BELIEF_EVERY == 0:
                        rel = p[:, :2] - p[i, :2]
                        rx = math.cos(th) * rel[:, 0] + math.sin(th) * rel[:, 1]
                        ry = -math.sin(th) * rel[:, 0] + math.cos(th) * rel[:, 1]
                        nbs = [NeighborBelief(neighbor=m, x=float(rx[j]), y=float(ry[j]), cov_xx=0.01, cov_xy=0.002, cov_yy=0.004, ess=256.0)
                               for j, m in enumerate(names) if j != i]  # fmt: skip
                        bel[n].put(CODECS["belief"].encode(Belief(robot=n, t=t, seq=k // BELIEF_EVERY, neighbors=nbs, controller="bayesian")))
                k += 1
            time.sleep(max(0.0, t0 + (k + 1) * PERIOD - time.monotonic()) if len(have) == robots else 0.05)
        for tok in tokens:
            tok.undeclare()


# ---------------------------------------------------------------------------------------------- one swarm size


def _start(cmd: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=open(log, "w"), stderr=subprocess.STDOUT, text=True)


def _wait_line(log: Path, needle: str, proc: subprocess.Popen, timeout: float = 120.0) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for line in log.read_text().splitlines():
            if needle in line:
                return line
        if proc.poll() is not None:
            raise RuntimeError(f"{proc.args} exited ({proc.returncode}):\n{log.read_text()}")
        time.sleep(0.1)
    raise RuntimeError(f"no {needle!r} from {proc.args} within {timeout:g} s:\n{log.read_text()}")


def _state(url: str) -> dict:
    return json.loads(urllib.request.urlopen(url + "state.json", timeout=10).read())


def measure(robots: int, seconds: float, browser_path: str | None, tmp: Path) -> dict:
    from services.config.runtime import free_tcp_port
    from services.config.scenario import PROFILES, encode_scenario

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    swarm = f"bench{robots}"
    base = PROFILES["fig6b"]
    scn = msgspec.structs.replace(base, duration=3600.0, world=msgspec.structs.replace(base.world, robots=robots))
    scn_file = tmp / f"n{robots}.toml"
    scn_file.write_text(encode_scenario(scn))
    procs: list[subprocess.Popen] = []
    out: dict = {"robots": robots}
    try:
        router = _start([*SWARM_CMD, "router", "--listen", ep], tmp / f"router{robots}.log")
        procs.append(router)
        _wait_line(tmp / f"router{robots}.log", "listening", router)
        bus = ["--swarm", swarm, "--connect", ep, "--mode", "client"]
        view = _start([*SWARM_CMD, "view", *bus[:2], "--connect", ep, "--http", "127.0.0.1:0"], tmp / f"view{robots}.log")
        idle = _start([sys.executable, __file__, "--idle", ep, swarm], tmp / f"idle{robots}.log")
        procs += [view, idle]
        url = _wait_line(tmp / f"view{robots}.log", "swarm view: http://", view).split()[2]
        _wait_line(tmp / f"idle{robots}.log", "idle subscriber up", idle)
        sim = _start([*SWARM_CMD, "simulator", "--scenario", str(scn_file), "--realtime", "--wait-agents", "0", *bus], tmp / f"sim{robots}.log")
        agents = _start([sys.executable, __file__, "--fake-agents", ep, swarm, str(robots)], tmp / f"agents{robots}.log")
        procs += [sim, agents]
        _wait_line(tmp / f"agents{robots}.log", "fake agents up", agents)
        pw = page = None
        if browser_path is not None:
            from playwright.sync_api import sync_playwright

            pw = sync_playwright().start()
            browser = pw.chromium.launch(executable_path=browser_path, headless=True)
            page = browser.new_page(viewport={"width": 1280, "height": 760})
            page.goto(url)
        # warm up: every robot seen, beliefs in
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if any(p.poll() is not None for p in procs):
                raise RuntimeError("a process of the benchmark exited during the warm-up")
            st = _state(url)
            if len(st["robots"]) == robots and st["ellipses"] >= robots * (robots - 1) and st["t"] is not None:
                break
            time.sleep(0.5)
        else:
            raise RuntimeError(f"{robots} robots: the viewer did not see the whole swarm: {len(st['robots'])} robots, {st['ellipses']} ellipses")
        time.sleep(3.0)
        s0, w0 = _state(url), time.monotonic()
        c0 = {"view": cpu_seconds(view.pid), "idle": cpu_seconds(idle.pid), "simulator": cpu_seconds(sim.pid)}
        time.sleep(seconds)
        c1 = {"view": cpu_seconds(view.pid), "idle": cpu_seconds(idle.pid), "simulator": cpu_seconds(sim.pid)}
        s1, w1 = _state(url), time.monotonic()
        swarm_s = s1["t"] - s0["t"]
        out.update(
            wall=w1 - w0,
            swarm_seconds=swarm_s,
            rtf=swarm_s / (w1 - w0),
            msgs_per_s=sum(s1["health"]["rates"].values()),
            rates=s1["health"]["rates"],
            agents_alive=s1["health"]["roles"].get("agent", 0),
            ellipses=s1["ellipses"],
            **{f"cpu_{k}": (c1[k] - c0[k]) / swarm_s for k in c0},
        )
        if page is not None:
            view_js = page.evaluate("() => window.swarmView")
            out.update(page_draws_per_s=view_js["drawsPerSecond"], page_frames_per_s=view_js["framesPerSecond"], page_draw_ms=view_js["drawMs"],
                       page_draw_ms_p95=view_js["drawMsP95"], page_ellipses=view_js["ellipseCount"], page_robots=len(view_js["robots"]))  # fmt: skip
            page.close()  # one page at a time: the two would share the machine's two cores
            cont = browser.new_page(viewport={"width": 1280, "height": 760})
            cont.goto(url + "?render=continuous")
            cont.wait_for_function(f"() => window.swarmView.robots.length === {robots}", timeout=60_000)
            time.sleep(4.0)
            c = cont.evaluate("() => window.swarmView")
            out.update(page_continuous_fps=c["drawsPerSecond"], page_continuous_draw_ms=c["drawMs"])
            pw.stop()
    except BaseException:
        for log in sorted(tmp.glob(f"*{robots}.log")):
            print(f"--- {log.name}\n" + "\n".join(log.read_text().splitlines()[-15:]), file=sys.stderr)
        raise
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in reversed(procs):
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", default="16,64", help="swarm sizes (default 16,64)")
    ap.add_argument("--seconds", type=float, default=20.0, help="measured window per size [s] (default 20)")
    ap.add_argument("--no-browser", action="store_true", help="no Chromium page (the viewer then sends no frames)")
    ap.add_argument("--idle", nargs=2, metavar=("ENDPOINT", "SWARM"), help=argparse.SUPPRESS)
    ap.add_argument("--fake-agents", nargs=3, metavar=("ENDPOINT", "SWARM", "N"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.idle:
        return idle_subscriber(*args.idle)
    if args.fake_agents:
        return fake_agents(args.fake_agents[0], args.fake_agents[1], int(args.fake_agents[2]))
    browser = None if args.no_browser else shutil.which("chromium")
    if not args.no_browser and browser is None:
        print("no chromium on PATH: the page's frame rate is not measured (apt-get install chromium)")
    print(f"swarm view benchmark: {os.cpu_count()} cores, {args.seconds:g} s measured per size, one page connected: {browser is not None}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-view-") as tmp:
        for n in (int(v) for v in args.robots.split(",")):
            r = measure(n, args.seconds, browser, Path(tmp))
            rows.append(r)
            print(f"{n} robots: {r['msgs_per_s']:.0f} messages/s on the bus ({', '.join(f'{k} {v:.0f}' for k, v in r['rates'].items())}); "
                  f"real-time factor {r['rtf']:.2f}; {r['agents_alive']} agents alive, {r['ellipses']} ellipses")  # fmt: skip
            print(f"  CPU per second of swarm: viewer {r['cpu_view'] * 1000:.0f} ms, idle subscriber (baseline) {r['cpu_idle'] * 1000:.0f} ms, "
                  f"viewer's own work {(r['cpu_view'] - r['cpu_idle']) * 1000:.0f} ms; simulator {r['cpu_simulator'] * 1000:.0f} ms")  # fmt: skip
            if "page_draws_per_s" in r:
                print(f"  page (headless Chromium): {r['page_draws_per_s']} draws/s on {r['page_frames_per_s']} frames/s received, "
                      f"draw {r['page_draw_ms']:.1f} ms mean / {r['page_draw_ms_p95']:.1f} ms p95 ({r['page_robots']} robots, {r['page_ellipses']} ellipses); "
                      f"drawing every animation frame: {r['page_continuous_fps']} fps, {r['page_continuous_draw_ms']:.1f} ms per draw")  # fmt: skip


if __name__ == "__main__":
    main()
