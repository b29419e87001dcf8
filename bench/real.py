"""Benchmarks of the real-robot services (``swarm tracker``, ``swarm gateway``) on loopback, each beside
a raw Zenoh figure measured in the same run.

All on one embedded Zenoh router (``tcp/127.0.0.1:<free port>``, no multicast scouting) and two client
sessions in this process: a *device* session (the tracker's or the gateway's) and a *bench* session
(the subscriber of the tracker's poses, the publisher of the gateway's twists). The services run in
threads of this process, so they share its GIL with the bench's callbacks (as separate processes they
would not).

1. SwisTrack step -> ``Pose`` on the bus, p50/p99: a SwisTrack-like TCP server here sends one tracking
   step at a time (``$STEP_START``, ``$FRAMENUMBER``, 4 x ``$PARTICLE`` in the 2011 layout,
   ``$STEP_STOP``), stamps ``perf_counter`` just before the ``sendall`` of ``$STEP_STOP`` and the bench
   session's pose callback stamps the arrival (first pose and all 4 of the frame), at most 200 frames/s,
   one after the previous one arrived. Baseline, interleaved frame by frame: a raw put of a payload of
   the pose's size from the device session -> callback on the bench session.
2. Tracking steps per second the tracker sustains with 4 and 32 robots per step: prebuilt steps
   streamed as fast as the socket takes them; poses delivered to the subscriber per second of wall time.
   Baseline: ``NmeaParser.feed`` + ``SwisTrackMapper.map_frame`` alone on the same bytes (no socket, no Zenoh).
3. ``cmd_vel`` put -> ``D`` command at the robot, p50/p99: a gateway against a fake Khepera III that
   stamps each ``D`` line it reads; each twist has a new forward speed, the next one goes out a random
   fraction of a period after the previous one's ``D`` (so twists arrive at a uniform phase of the
   gateway's period), at ``--odom-rate`` 20 Hz (the default) and 200 Hz. The gateway sends a twist as it
   arrives (at most one command per ``--min-period``, 2 ms by default), not at its next period: the
   period's wait is no longer part of the latency. Baseline, interleaved: a raw put of a payload of the
   twist's size from the bench session -> callback on the gateway's session.

4. ROS 2 (``swarm ros2 robot`` and ``swarm ros2 tracker``), both transports: our ``cmd_vel`` put -> the ROS 2
   ``geometry_msgs/Twist`` at the robot's subscriber (the CDR decoded), and a mocap ``PoseStamped`` put ->
   our ``Pose`` at the bench's subscriber, p50/p99, one at a time. **rmw_zenoh**: the robot and the mocap
   driver are plain Zenoh sessions on rmw_zenoh's exact keys (the bench session). **DDS**: the router is
   zenohd loading zenoh-plugin-ros2dds (``make zenohd ros2dds``), the robot and the mocap driver a Cyclone
   DDS participant in this process (``cyclonedds``, the test extra; its reader's data-available listener
   stamps the arrival), so each sample crosses the bridge. Baseline, interleaved: a raw Zenoh put of the
   same size between the same two sessions. Without zenohd, the plugin or cyclonedds the DDS rows say so.

    python bench/real.py [--quick]     (the full run's output: bench/results/real.txt)
"""

from __future__ import annotations

import argparse
import os
import platform
import random
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from datetime import datetime
from importlib.metadata import version

import msgspec
import numpy as np
import zenoh

from schemas.codec import CODECS
from schemas.messages import Pose, Twist
from services.config.runtime import free_tcp_port
from services.config.settings import convert
from services.config.zenoh_config import ZenohOptions, make_config
from services.real.fakes.khepera import FakeKhepera, FakeKheperaSettings
from services.real.gateways.khepera import Gateway, GatewaySettings
from services.real.protocols.khepera import twist_to_wheels
from services.real.protocols.swistrack import NmeaParser, encode_line
from services.real.trackers.swistrack import SwisTrackMapper, Tracker, TrackerSettings

from figures import figure  # noqa: E402  (bench/figures.py; bench/ is this script's first path)
from procs import cpu_model  # noqa: E402  (bench/procs.py)

BLOCK = zenoh.CongestionControl.BLOCK
RECV_CHUNK = 65536  # what the tracker reads at most per recv


