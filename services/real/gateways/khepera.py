"""``swarm gateway``: one Khepera III behind its robot's keys: ``cmd_vel`` in, wheel speeds out; encoders -> ``odom``.

A gateway is a protocol, a link and the drive model: the Khepera III serial protocol
(:mod:`services.real.protocols.khepera`, sans-IO) on a :class:`~services.real.links.tcp.Link` to the
robot's serial line (the robot's own TCP server or a serial-to-TCP bridge), and every wheel command
from the one :class:`~services.real.drive.DriveModel` (deadman, velocity and acceleration limits on the
command's own clock, zero on every exit). A twist is sent to the wheels as it arrives: ``D`` with the
drive model's wheel speeds at once, at most one command per ``min_period`` (a burst of twists is
thinned to its latest, never queued). Every ``1 / odom_rate`` seconds, twists or none, it sends ``D``
(the deadman is looked at there: a lost agent's robot stops within a period of ``cmd_timeout``), reads
the encoders (``R``, 32-bit wrap-around handled) and publishes ``Odometry`` (measured u and omega over
the period and the pose dead-reckoned by the :class:`~services.real.drive.Odometer`). On every connection the first command is zero speeds (a robot
keeps its last speeds while its line is down); on every exit it can catch, the last is zero speeds.

A reply that does not come within ``reply_timeout`` is counted (``missing_replies``), never fatal once
driving; a robot whose replies come, but later than ``reply_timeout`` (``late_replies``), is named in one
warning line with the delay measured, since such a robot is never driven: the first encoder read of a
connection must be answered in time. With ``rab``, a second link reads the robot's range-and-bearing
board (:mod:`services.real.gateways.rab_board`) and publishes its readings as the robot's ``obs``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from contextlib import ExitStack
from typing import Annotated, Literal

import msgspec
import zenoh

from schemas.codec import Publication
from schemas.keys import Keys
from services.config.settings import Endpoint, Name, Seconds
from services.real.drive import CommandClock, DriveModel, DriveSettings, Odometer
from services.real.gateways.commands import Commands
from services.real.gateways.rab_board import Board, BoardSettings
from services.real.links.tcp import Connection, Link, LinkClosed
from services.real.protocols.khepera import METRES_PER_TICK, UNITS_PER_MMS, Reply, ReplyParser, encoder_delta, read_encoders, set_speeds

log = logging.getLogger("swarm.gateway")
# the gateway's own counters; the link's (reconnects, links_lost) and the drive model's (twists, deadman_stops, ...) join them
# speed_commands counts every D answered, arrival_commands those sent on a twist's arrival (between two periods)
COUNTERS = ("periods", "late_periods", "speed_commands", "arrival_commands", "odometry", "missing_replies", "late_replies")
MAX_REPLY_TIMEOUT = 2.0  # [s] a serial line at 115200 baud answers in milliseconds; seconds mean a broken link
STOP_TIMEOUT = 5.0  # [s] stop_wheels: how long to keep trying a robot whose gateway died
LATE_NOTE_EVERY = 10.0  # [s] the "replies come late" warning, at most this often


class KheperaOptions(DriveSettings, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Everything about driving a Khepera III but its name and endpoint: the lab file's ``[gateway]``.

    The drive's limits (:class:`DriveSettings`); ``units_per_mms`` motor units per mm/s (144.01 before firmware
    3.0, 218.72 from 3.0); ``left_sign``/``right_sign`` for a wheel mounted the other way round; ``odom_rate``
    [Hz] periodic commands and encoder reads per second; ``min_period`` [s] the shortest time between two wheel
    commands (a twist that arrives sooner waits for it); ``reply_timeout`` [s] the longest wait for one reply."""

    units_per_mms: Annotated[float, msgspec.Meta(gt=1.0, le=10_000.0)] = UNITS_PER_MMS
    left_sign: Literal[1, -1] = 1
    right_sign: Literal[1, -1] = 1
    odom_rate: Annotated[float, msgspec.Meta(ge=1.0, le=500.0)] = 20.0
    # 2 ms: about one D and its reply at 115200 baud, so by default a twist waits only for the line
    min_period: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.002
    reply_timeout: Annotated[float, msgspec.Meta(ge=0.005, le=MAX_REPLY_TIMEOUT)] = 0.2
    status_every: Seconds = 10.0

    def __post_init__(self) -> None:
        # the deadman is looked at once per period: two looks within it, or a lost agent drives on for a period more
        if self.odom_rate * self.cmd_timeout < 2.0:
            raise ValueError(
                f"odom_rate {self.odom_rate:g} Hz looks at the {self.cmd_timeout:g} s deadman less than twice within it: "
                f"give odom_rate >= {2.0 / self.cmd_timeout:g} Hz or a longer cmd_timeout"
            )
        # the period's command waits for min_period too: a min_period longer than the period would hold every one of them
        if self.min_period > 1.0 / self.odom_rate:
            raise ValueError(
                f"min_period {self.min_period:g} s is longer than the command period of {1.0 / self.odom_rate:g} s "
                f"(odom_rate {self.odom_rate:g} Hz): give min_period <= {1.0 / self.odom_rate:g} s or a lower odom_rate"
            )


