"""A fake Khepera III on a TCP socket, for tests and dry runs: the robot's side of the serial protocol.

Written from the protocol facts (``shared/reference/PROTOCOLS.md``): one client at a time (a serial
line), commands ``D E R I N B`` answered as the firmware does, other letters ignored. The robot
moves as a differential drive with its wheel speeds (motor units / ``units_per_mms`` per mm/s),
integrated exactly over the wall-clock time between commands; its encoders count ticks of
``METRES_PER_TICK`` and wrap around as signed 32-bit counters.

What the robot itself received is its own record, for fault tests: ``received`` holds every command
line with the monotonic time it arrived, ``speed_log`` every ``D`` it applied. Faults a test injects:
``reply_delay`` [s] (a slow serial line: every reply that late), ``silent`` (letters it does not
answer, e.g. ``{"R"}``: encoder reads that fail), ``garbage`` (letters answered with garbage),
:meth:`FakeKhepera.drop` (the line cut; the wheels keep their speeds, as the firmware's do).
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from dataclasses import dataclass

from agents.core.kinematics import KHEPERA3_AXLE
from services.real.fakes.listener import Listener
from services.real.protocols.khepera import METRES_PER_TICK, UNITS_PER_MMS

log = logging.getLogger("swarm.fake-khepera")


def _wrap32(v: int) -> int:
    return ((v + (1 << 31)) % (1 << 32)) - (1 << 31)


@dataclass
class FakeKheperaSettings:
    host: str = "127.0.0.1"
    port: int = 0  # 0: a free port
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)  # [m, m, rad] true starting pose
    units_per_mms: float = UNITS_PER_MMS
    axle: float = KHEPERA3_AXLE
    encoder_start: int = 0  # ticks (a value near 2**31 exercises the wrap-around)


class FakeKhepera(Listener):
    """``with`` binds the socket (``port``), ``serve(stop)`` answers; ``pose()`` and ``speeds`` tell the truth."""

    def __init__(self, s: FakeKheperaSettings) -> None:
        self.s = s
        self._lock = threading.Lock()
        self.x, self.y, self.theta = s.pose
        self.speeds = (0, 0)  # motor units
        self._ticks = [float(s.encoder_start), float(s.encoder_start)]
        self._at = time.monotonic()
        self.commands = 0
        self.received: list[tuple[float, int, str]] = []  # (monotonic time, connection number from 1, command line) of every command
        self.speed_log: list[tuple[float, int, int]] = []  # (monotonic time, left, right) of every D applied
        self.reply_delay = 0.0  # [s]
        self.silent: set[str] = set()
        self.garbage: set[str] = set()
        self.connections = 0
        self._conn: socket.socket | None = None

    def __enter__(self) -> "FakeKhepera":
        self._listen(self.s.host, self.s.port)
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _advance(self) -> None:
        now = time.monotonic()
        dt, self._at = now - self._at, now
        vl, vr = (v / self.s.units_per_mms / 1000.0 for v in self.speeds)  # [m/s]
        u, w = 0.5 * (vl + vr), (vr - vl) / self.s.axle
        if abs(w) < 1e-12:
            self.x += u * dt * math.cos(self.theta)
            self.y += u * dt * math.sin(self.theta)
        else:  # an exact arc
            th2 = self.theta + w * dt
            self.x += u / w * (math.sin(th2) - math.sin(self.theta))
            self.y -= u / w * (math.cos(th2) - math.cos(self.theta))
            self.theta = th2
        self._ticks[0] += vl * dt / METRES_PER_TICK
        self._ticks[1] += vr * dt / METRES_PER_TICK

    def pose(self) -> tuple[float, float, float]:
        with self._lock:
            self._advance()
            return self.x, self.y, math.atan2(math.sin(self.theta), math.cos(self.theta))

    def answer(self, line: str) -> str | None:
        """The reply to one command line (no line end), or None for what the firmware ignores."""
        fields = line.strip().split(",")
        letter = fields[0]

        def ints() -> list[int]:
            return [int(f.lstrip("ld")) for f in fields[1:]]

        with self._lock:
            self._advance()
            self.commands += 1
            self.received.append((time.monotonic(), self.connections, line.strip()))
            if letter in self.silent:
                return None
            try:
                if letter == "D":
                    left, right = ints()
                    self.speeds = (left, right)
                    self.speed_log.append((time.monotonic(), left, right))
                    return "d"
                if letter == "E":
                    return f"e,{self.speeds[0]},{self.speeds[1]}"
                if letter == "R":
                    return f"r,{_wrap32(round(self._ticks[0]))},{_wrap32(round(self._ticks[1]))}"
                if letter == "I":
                    left, right = ints()
                    self._ticks = [float(left), float(right)]
                    return "i"
                if letter == "N":
                    return "n," + ",".join(["0"] * 11) + f",{int(time.monotonic() * 1000) % (1 << 31)}"
                if letter == "B":
                    return "b,2,7"
            except ValueError:
                return None
        return None

    def serve(self, stop: threading.Event) -> None:
        while (client := self.accept(stop)) is not None:
            conn, _ = client
            self.connections += 1
            self._conn = conn
            with conn:
                conn.settimeout(0.2)
                buf = b""
                while not stop.is_set():
                    try:
                        data = conn.recv(4096)
                    except TimeoutError:
                        continue
                    except OSError:
                        break
                    if not data:
                        break
                    buf += data
                    *lines, buf = buf.replace(b"\r", b"").split(b"\n")
                    for raw in lines:
                        text = raw.decode("ascii", "replace")
                        reply = self.answer(text)
                        if reply is not None and text[:1] in self.garbage:
                            reply = "\x00\xff" + reply[::-1] + ",,x"
                        if reply is not None:
                            if self.reply_delay > 0 and stop.wait(self.reply_delay):
                                break
                            try:
                                conn.sendall(reply.encode("latin-1") + b"\r\n")
                            except OSError:
                                break
            self._conn = None
            # the line dropped: like the firmware, the wheels keep the last speeds they were given

    def drop(self) -> None:
        """Cut the current connection (a serial-to-TCP bridge that lost its client); the robot keeps its speeds."""
        conn = self._conn
        if conn is not None:
            try:
                conn.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
