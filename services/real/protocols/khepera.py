"""The Khepera III serial protocol (K-Team firmware), sans-IO: commands as bytes out, replies as events in.

From the protocol facts (``shared/reference/PROTOCOLS.md``): a command is an upper-case letter,
comma-separated parameters and ``\\n``; the reply starts with the same letter in lower case.
Parameters wider than 8 bits carry a prefix (``l`` 32-bit), e.g. ``D,l20000,l20000``. No socket
here: a gateway writes :func:`set_speeds` and feeds what it reads to :class:`ReplyParser`.

Units: speeds in motor units, ``units_per_mms`` per mm/s (144.01 before firmware 3.0, 218.72
reportedly from 3.0: a parameter); encoders in ticks, 2764 per wheel revolution of 128.8 mm;
encoder counters are signed 32-bit and wrap around (:func:`encoder_delta`).
"""

from __future__ import annotations

from dataclasses import dataclass

from agents.core.kinematics import KHEPERA3_AXLE, KHEPERA3_MAX_WHEEL_SPEED, wheel_speeds

UNITS_PER_MMS = 144.01  # motor units per mm/s, firmware < 3.0
UNITS_PER_MMS_FIRMWARE3 = 218.72
TICKS_PER_REV = 2764
WHEEL_CIRCUMFERENCE = 0.1288  # [m]
METRES_PER_TICK = WHEEL_CIRCUMFERENCE / TICKS_PER_REV  # about 46.6 micrometres
MAX_UNITS = 48_000  # the firmware's open-loop limit
MAX_REPLY = 256  # bytes; a longer line is not a reply of this protocol
REPLY_FIELDS = {"d": 0, "i": 0, "e": 2, "r": 2, "b": 2, "n": 12}  # values after the letter (n: 11 sensors + timestamp)
COUNTERS = ("replies", "malformed", "overlong", "unknown")


def command(letter: str, *values: int) -> bytes:
    """``LETTER,l<v1>,l<v2>\\n``: every integer parameter sent with the 32-bit prefix."""
    if len(letter) != 1 or not letter.isupper():
        raise ValueError(f"a command is one upper-case letter, not {letter!r}")
    return (",".join([letter, *(f"l{int(v)}" for v in values)]) + "\n").encode("ascii")


def set_speeds(left: int, right: int) -> bytes:
    """``D``: wheel speeds [motor units], clipped to the firmware's range."""
    clip = lambda v: max(-MAX_UNITS, min(MAX_UNITS, int(round(v))))  # noqa: E731
    return command("D", clip(left), clip(right))


def read_encoders() -> bytes:
    return command("R")


def read_speeds() -> bytes:
    return command("E")


def set_encoders(left: int = 0, right: int = 0) -> bytes:
    return command("I", left, right)


def firmware_version() -> bytes:
    return command("B")


def twist_to_wheels(
    u: float,
    omega: float,
    axle: float = KHEPERA3_AXLE,
    units_per_mms: float = UNITS_PER_MMS,
    max_speed: float = KHEPERA3_MAX_WHEEL_SPEED,
) -> tuple[int, int]:
    """(u [m/s], omega [rad/s]) -> (left, right) wheel speeds [motor units].

    When a wheel would exceed ``max_speed`` [m/s] both are scaled by the same factor, which keeps the
    path's curvature: the same limit the simulator applies (:class:`agents.core.kinematics.Saturation`).
    """
    left, right = wheel_speeds(u, omega, axle, max_speed)
    scale = 1000.0 * units_per_mms  # m/s -> mm/s -> motor units
    return int(round(left * scale)), int(round(right * scale))


def encoder_delta(previous: int, current: int) -> int:
    """Ticks moved between two readings of a signed 32-bit counter that may have wrapped around."""
    return ((current - previous + (1 << 31)) % (1 << 32)) - (1 << 31)


def wheels_to_twist(d_left: int, d_right: int, axle: float = KHEPERA3_AXLE) -> tuple[float, float]:
    """Encoder ticks moved by each wheel -> (distance travelled [m], heading change [rad])."""
    dl, dr = d_left * METRES_PER_TICK, d_right * METRES_PER_TICK
    return 0.5 * (dl + dr), (dr - dl) / axle


@dataclass(frozen=True)
class Reply:
    """A reply line: its lower-case letter and its integer values (``r``: left, right encoder ticks)."""

    kind: str
    values: tuple[int, ...]


class ReplyParser:
    """Bytes from the robot -> :class:`Reply` events; never raises. Counters in ``stats``."""

    def __init__(self) -> None:
        self.stats = {k: 0 for k in COUNTERS}
        self._buf = bytearray()
        self._skipping = False  # inside an over-long line: drop until its end

    def feed(self, data: bytes) -> list[Reply]:
        out: list[Reply] = []
        for byte in bytes(data):
            if byte == 0x0A:  # \n ends a reply
                if self._skipping:
                    self._skipping = False
                else:
                    reply = self._line(bytes(self._buf))
                    if reply is not None:
                        out.append(reply)
                self._buf.clear()
            elif not self._skipping:
                self._buf.append(byte)
                if len(self._buf) > MAX_REPLY:
                    self.stats["overlong"] += 1
                    self._buf.clear()
                    self._skipping = True
        return out

    def reset(self) -> None:
        """The connection was lost: a partial line is dropped."""
        self._buf.clear()
        self._skipping = False

    def _line(self, raw: bytes) -> Reply | None:
        text = raw.rstrip(b"\r")
        if not text:
            return None  # a blank line: nothing
        try:
            fields = text.decode("ascii").split(",")
        except UnicodeDecodeError:
            self.stats["malformed"] += 1
            return None
        kind = fields[0]
        if kind not in REPLY_FIELDS:
            self.stats["unknown"] += 1
            return None
        values = fields[1:]
        if len(values) != REPLY_FIELDS[kind]:
            self.stats["malformed"] += 1
            return None
        try:
            numbers = tuple(int(v.strip()) for v in values)
        except ValueError:
            self.stats["malformed"] += 1
            return None
        if any(not -(1 << 31) <= v < (1 << 31) for v in numbers):
            self.stats["malformed"] += 1
            return None
        self.stats["replies"] += 1
        return Reply(kind, numbers)

