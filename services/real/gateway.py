"""``swarm gateway``: one Khepera III behind its robot's keys: ``cmd_vel`` in, wheel speeds out; encoders -> ``odom``.

The adapter around :mod:`services.real.khepera` (the sans-IO protocol): a TCP client of the robot
(or of a serial-to-TCP bridge). Every ``1 / odom_rate`` seconds it sends the wheel speeds for the
latest twist (zero once no twist came for ``cmd_timeout``: deadman), limited to ``max_speed`` with
the curvature kept and to ``max_accel`` per wheel, then reads the encoders (``R``) and publishes
``Odometry``: measured u and omega over the period and the dead-reckoned pose, encoder wrap-around
handled. It reconnects with backoff (0.2 s doubling to 5 s); a missing or malformed reply is
counted, never fatal; on every exit it can catch it sends zero speeds.

With ``rab_host``/``rab_port`` set, a second thread is a TCP client of the robot's range-and-bearing
board (:mod:`services.real.rab`, the sans-IO parser), with the same reconnection: the readings of
the board ids in ``rab_ids`` become the robot's ``obs``, one ``RangeBearing`` per ``recv()`` batch
(the board prints all robots seen in one 50 ms cycle at once, so a batch is about one cycle),
stamped with the wall time the batch arrived. Readings of ids not in ``rab_ids``, or mapped to the
robot itself, are counted and dropped; so are malformed lines. Its counters, prefixed ``rab_``, join
the gateway's at exit.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass, field

import zenoh

from agents.core.geometry import wrap_angle
from agents.core.kinematics import KHEPERA3_AXLE, KHEPERA3_MAX_WHEEL_SPEED
from schemas.codec import CODECS, Rejections
from schemas.keys import Keys, check_name
from schemas.messages import Odometry, RangeBearing, Reading
from services.real.khepera import UNITS_PER_MMS, Reply, ReplyParser, encoder_delta, read_encoders, set_speeds, wheel_speeds, wheels_to_twist
from services.real.rab import MAX_ID, RabParser
from services.real.reconnect import connections

log = logging.getLogger("swarm.gateway")
REPLY_TIMEOUT = 0.2  # [s] the longest wait for one reply
COUNTERS = ("periods", "twists", "speed_commands", "odometry", "deadman_stops", "missing_replies", "reconnects")
RAB_RECV_TIMEOUT = 0.2  # [s] a blocking read of the board looks at the stop event this often
# The board link's own counters (besides its parser's), all reported with the prefix rab_.
RAB_COUNTERS = ("reconnects", "obs", "unknown_ids", "own_ids")


@dataclass
class GatewaySettings:
    robot: str
    host: str
    port: int
    swarm: str = "demo"
    axle: float = KHEPERA3_AXLE  # [m]
    units_per_mms: float = UNITS_PER_MMS
    left_sign: int = 1
    right_sign: int = 1
    max_speed: float = KHEPERA3_MAX_WHEEL_SPEED  # [m/s] per wheel
    max_accel: float = 1.0  # [m/s^2] per wheel
    cmd_timeout: float = 0.5  # [s]
    odom_rate: float = 20.0  # [Hz]
    status_every: float = 10.0  # [s]
    rab_host: str | None = None  # the range-and-bearing board's TCP endpoint; None: no board
    rab_port: int | None = None
    rab_ids: dict[int, str] = field(default_factory=dict)  # board id -> robot name

    def __post_init__(self) -> None:
        if (self.rab_host is None) != (self.rab_port is None):
            raise ValueError("the range-and-bearing board needs both a host and a port")
        if self.rab and not self.rab_ids:
            raise ValueError("the range-and-bearing board needs its ids' robot names (--rab-ids 3=r1,4=r2)")
        for board_id, name in self.rab_ids.items():
            if not 0 <= board_id <= MAX_ID:
                raise ValueError(f"board ids are 0..{MAX_ID}, not {board_id}")
            check_name(name, "robot")

    @property
    def rab(self) -> bool:
        return self.rab_host is not None


class _Link:
    """One TCP connection to the robot: a command out, its reply back (or None, counted by the caller)."""

    def __init__(self, conn: socket.socket) -> None:
        self.conn = conn
        self.parser = ReplyParser()
        self.pending: list[Reply] = []

    def ask(self, data: bytes, kind: str) -> Reply | None:
        self.conn.sendall(data)
        deadline = time.monotonic() + REPLY_TIMEOUT
        while True:
            for i, r in enumerate(self.pending):
                if r.kind == kind:
                    del self.pending[: i + 1]  # replies before it answered commands already given up on
                    return r
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self.conn.settimeout(left)
            try:
                data = self.conn.recv(4096)
            except TimeoutError:
                return None
            if not data:
                raise ConnectionResetError("the robot closed the connection")
            self.pending += self.parser.feed(data)


class Gateway:
    def __init__(self, session: zenoh.Session, s: GatewaySettings) -> None:
        self.session = session
        self.s = s
        self.keys = Keys(s.swarm)
        self.rejections = Rejections()
        self.stats = {k: 0 for k in COUNTERS}
        self._lock = threading.Lock()
        self._twist: tuple[float, float, float] | None = None  # u, omega, arrival (monotonic)
        self._wheels = (0.0, 0.0)  # [m/s] last commanded (after the acceleration limit)
        self.pose = [0.0, 0.0, 0.0]  # dead-reckoned in the odometry frame
        self.seq = 0
        self.malformed = 0
        self.rab_parser = RabParser()
        self.rab_stats = {k: 0 for k in RAB_COUNTERS}
        self.rab_seq = 0

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        twist = CODECS["cmd_vel"].decode(sample.payload.to_bytes(), str(sample.key_expr), self.rejections, robot=self.s.robot)
        if twist is not None:
            with self._lock:
                self._twist = (twist.u, twist.omega, time.monotonic())
                self.stats["twists"] += 1

    def wanted_wheels(self, now: float) -> tuple[float, float] | None:
        """Wheel speeds [m/s] for the latest twist (before the acceleration limit); None once no twist came
        for ``cmd_timeout`` (deadman: the wheels stop at once, not along the acceleration ramp)."""
        with self._lock:
            twist = self._twist
        if twist is None or now - twist[2] > self.s.cmd_timeout:
            if twist is not None and self._wheels != (0.0, 0.0):
                self.stats["deadman_stops"] += 1
            return None
        return wheel_speeds(twist[0], twist[1], self.s.axle, self.s.max_speed)

    def _limited(self, wanted: tuple[float, float], dt: float) -> tuple[float, float]:
        step = self.s.max_accel * dt
        return tuple(cur + max(-step, min(step, w - cur)) for cur, w in zip(self._wheels, wanted))  # type: ignore[return-value]

    def _units(self, wheels: tuple[float, float]) -> tuple[int, int]:
        k = 1000.0 * self.s.units_per_mms
        return round(self.s.left_sign * wheels[0] * k), round(self.s.right_sign * wheels[1] * k)

    def run(self, stop: threading.Event) -> dict[str, int]:
        with ExitStack() as stack:
            odom_pub = stack.enter_context(self.session.declare_publisher(self.keys.odom(self.s.robot), congestion_control=zenoh.CongestionControl.BLOCK))
            stack.enter_context(self.session.declare_subscriber(self.keys.cmd_vel(self.s.robot), self._on_cmd))
            stack.enter_context(self.session.liveliness().declare_token(self.keys.alive(self.s.robot, "gateway")))
            if self.s.rab:
                obs_pub = stack.enter_context(self.session.declare_publisher(self.keys.obs(self.s.robot), congestion_control=zenoh.CongestionControl.BLOCK))
                # Its own stop: the board thread ends when run does, whatever ends it (an exception included).
                rab_stop = threading.Event()
                rab_thread = threading.Thread(target=self._read_board, args=(obs_pub, rab_stop), name=f"{self.s.robot}-rab", daemon=True)
                rab_thread.start()
                stack.callback(rab_thread.join)
                stack.callback(rab_stop.set)  # LIFO: set before the join, both before obs_pub is undeclared
            for conn in connections(self.s.host, self.s.port, f"{self.s.robot}: khepera", stop, self.stats):
                link = _Link(conn)
                try:
                    self._drive(link, odom_pub, stop)
                except OSError as exc:
                    log.warning("%s: khepera link lost: %s", self.s.robot, exc)
                finally:
                    self.malformed += sum(v for k, v in link.parser.stats.items() if k != "replies")
                    try:
                        conn.sendall(set_speeds(0, 0))  # whatever ended the loop, the wheels stop
                    except OSError:
                        pass
        counters = {**self.stats, "malformed_replies": self.malformed, "rejected_twists": self.rejections.total}
        if self.s.rab:
            counters.update(self.rab_counters())
        log.info("%s: gateway final: %s", self.s.robot, counters)
        return counters

    def _drive(self, link: _Link, odom_pub: zenoh.Publisher, stop: threading.Event) -> None:
        period = 1.0 / self.s.odom_rate
        reply = link.ask(read_encoders(), "r")
        if reply is None:
            self.stats["missing_replies"] += 1
            raise ConnectionResetError("no reply to the first encoder read")
        ticks = reply.values
        t_prev = time.monotonic()
        next_at = t_prev
        next_status = t_prev + self.s.status_every
        while not stop.is_set():
            next_at += period
            delay = next_at - time.monotonic()
            if delay > 0 and stop.wait(delay):
                return
            now = time.monotonic()
            self.stats["periods"] += 1
            wanted = self.wanted_wheels(now)
            self._wheels = (0.0, 0.0) if wanted is None else self._limited(wanted, now - t_prev)
            if link.ask(set_speeds(*self._units(self._wheels)), "d") is None:
                self.stats["missing_replies"] += 1
            else:
                self.stats["speed_commands"] += 1
            reply = link.ask(read_encoders(), "r")
            if reply is None:
                self.stats["missing_replies"] += 1
                continue
            dl = self.s.left_sign * encoder_delta(ticks[0], reply.values[0])
            dr = self.s.right_sign * encoder_delta(ticks[1], reply.values[1])
            ticks = reply.values
            dt, t_prev = now - t_prev, now
            d, dth = wheels_to_twist(dl, dr, self.s.axle)
            x, y, th = self.pose
            mid = th + 0.5 * dth  # the midpoint heading: second order in dth
            self.pose = [x + d * math.cos(mid), y + d * math.sin(mid), float(wrap_angle(th + dth))]
            odom = Odometry(robot=self.s.robot, t=time.time(), seq=self.seq, u=d / dt, omega=dth / dt, x=self.pose[0], y=self.pose[1], theta=self.pose[2])
            self.seq += 1
            odom_pub.put(CODECS["odom"].encode(odom))
            self.stats["odometry"] += 1
            if now >= next_status:
                next_status = now + self.s.status_every
                log.info("%s: gateway status: %s", self.s.robot, self.stats)

    def rab_counters(self) -> dict[str, int]:
        """The board link's counters and its parser's, prefixed ``rab_``."""
        return {f"rab_{k}": v for k, v in {**self.rab_stats, **self.rab_parser.stats}.items()}

    def _read_board(self, obs_pub: zenoh.Publisher, stop: threading.Event) -> None:
        """The board thread: until ``stop``, (re)connect, parse, publish each batch's readings as one ``RangeBearing``."""
        assert self.s.rab_host is not None and self.s.rab_port is not None
        next_status = time.monotonic() + self.s.status_every
        for conn in connections(self.s.rab_host, self.s.rab_port, f"{self.s.robot}: range-and-bearing board", stop, self.rab_stats):
            conn.settimeout(RAB_RECV_TIMEOUT)
            try:
                while not stop.is_set():
                    try:
                        data = conn.recv(65536)
                    except TimeoutError:
                        data = None  # the board prints only when it sees a robot: silence is normal
                    if data == b"":
                        log.warning("%s: range-and-bearing board closed the connection", self.s.robot)
                        break
                    if data:
                        self._publish_readings(obs_pub, data, time.time())
                    if time.monotonic() >= next_status:
                        next_status = time.monotonic() + self.s.status_every
                        log.info("%s: gateway rab status: %s", self.s.robot, self.rab_counters())
            except OSError as exc:
                log.warning("%s: range-and-bearing board link lost: %s", self.s.robot, exc.strerror or exc)
            self.rab_parser.reset()  # a line cut off by the disconnect is dropped, never glued to the next connection's

    def _publish_readings(self, obs_pub: zenoh.Publisher, data: bytes, t: float) -> None:
        """One ``recv()`` batch, arrived at ``t`` [s, Unix time] -> at most one ``RangeBearing`` on the robot's ``obs``."""
        readings: list[Reading] = []
        for r in self.rab_parser.feed(data):
            neighbor = self.s.rab_ids.get(r.id)
            if neighbor is None:
                self.rab_stats["unknown_ids"] += 1
            elif neighbor == self.s.robot:  # one id map shared by every robot's gateway lists this robot too
                self.rab_stats["own_ids"] += 1
            else:
                readings.append(Reading(neighbor=neighbor, t=t, range=r.range, bearing=r.bearing))
        if readings:  # in real time an empty message says nothing: none is sent
            obs_pub.put(CODECS["obs"].encode(RangeBearing(robot=self.s.robot, t=t, seq=self.rab_seq, readings=readings)))
            self.rab_seq += 1
            self.rab_stats["obs"] += 1