class GatewaySettings(KheperaOptions, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``swarm gateway``'s settings: the robot, its serial line (HOST:PORT), the swarm, the options, the board."""

    robot: Name
    khepera: Endpoint
    swarm: Name = "demo"
    rab: BoardSettings | None = None


def wheel_units(s: KheperaOptions, wheels: tuple[float, float]) -> tuple[int, int]:
    """Wheel speeds (left, right) [m/s] -> the robot's speed units for ``D``, with the wheels' signs."""
    k = 1000.0 * s.units_per_mms
    return round(s.left_sign * wheels[0] * k), round(s.right_sign * wheels[1] * k)


def stop_wheels(s: GatewaySettings, timeout: float = STOP_TIMEOUT) -> bool:
    """The last resort for a robot whose gateway died without running its exit (SIGKILL, a crash): connect to
    its serial line and send zero speeds, taken from the drive model like every wheel command. True once the
    robot acknowledged them (its ``d`` reply); tried, reconnecting with backoff, for up to ``timeout`` [s].
    A robot keeps its last speeds while its line is silent, so nothing else would stop it."""
    stop = threading.Event()
    timer = threading.Timer(timeout, stop.set)
    timer.daemon = True
    acknowledged: list[bool] = []

    def use(conn: Connection) -> None:
        link = KheperaLink(conn, s.reply_timeout, {k: 0 for k in COUNTERS})
        zero = wheel_units(s, DriveModel(s, 1.0 / s.odom_rate).stop(time.monotonic()))
        while not stop.is_set():
            if link.ask(set_speeds(*zero), "d") is not None:
                acknowledged.append(True)
                stop.set()

    host, _, port = s.khepera.rpartition(":")
    timer.start()
    try:
        Link(host, int(port), f"{s.robot}: khepera (stopping its wheels)", stop).run(use)
    finally:
        timer.cancel()
    return bool(acknowledged)


class KheperaLink:
    """Commands out, their replies back, on one connection: :meth:`ask` returns the reply to *its* command,
    or None when none came in time. Replies are paired with the commands they answer in order (the robot
    answers in order), so a late reply to a command already given up on is never taken for the answer to
    the next one: it is counted in ``late_replies``, the shortest such delay kept in ``late``."""

    def __init__(self, conn: Connection, reply_timeout: float, stats: dict[str, int]) -> None:
        self.conn = conn
        self.timeout = reply_timeout
        self.stats = stats
        self.parser = ReplyParser()
        self._asked: deque[tuple[str, int, float]] = deque()  # (reply letter, number, sent at) not answered yet
        self._n = 0
        self.late: float | None = None  # [s] the shortest delay of a late reply on this connection

    def ask(self, data: bytes, kind: str, timeout: float | None = None) -> Reply | None:
        """Send ``data`` and wait up to ``timeout`` (default the reply timeout) for the ``kind`` reply to it."""
        self._n += 1
        me, sent = self._n, time.monotonic()
        self.conn.send(data)
        self._asked.append((kind, me, sent))
        deadline = sent + (self.timeout if timeout is None else timeout)
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            data_in = self.conn.recv(left)
            if not data_in:
                continue
            now = time.monotonic()
            mine = None
            for r in self.parser.feed(data_in):
                paired = self._pair(r)
                if paired is None:
                    continue  # a reply to no command of ours
                n, at = paired
                if now - at > self.timeout:
                    self.stats["late_replies"] += 1
                    # the shortest delay is the robot's own: the later ones also waited behind earlier replies
                    self.late = now - at if self.late is None else min(self.late, now - at)
                if n == me:
                    mine = r
            if mine is not None:
                return mine

    def _pair(self, r: Reply) -> tuple[int, float] | None:
        """(number, sent at) of the command ``r`` answers: the oldest unanswered one of its letter (the
        commands before it, of other letters, will not be answered any more)."""
        while self._asked:
            kind, n, at = self._asked.popleft()
            if kind == r.kind:
                return n, at
        return None


class Gateway:
    def __init__(self, session: zenoh.Session, s: GatewaySettings) -> None:
        self.session = session
        self.s = s
        self.keys = Keys(s.swarm)
        self.stats = {k: 0 for k in COUNTERS}
        self.commands = Commands(DriveModel(s, 1.0 / s.odom_rate), s.robot)
        self.odometer = Odometer(s.axle)
        self.malformed = 0
        self._late_noted = -float("inf")
        self.board: Board | None = None
        self.link: Link | None = None

    def _units(self, wheels: tuple[float, float]) -> tuple[int, int]:
        return wheel_units(self.s, wheels)

    def counters(self) -> dict[str, int]:
        """Every counter: the gateway's, its link's, its drive model's (twists, deadman stops, limited commands, ...),
        the replies the parser refused, the twists refused (bad payloads and non-finite values), and the board's."""
        link = self.link.stats if self.link is not None else {"reconnects": 0, "links_lost": 0}
        out = {**self.stats, **link, **self.commands.counters(), "malformed_replies": self.malformed}
        return out | (self.board.counters() if self.board is not None else {})

    def run(self, stop: threading.Event) -> dict[str, int]:
        host, _, port = self.s.khepera.rpartition(":")
        self.link = Link(host, int(port), f"{self.s.robot}: khepera", stop,
                         lambda: log.info("%s: gateway status: %s", self.s.robot, self.counters()), self.s.status_every)  # fmt: skip
        with ExitStack() as stack:
            odom_pub = stack.enter_context(self.session.declare_publisher(self.keys.odom(self.s.robot), congestion_control=zenoh.CongestionControl.BLOCK))
            odom = Publication("odom", odom_pub.put)
            stack.enter_context(self.session.declare_subscriber(self.keys.cmd_vel(self.s.robot), self.commands.on_sample))  # the loop sends; the line is its alone
            stack.enter_context(self.session.liveliness().declare_token(self.keys.alive(self.s.robot, "gateway")))
            if self.s.rab is not None:
                obs_pub = stack.enter_context(self.session.declare_publisher(self.keys.obs(self.s.robot), congestion_control=zenoh.CongestionControl.BLOCK))
                self.board = Board(self.s.robot, self.s.rab, Publication("obs", obs_pub.put), self.s.status_every)
                # its own stop: the board thread ends when run does, whatever ends it (an exception included)
                board_stop = threading.Event()
                board = threading.Thread(target=self.board.run, args=(board_stop,), name=f"{self.s.robot}-rab", daemon=True)
                board.start()
                stack.callback(board.join)
                stack.callback(board_stop.set)  # LIFO: set before the join, both before obs_pub is undeclared
            self.link.run(lambda conn: self._connected(conn, odom, stop))
        counters = self.counters()
        log.info("%s: gateway final: %s", self.s.robot, counters)
        return counters

    def _connected(self, conn: Connection, odom: Publication, stop: threading.Event) -> None:
        link = KheperaLink(conn, self.s.reply_timeout, self.stats)
        try:
            self._drive(link, odom, stop)
        finally:
            self.malformed += sum(v for k, v in link.parser.stats.items() if k != "replies")
            zero = self._units(self.commands.stop())
            try:
                conn.send(set_speeds(*zero))  # whatever ended the loop, the wheels stop
            except OSError:
                pass

    def _send_speeds(self, link: KheperaLink, wheels: tuple[float, float]) -> bool:
        """``D`` with these wheel speeds; True when the robot answered it (counted either way)."""
        if link.ask(set_speeds(*self._units(wheels)), "d") is None:
            self.stats["missing_replies"] += 1
            self._note_late(link, "D")
            return False
        self.stats["speed_commands"] += 1
        return True

    def _note_late(self, link: KheperaLink, what: str) -> None:
        now = time.monotonic()
        if link.late is not None and now - self._late_noted >= LATE_NOTE_EVERY:
            self._late_noted = now
            log.warning(
                "%s: the robot at %s answers %s after %.2f s or more, later than the reply timeout of %.2f s: it cannot be driven so; "
                "raise reply_timeout (--reply-timeout, at most %g s) above %.2f s, or check its serial line (%d late replies so far)",
                self.s.robot, self.s.khepera, what, link.late, self.s.reply_timeout, MAX_REPLY_TIMEOUT, link.late, self.stats["late_replies"],
            )  # fmt: skip

    def _drive(self, link: KheperaLink, odom: Publication, stop: threading.Event) -> None:
        period = 1.0 / self.s.odom_rate
        # a robot keeps its last speeds while its line is down: stopped before anything else
        if link.ask(set_speeds(*self._units(self.commands.stop())), "d") is None:
            self.stats["missing_replies"] += 1
        # the first encoder read waits long enough to tell a slow robot from a dead one, and is answered in time or not at all
        first = link.ask(read_encoders(), "r", timeout=MAX_REPLY_TIMEOUT)
        if first is None or link.late is not None:
            self.stats["missing_replies"] += 1
            self._note_late(link, "the first encoder read")
            raise LinkClosed("no timely reply to the first encoder read")
        ticks = first.values
        t_read = time.monotonic()
        clock = CommandClock(period, self.s.min_period, t_read + period, last=time.monotonic())
        while not stop.is_set():
            due = self.commands.due(clock, stop)
            if due is None:
                continue
            action, now = due
            wheels = self.commands.command()
            clock.sent(time.monotonic())
            if action == "arrival":
                if self._send_speeds(link, wheels):
                    self.stats["arrival_commands"] += 1
                continue
            if clock.period_begins(now):
                self.stats["late_periods"] += 1
            self.stats["periods"] += 1
            self._send_speeds(link, wheels)
            reply = link.ask(read_encoders(), "r")
            if reply is None:
                self.stats["missing_replies"] += 1
                self._note_late(link, "R")
                link.conn.link.status_due()
                continue
            now = time.monotonic()
            values = reply.values
            dl = self.s.left_sign * encoder_delta(ticks[0], values[0]) * METRES_PER_TICK
            dr = self.s.right_sign * encoder_delta(ticks[1], values[1]) * METRES_PER_TICK
            ticks, dt, t_read = values, now - t_read, now
            u, omega = self.odometer.update(dl, dr, dt)
            x, y, th = self.odometer.pose
            odom.send(robot=self.s.robot, t=time.time(), u=u, omega=omega, x=x, y=y, theta=th)
            self.stats["odometry"] += 1
            link.conn.link.status_due()
