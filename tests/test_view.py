"""``swarm view``: the state aggregator (sans-IO), the server on real sockets, the page in real Chromium.

The browser test drives Debian's ``chromium`` with Playwright (``executable_path``: no browser download)
against a live ``swarm sim --realtime --robots 4 --view``: four robots drawn where the bus says they are
(within 2 cm), the RMSE curve growing, belief ellipses once the first readings are in, four agents alive,
and one agent killed with SIGKILL shown dead within 1 s, and not one console error (no missing favicon).
It saves a screenshot, ``view.png``, in its ``tmp_path`` (never into the tracked tree: the README's
``bench/results/view.png`` is one such picture, copied by hand). Without chromium or playwright it skips
with the reason; under ``CI=true`` it fails instead.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
import zipfile
from pathlib import Path

import numpy as np
import pytest
from waiting import wait_for
import zenoh

from schemas.codec import CODECS, Rejections
from schemas.messages import Belief, NeighborBelief, Pose, Tick, Twist
from services.config.runtime import free_tcp_port
from services.config.zenoh_config import ZenohOptions, make_config
from services.view.server import (
    RMSE_STEP,
    STALE_COMMAND,
    ClientCursor,
    ViewError,
    ViewState,
    belief_ellipses,
    check_http,
    no_auth_warning,
)

SWARM = [sys.executable, "-m", "services.cli"]
ROOT = Path(__file__).resolve().parents[1]


def _pose(robot: str, t: float, seq: int, x: float, y: float, theta: float = 0.0, source: str = "sim") -> bytes:
    return CODECS["pose"].encode(Pose(robot=robot, t=t, seq=seq, x=x, y=y, theta=theta, source=source))


def _belief(robot: str, t: float, seq: int, *nbs: tuple[str, float, float, float, float, float]) -> bytes:
    neighbors = [NeighborBelief(neighbor=n, x=x, y=y, cov_xx=a, cov_xy=b, cov_yy=d, ess=100.0) for n, x, y, a, b, d in nbs]
    return CODECS["belief"].encode(Belief(robot=robot, t=t, seq=seq, neighbors=neighbors))


# ---------------------------------------------------------------------------------------------- sans-IO


def test_a_belief_is_drawn_in_the_arena_frame_from_the_observers_pose() -> None:
    # r0 at (1, 2) facing +y: a neighbour 0.5 m straight ahead (robot frame x forward) is at (1, 2.5) in the arena
    e = belief_ellipses((1.0, 2.0, math.pi / 2), np.array([[0.5, 0.0, 0.09, 0.0, 0.01]]))[0]
    assert e[:2] == pytest.approx([1.0, 2.5], abs=1e-12)
    assert e[2:4] == pytest.approx([0.6, 0.2])  # 2 sigma: 2 * 0.3 along the robot's forward axis, 2 * 0.1 across
    assert abs(abs(e[4]) - math.pi / 2) < 1e-12  # forward is +y in the arena
    # any pose, any covariance: the ellipse is R S R^T's, its centre p + R m
    rng = np.random.default_rng(3)
    for _ in range(50):
        x, y, th = rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-math.pi, math.pi)
        m = rng.uniform(-1, 1, 2)
        a = rng.normal(size=(2, 2))
        cov = a @ a.T * 0.05
        got = belief_ellipses((x, y, th), np.array([[m[0], m[1], cov[0, 0], cov[0, 1], cov[1, 1]]]))[0]
        rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        assert got[:2] == pytest.approx([x, y] + rot @ m, abs=1e-12)
        w, v = np.linalg.eigh(rot @ cov @ rot.T)
        assert got[2:4] == pytest.approx(2 * np.sqrt(w[::-1]), rel=1e-9, abs=1e-12)
        major = v[:, 1]
        assert abs(abs(math.cos(got[4]) * major[0] + math.sin(got[4]) * major[1]) - 1) < 1e-9


def test_beliefs_use_the_observers_pose_of_their_time_stamp_and_go_with_a_dead_agent() -> None:
    st = ViewState("s")
    st.token("swarm/s/r0/alive/agent", True, 0.0)
    for k in range(5):  # r0 moves along x; a lockstep belief stamped t = 0.128 belongs to the pose of t = 0.128
        st.sample("swarm/s/r0/pose", _pose("r0", 0.064 * k, k, 0.1 * k, 0.0), 0.01 * k)
    st.sample("swarm/s/r0/belief", _belief("r0", 0.128, 0, ("r1", 1.0, 0.0, 0.01, 0.0, 0.01)), 0.05)
    frame = json.loads(st.frame_for(ClientCursor(beliefs_seen={}), 0.05))
    assert frame["beliefs"]["r0"][0][:3] == ["r1", pytest.approx(1.2), 0.0]
    # a real-time agent stamps its own clock: no pose of that time, so the latest pose (x = 0.4)
    st.sample("swarm/s/r0/belief", _belief("r0", 1234.5, 1, ("r1", 1.0, 0.0, 0.01, 0.0, 0.01)), 0.06)
    cursor = ClientCursor(beliefs_seen={})
    assert json.loads(st.frame_for(cursor, 0.06))["beliefs"]["r0"][0][1] == pytest.approx(1.4)
    assert json.loads(st.frame_for(cursor, 0.07))["beliefs"] == {}  # nothing new for this client
    st.token("swarm/s/r0/alive/agent", False, 0.08)  # the token's DELETE: dead, and its beliefs with it
    frame = json.loads(st.frame_for(cursor, 0.08))
    assert frame["beliefs"] == {"r0": []} and frame["ellipses"] == 0
    assert frame["health"]["procs"] == [["r0", "agent", False, 0.0]] and frame["health"]["roles"] == {}
    assert frame["robots"][0][6] == 0  # r0's agent: dead


def test_health_counts_rejections_gaps_stale_commands_and_rates() -> None:
    st = ViewState("s")
    for k in (0, 1, 2, 6, 7):  # 3 lost between 2 and 6
        st.sample("swarm/s/r0/pose", _pose("r0", 0.1 * k, k, 0.0, 0.0), 0.1 * k)
    st.sample("swarm/s/r0/pose", _pose("r0", 0.0, 0, 0.0, 0.0), 0.75)  # a restarted publisher: not a gap (a new run)
    st.sample("swarm/s/r0/pose", b"\xc1garbage", 0.76)
    st.sample("swarm/s/r0/pose", _pose("r1", 0.8, 8, 0.0, 0.0), 0.77)  # another robot's pose on r0's key
    st.sample("swarm/s/r0/nonsense", b"", 0.78)
    st.sample("swarm/s/r1/pose", _pose("r1", 0.0, 0, 1.0, 0.0, source="tracker"), 0.79)
    st.sample("swarm/s/r1/cmd_vel", CODECS["cmd_vel"].encode(Twist(robot="r1", t=0.0, seq=0, u=0.1, omega=0.0)), 0.79)
    h = st.common(0.8)["health"]
    assert h["gaps"] == 3 and h["gaps_by"] == {"pose": 3}
    assert h["rejected"] == 2 and h["rejected_by"] == {"malformed": 1, "robot-mismatch": 1}
    assert h["foreign"] == 1
    assert h["stale"] == ["r0"]  # r0 has had poses for 0.8 s and no command; r1's command is fresh
    assert st.stale(0.79 + STALE_COMMAND + 0.01) == ["r0", "r1"]
    # rates: over the whole buckets of the last 2 s
    st2 = ViewState("s")
    for k in range(400):  # 100 Hz for 4 s
        st2.sample("swarm/s/r0/odom", b"\xc1", 10.0 + 0.01 * k)
    assert st2.rates(14.0)["odom"] == pytest.approx(100.0, abs=1.0)
    assert st2.rates(30.0)["odom"] == 0.0


def test_rmse_swarm_time_and_a_new_run() -> None:
    st = ViewState("s")
    wall = 100.0
    for k in range(40):  # three robots closing in, at 0.5x real time: 0.032 s of swarm time per 0.064 s of wall time
        t = 0.032 * k
        for i, name in enumerate(("r0", "r1", "r2")):
            st.sample(f"swarm/s/{name}/pose", _pose(name, t, k, (1.0 - 0.02 * k) * math.cos(2 * math.pi * i / 3), (1.0 - 0.02 * k) * math.sin(2 * math.pi * i / 3)), wall)
        st.tick(wall)
        wall += 0.064
    ts = [p[0] for p in st.rmse]
    assert len(ts) >= 10 and all(b - a >= RMSE_STEP - 1e-9 for a, b in zip(ts, ts[1:]))
    t_last, v_last = st.rmse[-1]
    r = 1.0 - 0.02 * round(t_last / 0.032)
    assert v_last == pytest.approx(r * math.sqrt(3), abs=2e-3)  # an equilateral triangle: every side r sqrt(3)
    assert st.rtf() == pytest.approx(0.5, rel=0.05)
    assert st.swarm_time(wall) == pytest.approx(0.032 * 39)
    # the clock, when there is one, is the swarm time
    st.sample("swarm/s/clock", CODECS["clock"].encode(Tick(t=5.0, seq=0, step=0, dt=0.064)), wall)
    assert st.swarm_time(wall) == 5.0 and st.common(wall)["clock"] is True
    # a new run (time going back): the curve starts again, and a client gets everything anew
    cursor = ClientCursor(beliefs_seen={})
    st.frame_for(cursor, wall)
    st.sample("swarm/s/clock", CODECS["clock"].encode(Tick(t=0.0, seq=0, step=0, dt=0.064)), wall + 0.1)
    frame = json.loads(st.frame_for(cursor, wall + 0.1))
    assert st.epoch == 1 and frame["reset"] and frame["rmse"] == [] and "trails" in frame


def test_trails_keep_the_last_ten_seconds() -> None:
    st = ViewState("s")
    for k in range(400):  # 25 s at 16 Hz
        st.sample("swarm/s/r0/pose", _pose("r0", 0.064 * k, k, 0.01 * k, 0.0), k * 0.064)
    trail = st.robots["r0"].trail
    assert trail[-1][0] - trail[0][0] <= 10.0 and trail[-1][0] - trail[0][0] > 9.5
    assert all(b[0] - a[0] >= 0.1 - 1e-9 for a, b in zip(trail, list(trail)[1:]))


def test_http_addresses() -> None:
    assert no_auth_warning("127.0.0.1", 8080) is None and no_auth_warning("::1", 1) is None and no_auth_warning("localhost", 1) is None
    assert "no authentication" in (no_auth_warning("0.0.0.0", 8080) or "")
    with pytest.raises(ViewError, match="HOST:PORT"):
        check_http("8080")
    port = free_tcp_port()
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", port))
        s.listen()
        with pytest.raises(ViewError, match="cannot listen there"):
            check_http(f"127.0.0.1:{port}")


def test_the_page_ships_in_the_wheel(tmp_path: Path) -> None:
    p = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(ROOT)],
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert p.returncode == 0, p.stdout + p.stderr
    (wheel,) = tmp_path.glob("*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"services/view/static/index.html", "services/view/static/view.js", "services/view/static/view.css"} <= names, sorted(n for n in names if "view" in n)


# ---------------------------------------------------------------------------------------------- real sockets


def _conf(mode: str, ep: str) -> zenoh.Config:
    return make_config(ZenohOptions(mode=mode, **({"listen": (ep,)} if mode == "router" else {"connect": (ep,)})))


def _url(proc) -> str:  # type: ignore[no-untyped-def]
    line = proc.wait_for_line("swarm view: http://", timeout=60)
    return line.split()[2]


@pytest.mark.realtime
def test_swarm_view_serves_the_page_and_at_most_20_frames_a_second(procs) -> None:  # type: ignore[no-untyped-def]
    from websockets.sync.client import connect

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    stop = threading.Event()
    with zenoh.open(_conf("router", ep)), zenoh.open(_conf("client", ep)) as s:
        view = procs.start([*SWARM, "view", "--connect", ep, "--swarm", "vw", "--http", "127.0.0.1:0"])
        url = _url(view)
        token = s.liveliness().declare_token("swarm/vw/r0/alive/agent")
        pubs = [s.declare_publisher(f"swarm/vw/r{i}/pose") for i in range(8)]

        def flood() -> None:  # 8 robots at 500 Hz each: 4000 poses a second
            k = 0
            while not stop.wait(0.002):
                for i, pub in enumerate(pubs):
                    pub.put(_pose(f"r{i}", 0.002 * k, k, math.cos(i) + 0.0001 * k, math.sin(i)))
                k += 1

        th = threading.Thread(target=flood)
        th.start()
        try:
            page = urllib.request.urlopen(url, timeout=10)
            assert page.headers["Content-Type"].startswith("text/html") and b'src="view.js"' in page.read()
            assert urllib.request.urlopen(url + "view.js", timeout=10).headers["Content-Type"].startswith("text/javascript")
            assert urllib.request.urlopen(url + "view.css", timeout=10).headers["Content-Type"].startswith("text/css")
            with pytest.raises(urllib.error.HTTPError, match="404"):
                urllib.request.urlopen(url + "nothing", timeout=10)
            # a browser that asks for the icon anyway gets no content, not a 404 (the page names its own, inline)
            icon = urllib.request.urlopen(url + "favicon.ico", timeout=10)
            assert icon.status == 204 and icon.read() == b"" and icon.headers["Content-Length"] is None
            assert b'<link rel="icon" href="data:image/svg+xml,' in urllib.request.urlopen(url, timeout=10).read()
            ws_url = url.replace("http://", "ws://") + "ws"
            with pytest.raises(Exception, match="403"):  # another site's page may not read the swarm from loopback
                connect(ws_url, origin="http://evil.example", open_timeout=10).close()
            with connect(ws_url, open_timeout=10) as ws:
                first = json.loads(ws.recv(timeout=10))
                assert first["reset"] is True and first["swarm"] == "vw"
                t0 = time.monotonic()
                n, last = 0, first
                while time.monotonic() - t0 < 3.0:
                    last = json.loads(ws.recv(timeout=10))
                    n += 1
                span = time.monotonic() - t0
            assert n <= 20 * span + 1, f"{n} frames in {span:.2f} s"
            assert n >= 10 * span, f"only {n} frames in {span:.2f} s"
            assert len(last["robots"]) == 8 and last["health"]["rates"]["pose"] > 1000, last["health"]
            assert last["health"]["roles"] == {"agent": 1} and last["health"]["gaps"] == 0
            state = json.loads(urllib.request.urlopen(url + "state.json", timeout=10).read())
            assert len(state["robots"]) == 8
        finally:
            stop.set()
            th.join()
            token.undeclare()
        view.send_signal(signal.SIGINT)
        assert view.wait(30) == 0, view.output()


def test_swarm_view_off_loopback_warns_and_a_busy_port_is_refused(procs) -> None:  # type: ignore[no-untyped-def]
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with zenoh.open(_conf("router", ep)):
        view = procs.start([*SWARM, "view", "--connect", ep, "--http", "0.0.0.0:0"])
        url = _url(view)
        line = view.wait_for_line("no authentication", stream="stderr", timeout=30)
        assert line.startswith("swarm view: warning: the viewer listens on 0.0.0.0:") and url.startswith("http://0.0.0.0:")
        port = int(url.rstrip("/").rsplit(":", 1)[1])
        busy = subprocess.run([*SWARM, "view", "--connect", ep, "--http", f"127.0.0.1:{port}"], capture_output=True, text=True, timeout=60)
        assert busy.returncode == 2 and busy.stderr.count("\n") == 1 and "cannot listen there" in busy.stderr, busy.stderr
        view.send_signal(signal.SIGTERM)
        assert view.wait(30) == 0, view.output()


@pytest.mark.slow
def test_swarm_view_on_a_replay(procs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """Unchanged on `swarm replay` output: the recording's poses, beliefs and RMSE; no process is alive (a replay has no tokens)."""
    from websockets.sync.client import connect

    rec = tmp_path / "run.mcap"
    sim = subprocess.run([*SWARM, "sim", "--robots", "3", "--duration", "6", "--swarm", "replayed", "--record", str(rec), "--out", str(tmp_path / "sim"), "--quiet"],
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    assert sim.returncode == 0, sim.stdout + sim.stderr
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    procs.start([*SWARM, "router", "--listen", ep]).wait_for_line("listening", timeout=60)
    view = procs.start([*SWARM, "view", "--connect", ep, "--swarm", "replayed", "--http", "127.0.0.1:0"])
    url = _url(view)
    with connect(url.replace("http://", "ws://") + "ws", open_timeout=10) as ws:
        ws.recv(timeout=10)
        replay = procs.start([*SWARM, "replay", str(rec), "--connect", ep, "--mode", "client", "--speed", "2"])
        seen_beliefs: set[str] = set()
        rmse_points = 0
        robots: list = []
        health: dict = {}
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and replay.poll() is None:
            f = json.loads(ws.recv(timeout=10))
            robots = f["robots"] or robots
            seen_beliefs |= {k for k, v in f["beliefs"].items() if v}
            rmse_points += len(f["rmse"])
            health = f["health"]
        assert replay.wait(60) == 0, replay.output()
    assert sorted(r[0] for r in robots) == ["r0", "r1", "r2"] and {r[1] for r in robots} == {"sim"}
    assert all(r[6] == -1 for r in robots)  # no agent token: neither alive nor dead
    assert seen_beliefs == {"r0", "r1", "r2"} and rmse_points >= 10
    assert health["procs"] == [] and health["gaps"] == 0 and health["rejected"] == 0 and health["rates"], health
    view.send_signal(signal.SIGINT)  # before the router: a client whose router is gone waits for its session's close
    assert view.wait(30) == 0, view.output()


# ---------------------------------------------------------------------------------------------- the browser


def _browser_or_skip() -> str:
    """chromium's path; the test skips with the reason when it or playwright is missing, and fails under CI=true."""
    missing = []
    chromium = shutil.which("chromium")
    if chromium is None:
        missing.append("no chromium on PATH (Debian: apt-get install chromium; `make test` does it as root)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        missing.append("playwright is not installed (pip install -e '.[test]')")
    if missing:
        reason = "; ".join(missing)
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"the browser test cannot run under CI=true: {reason}")
        pytest.skip(reason)
    return chromium  # type: ignore[return-value]


def _children(pid: int) -> list[int]:
    out = []
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                stat = Path(f"/proc/{name}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(name))
    return out


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


@pytest.mark.browser
@pytest.mark.realtime
@pytest.mark.slow
def test_the_page_in_chromium_against_a_live_realtime_sim(procs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    chromium = _browser_or_skip()
    from playwright.sync_api import sync_playwright

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    swarm = f"view-{os.getpid()}"
    sim = procs.start([*SWARM, "sim", "--realtime", "--robots", "4", "--duration", "600", "--swarm", swarm, "--listen", ep,
                       "--view", "127.0.0.1:0", "--out", str(tmp_path / "sim"), "--quiet"])  # fmt: skip
    url = _url(sim)
    # the poses on the bus, as the test's own subscriber hears them: robot -> {t: (x, y)}
    bus: dict[str, dict[float, tuple[float, float]]] = {}
    lock = threading.Lock()
    rejections = Rejections()

    def on_pose(sample: zenoh.Sample) -> None:
        msg = CODECS["pose"].decode(sample.payload.to_bytes(), str(sample.key_expr), rejections)
        if msg is not None:
            with lock:
                bus.setdefault(msg.robot, {})[round(msg.t, 4)] = (msg.x, msg.y)

    with zenoh.open(_conf("client", ep)) as s, s.declare_subscriber(f"swarm/{swarm}/*/pose", on_pose), sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium, headless=True)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 760})
            # every console error of the page, a failed load among them (before the inline icon: /favicon.ico's 404)
            console_errors: list[str] = []
            page.on("console", lambda msg: msg.type == "error" and console_errors.append(f"{msg.text} ({msg.location})"))
            page.on("pageerror", lambda exc: console_errors.append(f"uncaught: {exc}"))
            page.goto(url)
            # four robots drawn, four agents alive (the health panel, from liveliness)
            page.wait_for_function("() => window.swarmView.robots.length === 4 && window.swarmView.alive.agent === 4", timeout=90_000)
            page.wait_for_selector('#roles[data-agents="4"]', timeout=10_000)
            view = page.evaluate("() => window.swarmView")
            assert [r["name"] for r in view["robots"]] == ["r0", "r1", "r2", "r3"] and {r["source"] for r in view["robots"]} == {"sim"}
            assert {(p["robot"], p["role"]) for p in view["procs"] if p["alive"]} >= {("r0", "agent"), ("r1", "agent"), ("r2", "agent"), ("r3", "agent"), ("world", "simulator")}
            # drawn where the bus says: the pose of the same time stamp, and the canvas point maps back to it. The run
            # started before this test's subscriber: compare from a stamp it heard for every robot onwards (once the
            # page drew an earlier pose than the test's first, and the lookup failed: KeyError 1.024)
            wait_for(lambda: len(bus) == 4, 30.0, "the test's own subscriber hearing every robot's pose")
            with lock:
                heard_from = max(min(v) for v in bus.values())
            page.wait_for_function(f"() => window.swarmView.robots.every(r => r.t > {heard_from})", timeout=30_000)
            for _ in range(5):
                view = page.evaluate("() => window.swarmView")
                tf = view["transform"]
                for r in view["robots"]:
                    with lock:
                        x, y = bus[r["name"]][round(r["t"], 4)]
                    assert math.hypot(r["x"] - x, r["y"] - y) < 0.02, (r, x, y)
                    wx, wy = (r["px"] - tf["ox"]) / tf["scale"], (tf["oy"] - r["py"]) / tf["scale"]
                    assert math.hypot(wx - x, wy - y) < 0.02, (r, wx, wy, x, y)
                time.sleep(0.3)
            # the RMSE curve grows; belief ellipses appear after the first readings (0.5 Hz)
            n0 = page.evaluate("() => window.swarmView.rmseLength")
            page.wait_for_function(f"() => window.swarmView.rmseLength > {n0 + 5}", timeout=20_000)
            page.wait_for_function("() => window.swarmView.ellipseCount >= 4", timeout=60_000)
            view = page.evaluate("() => window.swarmView")
            assert view["framesPerSecond"] <= 21 and view["rtf"] == pytest.approx(1.0, abs=0.3), view
            # a click on r0 shows only r0's beliefs (3 neighbours at most); the toggle shows all again
            r0 = next(r for r in view["robots"] if r["name"] == "r0")
            box = page.locator("#arena").bounding_box()
            page.mouse.click(box["x"] + r0["px"], box["y"] + r0["py"])
            page.wait_for_function("() => window.swarmView.selected === 'r0' && window.swarmView.ellipseCount <= 3", timeout=5_000)
            page.locator("#all-beliefs").check()
            page.wait_for_function("() => window.swarmView.selected === null && window.swarmView.showAll", timeout=5_000)
            # pause holds the picture; resume goes on
            page.locator("#pause").click()
            held = page.evaluate("() => window.swarmView.robots[0].t")
            time.sleep(0.5)
            assert page.evaluate("() => window.swarmView.paused && window.swarmView.robots[0].t") == held
            page.locator("#pause").click()
            page.wait_for_function(f"() => !window.swarmView.paused && window.swarmView.robots[0].t > {held}", timeout=5_000)
            # kill r1's agent (after 6 s of swarm time: the picture shows the approach): the page shows it dead within 1 s
            page.wait_for_function("() => window.swarmView.t >= 6", timeout=60_000)
            agents = {_cmdline(c).split("--robot ")[1].split()[0]: c for c in _children(sim.pid) if " agent --robot " in _cmdline(c)}
            assert sorted(agents) == ["r0", "r1", "r2", "r3"], agents
            t_kill = time.time()
            os.kill(agents["r1"], signal.SIGKILL)
            page.wait_for_function("() => window.swarmView.procs.some(p => p.robot === 'r1' && p.role === 'agent' && !p.alive)", timeout=10_000)
            seen = page.evaluate("() => window.swarmView.procs.find(p => p.robot === 'r1' && p.role === 'agent').changedAt") / 1000.0
            print(f"r1's agent killed: dead on the page after {seen - t_kill:.3f} s")
            assert seen - t_kill < 1.0
            page.wait_for_selector('tr[data-key="r1/agent"][data-alive="false"]', timeout=2_000)
            view = page.evaluate("() => window.swarmView")
            assert view["alive"]["agent"] == 3 and next(r for r in view["robots"] if r["name"] == "r1")["agent"] == 0
            time.sleep(3.0)  # r1 standing still for a while in the picture
            screenshot = tmp_path / "view.png"
            page.screenshot(path=str(screenshot))
            print(f"screenshot: {screenshot}")
            assert console_errors == [], console_errors
        finally:
            browser.close()
    sim.send_signal(signal.SIGINT)
    assert sim.wait(60) == 130, sim.output()