def _conf(mode: str, connect: str | None = None, listen: str | None = None) -> zenoh.Config:
    opts = ZenohOptions(mode=mode, connect=(connect,) if connect else (), listen=(listen,) if listen else ())
    assert not opts.scouting  # the project's default: no multicast scouting, nothing leaves loopback
    return make_config(opts)


@contextmanager
def bus() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """(device session, bench session): two clients of an embedded router on a free loopback port."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with zenoh.open(_conf("router", listen=endpoint)):
        with zenoh.open(_conf("client", connect=endpoint)) as dev, zenoh.open(_conf("client", connect=endpoint)) as bench:
            yield dev, bench


@contextmanager
def running(target: Callable[[threading.Event], object], result: dict | None = None) -> Iterator[threading.Event]:
    """``target(stop)`` in a thread; on exit: stop set, thread joined (its return value in ``result``)."""
    stop = threading.Event()

    def body() -> None:
        out = target(stop)
        if result is not None and isinstance(out, dict):
            result.update(out)

    th = threading.Thread(target=body, daemon=True)
    th.start()
    try:
        yield stop
    finally:
        stop.set()
        th.join(timeout=10)
        if th.is_alive():
            raise RuntimeError(f"{target} did not stop within 10 s")


def stats_ms(a: list[float] | np.ndarray) -> str:
    a = np.asarray(a) * 1e3
    return f"p50 {np.median(a):.3f} ms, p99 {np.percentile(a, 99):.3f} ms" if len(a) else "no samples"


def p50(a: list[float] | np.ndarray) -> float:
    return float(np.median(a)) if len(a) else float("nan")


# --- 1 and 2: the tracker -------------------------------------------------------------------------


def step_lines(number: int, robots: int) -> tuple[bytes, bytes]:
    """One tracking step as SwisTrack writes it (2011 layout, world coordinates in mm, ``%f`` numbers):
    (the lines up to the last ``$PARTICLE``, the ``$STEP_STOP`` line). Robot ``r<i>`` has tracker id ``i``."""
    lines = [encode_line("STEP_START"), encode_line("FRAMENUMBER", number)]
    for i in range(robots):
        x = 500.0 + 90.0 * (i % 8) + 0.01 * number  # [mm]
        y = 500.0 + 90.0 * (i // 8)
        theta = (0.001 * number + 0.2 * i) % 3.0
        f = [f"{v:.6f}" for v in (2.0 * x, 2.0 * y, theta, x, y)]
        lines.append(encode_line("PARTICLE", i, *f))
    return b"".join(lines), encode_line("STEP_STOP")


def tracker_settings(robots: int, **more: object) -> TrackerSettings:
    return convert({"ids": {i: f"r{i}" for i in range(robots)}, "units": "mm", **more}, TrackerSettings)


@contextmanager
def swistrack_and_tracker(dev: zenoh.Session, swarm: str, robots: int, result: dict) -> Iterator[socket.socket]:
    """A one-client SwisTrack-like server here and a Tracker (thread, device session) connected to it:
    the server's side of the connection. Everything closed on exit, the tracker's counters in ``result``."""
    with socket.create_server(("127.0.0.1", 0)) as server, ExitStack() as conns:
        server.settimeout(10.0)
        port = server.getsockname()[1]
        tracker = Tracker(dev, tracker_settings(robots, swistrack=f"127.0.0.1:{port}", swarm=swarm, status_every=86_400.0))
        with running(tracker.run, result):
            conn, _ = server.accept()
            conns.enter_context(conn)  # closed once the tracker has stopped: it never sees the server go away
            # the step's lines go out in two writes: NODELAY, so that Nagle's algorithm cannot hold $STEP_STOP back
            # until the first write is acknowledged (on loopback it made no measurable difference)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.recv(4096)  # the tracker's $SUBSCRIBE (read and ignored: SwisTrack's filter is not modelled)
            yield conn


def tracker_latency(dev: zenoh.Session, bench: zenoh.Session, frames: int, robots: int = 4, rate: float = 200.0) -> dict[str, np.ndarray | dict]:
    swarm = "bench-lat"
    warm = 50
    dec = msgspec.msgpack.Decoder(Pose)
    lock = threading.Lock()
    arrivals: dict[int, list[float]] = {}
    want = [-1]
    done = threading.Event()

    def on_pose(sample: zenoh.Sample) -> None:
        t = time.perf_counter()
        seq = dec.decode(sample.payload.to_bytes()).seq  # every robot is in every frame: seq = the frame's index
        with lock:
            ts = arrivals.setdefault(seq, [])
            ts.append(t)
            if seq == want[0] and len(ts) == robots:
                done.set()

    raw_at = [0.0]
    raw_done = threading.Event()

    def on_raw(sample: zenoh.Sample) -> None:
        raw_at[0] = time.perf_counter()
        raw_done.set()

    size = len(CODECS["pose"].encode(Pose(robot="r0", t=time.time(), seq=frames, x=1.0, y=1.0, theta=0.1, source="tracker")))
    payload = bytes(size)
    steps = [step_lines(k + 1, robots) for k in range(warm + frames)]
    first, every, raw, lost = [], [], [], 0
    counters: dict[str, int] = {}
    with (
        bench.declare_subscriber(f"swarm/{swarm}/*/pose", on_pose),
        bench.declare_subscriber("bench/raw/pose", on_raw),
        dev.declare_publisher("bench/raw/pose", congestion_control=BLOCK) as raw_pub,
        swistrack_and_tracker(dev, swarm, robots, counters) as conn,
    ):
        t_next = time.perf_counter()
        for k, (head, stop_line) in enumerate(steps):
            delay = t_next - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            t_next = max(time.perf_counter(), t_next) + 1.0 / rate
            with lock:
                want[0] = k
                done.clear()
            conn.sendall(head)
            t0 = time.perf_counter()
            conn.sendall(stop_line)
            if not done.wait(2.0):
                lost += 1
                continue
            raw_done.clear()
            t1 = time.perf_counter()
            raw_pub.put(payload)
            got_raw = raw_done.wait(2.0)
            if k < warm:  # the pose publishers are declared on the first frame
                continue
            with lock:
                ts = arrivals[k]
            first.append(min(ts) - t0)
            every.append(max(ts) - t0)
            if got_raw:
                raw.append(raw_at[0] - t1)
    return {"first": np.array(first), "all": np.array(every), "raw": np.array(raw), "lost": lost, "size": size, "counters": counters}


def tracker_throughput(dev: zenoh.Session, bench: zenoh.Session, robots: int, frames: int) -> dict[str, float]:
    swarm = f"bench-fps{robots}"
    warm = 20
    lock = threading.Lock()
    count = [0]
    last = [0.0]
    target = [warm * robots]
    done = threading.Event()

    def on_pose(sample: zenoh.Sample) -> None:
        t = time.perf_counter()
        with lock:
            count[0] += 1
            last[0] = t
            if count[0] >= target[0]:
                done.set()

    warm_bytes = b"".join(b"".join(step_lines(k + 1, robots)) for k in range(warm))
    data = b"".join(b"".join(step_lines(warm + k + 1, robots)) for k in range(frames))
    counters: dict[str, int] = {}
    with bench.declare_subscriber(f"swarm/{swarm}/*/pose", on_pose), swistrack_and_tracker(dev, swarm, robots, counters) as conn:
        conn.sendall(warm_bytes)  # the tracker declares its publishers on the first frame
        if not done.wait(10.0):
            raise RuntimeError(f"warm-up: {count[0]} of {warm * robots} poses")
        with lock:
            done.clear()
            target[0] = (warm + frames) * robots
        t0 = time.perf_counter()
        conn.sendall(data)
        t_sent = time.perf_counter()
        done.wait(120.0)
        with lock:
            delivered = count[0] - warm * robots
            t_last = last[0]
    wall = t_last - t0
    return {
        "frames_s": delivered / robots / wall,
        "poses_s": delivered / wall,
        "delivered": delivered,
        "expected": frames * robots,
        "send_s": t_sent - t0,
        "wall": wall,
        "bytes": len(data),
        "nmea_bad": sum(counters.get(f"nmea_{k}", 0) for k in ("bad_checksum", "malformed", "overlong", "unknown", "cut_frames")),
    }


def parse_map(robots: int, frames: int, encode: bool = False) -> float:
    """Steps/s of ``NmeaParser.feed`` + ``SwisTrackMapper.map_frame`` (and the Pose encoding with ``encode``) alone."""
    data = b"".join(b"".join(step_lines(k + 1, robots)) for k in range(frames))
    best = float("inf")
    for _ in range(3):  # best of 3: the least disturbed pass on a shared machine
        parser, mapper = NmeaParser("2011"), SwisTrackMapper(tracker_settings(robots))
        enc = CODECS["pose"].encode
        n = 0
        t0 = time.perf_counter()
        for i in range(0, len(data), RECV_CHUNK):
            for frame in parser.feed(data[i : i + RECV_CHUNK]):
                poses = mapper.map_frame(frame)
                if encode:
                    for r, x, y, th in poses:
                        enc(Pose(robot=r, t=1.0, seq=n, x=x, y=y, theta=th, source="tracker"))
                n += 1
        best = min(best, time.perf_counter() - t0)
        assert n == frames and mapper.stats["poses"] == frames * robots
    return frames / best


# --- 3: the gateway -------------------------------------------------------------------------------


class StampedKhepera(FakeKhepera):
    """The fake Khepera III, stamping (``perf_counter``) each ``D`` line as it reads it."""

    def __init__(self, s: FakeKheperaSettings) -> None:
        super().__init__(s)
        self.cond = threading.Condition()
        self.d_log: list[tuple[float, int, int]] = []

    def answer(self, line: str) -> str | None:
        t = time.perf_counter()
        fields = line.strip().split(",")
        if fields[0] == "D" and len(fields) == 3:
            try:
                left, right = (int(f.lstrip("ld")) for f in fields[1:])
            except ValueError:
                pass
            else:
                with self.cond:
                    self.d_log.append((t, left, right))
                    self.cond.notify_all()
        return super().answer(line)


class StampedGateway(Gateway):
    """The gateway, stamping each twist's arrival in its ``cmd_vel`` callback (the Zenoh hop alone)."""

    def __init__(self, session: zenoh.Session, s: GatewaySettings) -> None:
        super().__init__(session, s)
        self.arrived: list[float] = []
        take = self.commands.on_sample  # the callback run() subscribes with

        def stamped(sample: zenoh.Sample) -> None:
            self.arrived.append(time.perf_counter())
            take(sample)

        self.commands.on_sample = stamped  # type: ignore[method-assign]


def gateway_latency(dev: zenoh.Session, bench: zenoh.Session, rate: float, twists: int) -> dict:
    robot, swarm = "k1", f"bench-gw{int(rate)}"
    warm = 10
    period = 1.0 / rate
    rng = random.Random(0)
    fake = StampedKhepera(FakeKheperaSettings(port=0))
    # max_accel at its bound: a new speed is commanded (nearly) whole in the next period (the default 1 m/s^2 ramps it over several)
    options = {"robot": robot, "swarm": swarm, "odom_rate": rate, "max_accel": 50.0, "status_every": 86_400.0}
    raw_at = [0.0]
    raw_done = threading.Event()

    def on_raw(sample: zenoh.Sample) -> None:
        raw_at[0] = time.perf_counter()
        raw_done.set()

    lat, hop, raw, lost = [], [], [], 0
    counters: dict[str, int] = {}
    size = 0
    with fake, running(fake.serve):
        gw = StampedGateway(dev, convert({**options, "khepera": f"127.0.0.1:{fake.port}"}, GatewaySettings))
        with (
            dev.declare_subscriber("bench/raw/twist", on_raw),
            bench.declare_publisher("bench/raw/twist", congestion_control=BLOCK) as raw_pub,
            bench.declare_publisher(f"swarm/{swarm}/{robot}/cmd_vel", congestion_control=BLOCK) as pub,
            running(gw.run, counters),
        ):
            deadline = time.monotonic() + 10
            while gw.stats["odometry"] < 3:  # connected and driving
                if time.monotonic() > deadline:
                    raise RuntimeError("the gateway did not start driving the fake Khepera")
                time.sleep(0.01)
            t_start, periods0 = time.perf_counter(), gw.stats["periods"]
            for i in range(warm + twists):
                u = 0.02 + 0.001 * (i % 150)  # [m/s] each twist a new speed (144 motor units apart)
                want = twist_to_wheels(u, 0.0)
                payload = CODECS["cmd_vel"].encode(Twist(robot=robot, t=time.time(), seq=i, u=u, omega=0.0))
                size = len(payload)
                with fake.cond:
                    seen = len(fake.d_log)
                n_arrived = len(gw.arrived)
                t_put = time.perf_counter()
                pub.put(payload)
                t_d = None
                with fake.cond:
                    end = time.monotonic() + 2.0
                    while t_d is None:
                        for t, left, right in fake.d_log[seen:]:
                            if abs(left - want[0]) <= 1 and abs(right - want[1]) <= 1:  # +-1: float rounding of the ramp
                                t_d = t
                                break
                        seen = len(fake.d_log)
                        if t_d is None and not fake.cond.wait(max(0.0, end - time.monotonic())):
                            break
                if t_d is None:
                    lost += 1
                    continue
                raw_done.clear()
                t1 = time.perf_counter()
                raw_pub.put(bytes(size))
                got_raw = raw_done.wait(2.0)
                if i >= warm:
                    lat.append(t_d - t_put)
                    if len(gw.arrived) > n_arrived:
                        hop.append(gw.arrived[n_arrived] - t_put)
                    if got_raw:
                        raw.append(raw_at[0] - t1)
                time.sleep(rng.uniform(0.0, period))  # the next twist at a random phase of the gateway's period
            achieved = (gw.stats["periods"] - periods0) / (time.perf_counter() - t_start)
    return {"lat": np.array(lat), "hop": np.array(hop), "raw": np.array(raw), "lost": lost, "achieved": achieved, "size": size, "counters": counters}