def test_tokens_under_ever_new_names_cannot_grow_the_view_without_end() -> None:
    """Found by bench/fuzz.py: a client declaring and undeclaring a token under a new name every 5 ms grew the viewer
    by 35 MiB in 40 s (every dead process kept, and sent in every frame). The most recent DEAD_PROCS_KEPT dead ones
    are shown; older ones are forgotten and counted; the living are never forgotten."""
    from services.view.server import DEAD_PROCS_KEPT

    st = ViewState("s")
    st.token("swarm/s/r0/alive/agent", True, 0.0)
    for k in range(3 * DEAD_PROCS_KEPT):
        st.token(f"swarm/s/fuzz{k}/alive/agent", True, 0.001 * k)
        st.token(f"swarm/s/fuzz{k}/alive/agent", False, 0.001 * k)
    health = json.loads(st.frame_for(ClientCursor(beliefs_seen={}), 1.0))["health"]
    dead = [p for p in health["procs"] if not p[2]]
    assert len(dead) == DEAD_PROCS_KEPT and health["procs_forgotten"] == 2 * DEAD_PROCS_KEPT
    assert {p[0] for p in dead} == {f"fuzz{k}" for k in range(2 * DEAD_PROCS_KEPT, 3 * DEAD_PROCS_KEPT)}  # the most recent
    assert ["r0", "agent", True] in [p[:3] for p in health["procs"]] and health["roles"] == {"agent": 1}