def ros2_latency(dev: zenoh.Session, bench: zenoh.Session, transport: str, n: int, dds: object | None = None) -> dict[str, np.ndarray]:
    """4: (cmd_vel -> Twist at the robot, PoseStamped -> our Pose, raw put of each size) [s] over ``transport``;
    ``dds``: the DDS side (:class:`DdsSide`) when the transport is ``dds``."""
    from services.real.gateways.ros2 import Ros2Gateway, Ros2GatewaySettings
    from services.real.protocols import ros2
    from services.real.trackers.ros2 import Ros2Tracker, Ros2TrackerSettings

    swarm = f"bench-ros2-{transport.replace('_', '')}"
    gs = convert({"robot": "r0", "swarm": swarm, "transport": transport, "max_accel": 50.0, "rate": 20.0, "status_every": 86_400.0}, Ros2GatewaySettings)
    ts = convert({"robots": ["r0"], "swarm": swarm, "transport": transport, "status_every": 86_400.0, "lost_after": 60.0}, Ros2TrackerSettings)
    got: dict[str, tuple[float, float]] = {}
    cond = threading.Condition()

    def arrived(what: str, value: float) -> None:
        with cond:
            got[what] = (time.perf_counter(), value)
            cond.notify_all()

    def wait(what: str, want: float, timeout: float = 2.0) -> float | None:
        end = time.monotonic() + timeout
        with cond:
            while not (what in got and abs(got[what][1] - want) < 1e-9):
                left = end - time.monotonic()
                if left <= 0 or not cond.wait(left):
                    return None
            return got[what][0]

    out: dict[str, list[float]] = {"cmd": [], "pose": [], "raw_cmd": [], "raw_pose": []}
    with ExitStack() as stack:
        if dds is None:  # rmw_zenoh: the robot's subscriber and the mocap driver's publisher on rmw_zenoh's keys
            stack.enter_context(bench.declare_subscriber(ros2.data_key("rmw_zenoh", 0, "/r0/cmd_vel", ros2.TWIST),
                                                         lambda smp: arrived("cmd", ros2.decode_twist(smp.payload.to_bytes())[0])))  # fmt: skip
            mocap = stack.enter_context(bench.declare_publisher(ros2.data_key("rmw_zenoh", 0, "/vrpn_mocap/r0/pose", ros2.POSE_STAMPED)))
            put_pose: Callable[[float], None] = lambda x: mocap.put(ros2.encode_pose_stamped(x, 0.0, 0.0, time.time()))  # noqa: E731
        else:
            dds.on_twist = lambda u: arrived("cmd", u)  # type: ignore[attr-defined]
            put_pose = dds.write_pose  # type: ignore[attr-defined]
        stack.enter_context(bench.declare_subscriber(f"swarm/{swarm}/r0/pose", lambda smp: arrived("pose", CODECS["pose"].decode(
            smp.payload.to_bytes(), "", _REJECT).x)))  # fmt: skip
        stack.enter_context(dev.declare_subscriber("bench/raw/ros2", lambda smp: arrived("raw", float(len(smp.payload.to_bytes())))))
        raw_pub = stack.enter_context(bench.declare_publisher("bench/raw/ros2", congestion_control=BLOCK))
        cmd_pub = stack.enter_context(bench.declare_publisher(f"swarm/{swarm}/r0/cmd_vel", congestion_control=BLOCK))
        stack.enter_context(running(Ros2Gateway(dev, gs).run))
        stack.enter_context(running(Ros2Tracker(dev, ts).run))
        deadline = time.monotonic() + 20.0
        while wait("cmd", 0.0, 0.5) is None or wait("pose", -1.0, 0.05) is None:  # routes up: the gateway's zero, a pose through
            put_pose(-1.0)
            if time.monotonic() > deadline:
                raise RuntimeError(f"ROS 2 over {transport}: no route within 20 s")
        cmd_size = len(ros2.encode_twist(0.0, 0.0))
        pose_size = len(ros2.encode_pose_stamped(0.0, 0.0, 0.0, 0.0))
        for i in range(n + 10):
            u = 0.01 + 0.0001 * i
            t = time.perf_counter()
            cmd_pub.put(CODECS["cmd_vel"].encode(Twist(robot="r0", t=time.time(), seq=i, u=u, omega=0.0)))
            t_cmd = wait("cmd", u)
            t1 = time.perf_counter()
            put_pose(u)
            t_pose = wait("pose", u)
            t2 = time.perf_counter()
            raw_pub.put(bytes(cmd_size))
            t_raw = wait("raw", float(cmd_size))
            t3 = time.perf_counter()
            raw_pub.put(bytes(pose_size + 1))  # one byte more: told apart from the previous raw sample
            t_raw2 = wait("raw", float(pose_size + 1))
            if i >= 10 and None not in (t_cmd, t_pose, t_raw, t_raw2):
                out["cmd"].append(t_cmd - t)  # type: ignore[operator]
                out["pose"].append(t_pose - t1)  # type: ignore[operator]
                out["raw_cmd"].append(t_raw - t2)  # type: ignore[operator]
                out["raw_pose"].append(t_raw2 - t3)  # type: ignore[operator]
            time.sleep(random.uniform(0.0, 0.05))  # a random phase of the gateway's period (it sends on arrival)
    return {k: np.array(v) for k, v in out.items()} | {"cmd_size": cmd_size, "pose_size": pose_size}  # type: ignore[return-value]


class DdsSide:
    """The DDS robot and mocap driver for 4: a Cyclone DDS participant with ROS 2's names and graph (tests/dds_robot.py)."""

    def __init__(self, domain: int) -> None:
        import sys
        from pathlib import Path

        sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
        from cyclonedds.core import Listener

        import dds_robot as d

        self.d = d
        self.on_twist: Callable[[float], None] = lambda u: None
        self.robot = d.DdsRobot(domain, "r0")  # its topics and ros_discovery_info; its own loop is not started
        self.robot.cmd.set_listener(Listener(on_data_available=self._take))

    def _take(self, reader) -> None:  # type: ignore[no-untyped-def]
        for t in reader.take(N=100):
            self.on_twist(t.linear.x)

    def write_pose(self, x: float) -> None:
        d = self.d
        now = time.time()
        self.robot.mocap.write(d.PoseStamped(header=d.Header(stamp=d.Time(sec=int(now), nanosec=int(now % 1 * 1e9)), frame_id="world"),
                                             pose=d.Pose(position=d.Point(x=x))))  # fmt: skip


_REJECT = None  # set in main: the pose decoder's rejection tally


@contextmanager
def dds_bridge(tmp: str) -> Iterator[tuple[zenoh.Session, zenoh.Session, int] | str]:
    """zenohd with zenoh-plugin-ros2dds on a free port and a DDS domain of its own, and two client sessions; or the
    reason it cannot run here (a string)."""
    import subprocess
    from pathlib import Path

    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "bayesian-rendezvous"
    zenohd = Path(os.environ.get("SWARM_ZENOHD") or cache / "zenohd-1.10.2" / "bin" / "zenohd")
    plugin = Path(os.environ.get("SWARM_ROS2DDS") or cache / "zenoh-target" / "release" / "libzenoh_plugin_ros2dds.so")
    missing = [str(p) for p in (zenohd, plugin) if not p.is_file()]
    try:
        import cyclonedds  # noqa: F401
    except ImportError:
        missing.append("the cyclonedds package (pip install -e '.[test]')")
    if missing:
        yield "not run: no " + ", ".join(missing) + " (make zenohd ros2dds)"
        return
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
    from dds_robot import loopback_config

    os.environ["CYCLONEDDS_URI"] = loopback_config(Path(tmp))
    port = free_tcp_port()
    domain = 1 + port % 200
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([str(zenohd), "--no-multicast-scouting", "-l", endpoint, "--plugin-search-dir", str(plugin.parent), "-P", "ros2dds",
                               "--cfg", f"plugins/ros2dds/domain:{domain}"], env={**os.environ, "ROS_DISTRO": "jazzy"},
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        deadline = time.monotonic() + 20
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                if time.monotonic() > deadline or router.poll() is not None:
                    raise RuntimeError("zenohd with the ros2dds plugin did not listen") from None
                time.sleep(0.05)
        with zenoh.open(_conf("client", connect=endpoint)) as dev, zenoh.open(_conf("client", connect=endpoint)) as bench:
            yield dev, bench, domain
    finally:
        router.terminate()
        router.wait(10)


def report_ros2(transport: str, r: dict, n: int) -> None:
    for what, label, raw, size in (("cmd", "cmd_vel put -> Twist at the robot", "raw_cmd", "cmd_size"), ("pose", "PoseStamped put -> our Pose", "raw_pose", "pose_size")):
        print(f"   {transport:9s} {label:33s}: {stats_ms(r[what])}; baseline raw zenoh {r[size]} B put: {stats_ms(r[raw])}; "
              f"ratio p50 {p50(r[what]) / p50(r[raw]):.1f}x ({len(r[what])} of {n})")  # fmt: skip
        figure(f"ROS 2 over {transport}: {label}, p50", p50(r[what]) * 1e3, "ms", baseline=p50(r[raw]) * 1e3, baseline_name="raw Zenoh put -> callback",
               ratio=p50(r[what]) / p50(r[raw]), ratio_name="the raw put")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small counts (a smoke run)")
    args = ap.parse_args()
    q = args.quick
    load = ", ".join(f"{v:.2f}" for v in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    print(
        f"machine: {cpu_model()}, {os.cpu_count()} cores, {platform.platform()}, python {platform.python_version()}, "
        f"zenoh {version('eclipse-zenoh')}; {datetime.now():%Y-%m-%d %H:%M}; load average {load}"
    )
    print("one embedded router on loopback, two client sessions; the services, the fakes and the subscribers in threads of this process (one GIL)")
    with bus() as (dev, bench):
        # 1
        n = 200 if q else 1000
        r = tracker_latency(dev, bench, n)
        print(f"\n1. SwisTrack $STEP_STOP sent -> Pose callback, 4 robots per step, {n} steps at <= 200/s ({r['lost']} lost):")
        print(f"   first pose of the step: {stats_ms(r['first'])}")
        print(f"   all 4 poses:            {stats_ms(r['all'])}")
        print(f"   baseline, raw zenoh {r['size']} B put -> callback, same sessions, interleaved: {stats_ms(r['raw'])}")
        print(f"   ratio first pose / raw, p50: {p50(r['first']) / p50(r['raw']):.1f}x; all 4 / raw: {p50(r['all']) / p50(r['raw']):.1f}x")
        figure("SwisTrack step -> first Pose, p50", p50(r["first"]) * 1e3, "ms", baseline=p50(r["raw"]) * 1e3, baseline_name="raw Zenoh put -> callback",
               ratio=p50(r["first"]) / p50(r["raw"]), ratio_name="the raw put")  # fmt: skip
        bad = {k: v for k, v in r["counters"].items() if k.startswith("nmea_") and k not in ("nmea_lines", "nmea_frames") and v}
        if bad or r["counters"].get("unknown_ids"):
            print(f"   tracker counters: {r['counters']}")
        # 2
        frames = 1000 if q else 5000
        print(f"\n2. tracking steps/s the tracker sustains, {frames} prebuilt steps streamed as fast as the socket takes them (SwisTrack itself: ~30 steps/s):")
        for robots in (4, 32):
            t = tracker_throughput(dev, bench, robots, frames)
            base = parse_map(robots, frames)
            base_enc = parse_map(robots, frames, encode=True)
            miss = "" if t["delivered"] == t["expected"] else f" ONLY {t['delivered']} of {t['expected']} poses"
            print(
                f"   {robots:2d} robots: {t['frames_s']:7.0f} steps/s = {t['poses_s']:7.0f} poses/s on the bus "
                f"({t['bytes'] / 1e6:.1f} MB in {t['wall']:.2f} s, {t['frames_s'] / 30:.0f}x SwisTrack's rate){miss}"
                + (f", nmea errors {t['nmea_bad']}" if t["nmea_bad"] else "")
            )
            print(
                f"             baseline parse + map alone: {base:7.0f} steps/s (+ Pose encoding: {base_enc:.0f}); "
                f"tracker / baseline {t['frames_s'] / base:.2f}"
            )
        # 3
        print("\n3. gateway: cmd_vel put -> D command read by the fake Khepera III (twists at a random phase of the period):")
        for rate, count in ((20.0, 40 if q else 500), (200.0, 100 if q else 1000)):
            g = gateway_latency(dev, bench, rate, count)
            print(
                f"   --odom-rate {rate:3.0f} Hz (period {1e3 / rate:.0f} ms, achieved {g['achieved']:.1f} Hz), {count} twists ({g['lost']} lost): "
                f"{stats_ms(g['lat'])}"
            )
            print(f"       of which put -> the gateway's cmd_vel callback: {stats_ms(g['hop'])}")
            print(
                f"       baseline raw zenoh {g['size']} B put -> callback, same sessions, interleaved: {stats_ms(g['raw'])}; "
                f"ratio p50 {p50(g['lat']) / p50(g['raw']):.1f}x"
            )
            c = g["counters"]
            figure(f"gateway cmd_vel put -> D, --odom-rate {rate:g}, p50", p50(g["lat"]) * 1e3, "ms", baseline=p50(g["raw"]) * 1e3,
                   baseline_name="raw Zenoh put -> callback", ratio=p50(g["lat"]) / p50(g["raw"]), ratio_name="the raw put",
                   target="p50 <= 2 ms", met=p50(g["lat"]) * 1e3 <= 2.0)  # fmt: skip
            print(
                f"       D commands {c['speed_commands']}, of which sent on a twist's arrival {c['arrival_commands']}; "
                f"what waiting for the period would add: p50 {0.5e3 / rate:.1f} ms, p99 {0.99e3 / rate:.1f} ms"
            )
            if c.get("missing_replies") or c.get("rejected_twists") or c.get("malformed_replies") or c.get("deadman_stops"):
                print(f"       gateway counters: {c}")
        # 4
        global _REJECT
        from schemas.codec import Rejections

        _REJECT = Rejections()
        n4 = 100 if q else 500
        print(f"\n4. ROS 2: {n4} samples each, one at a time (the DDS rows through zenohd's zenoh-plugin-ros2dds and a Cyclone DDS participant):")
        report_ros2("rmw_zenoh", ros2_latency(dev, bench, "rmw_zenoh", n4), n4)
    import tempfile

    with tempfile.TemporaryDirectory() as tmp, dds_bridge(tmp) as dds_bus:
        if isinstance(dds_bus, str):
            print(f"   dds       {dds_bus}")
        else:
            ddev, dbench, domain = dds_bus
            report_ros2("dds", ros2_latency(ddev, dbench, "dds", n4, DdsSide(domain)), n4)
    print("\nall services, sockets and sessions closed")


if __name__ == "__main__":
    main()
