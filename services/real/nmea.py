"""Sans-IO parser of the SwisTrack NMEA-style TCP stream: bytes in, tracking frames out.

The server sends ``$CMD,arg1,...,argN*HH\\r\\n`` lines; ``HH`` is the XOR of every byte between
``$`` and ``*`` as two hex digits. One tracking step is::

    $STEP_START
    $FRAMENUMBER,<n>
    $PARTICLE,...        (one per tracked blob, none if nothing is tracked)
    $STEP_STOP

:class:`NmeaParser` takes the bytes as they come off the socket (any split, any garbage) and returns
each :class:`Frame` when its ``$STEP_STOP`` arrives. No sockets, no threads, no clock: the tracker
service owns the connection and calls :meth:`NmeaParser.reset` when it is lost. Nothing a peer sends
can make :meth:`NmeaParser.feed` raise or buffer more than :data:`MAX_LINE` bytes; every line that
is dropped is counted in :attr:`NmeaParser.stats`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

LAYOUTS = ("2011", "2022")  # $PARTICLE field orders: SwisTrack 2008-2021, and since March 2022
MAX_LINE = 1024  # bytes between '$' and the line end; longer lines are dropped and counted
COUNTERS = ("lines", "frames", "bad_checksum", "malformed", "overlong", "unknown", "cut_frames", "noise_bytes")

# Server messages a tracker client has no use for: accepted without a count.
IGNORED = frozenset({"START", "STOP", "TRIGGER_START", "TRIGGER_STOP", "MARK"})
IGNORED_PREFIX = "STATS_"

# Field counts of $PARTICLE, the command included.
_PARTICLE_FIELDS = {"2011": 7, "2022": 9}
# Strict number syntax (what %d and %f print, plus exponents): int() and float() alone would also
# take " 5", "1_0", "nan", "infinity" or non-ASCII digits.
_INT = re.compile(r"[+-]?[0-9]+")
_FLOAT = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
# what a line of these ASCII protocols may hold, and a checksum's digits (the range-and-bearing board's parser too)
PRINTABLE = re.compile(rb"[\x20-\x7e]*")
HEX = frozenset(b"0123456789abcdefABCDEF")


@dataclass(frozen=True)
class Particle:
    """One tracked blob of a frame."""

    id: int  # -1: a blob not associated with a robot
    x_img: float  # [px] image frame (y down)
    y_img: float  # [px]
    theta_img: float  # [rad] orientation in the image frame
    x_world: float  # world units of the calibration (m or mm; 0 when uncalibrated)
    y_world: float
    area: float | None = None  # [px^2] 2022 layout only
    compactness: float | None = None  # 2022 layout only


@dataclass(frozen=True)
class Frame:
    """One tracking step, ``$STEP_START`` to ``$STEP_STOP``."""

    number: int | None  # from $FRAMENUMBER (None if the step had none)
    particles: tuple[Particle, ...]


def checksum(body: bytes) -> int:
    """XOR of the bytes between ``$`` and ``*``."""
    x = 0
    for b in body:
        x ^= b
    return x


def encode_line(cmd: str, *args: object) -> bytes:
    """``$CMD,arg1,...*HH\\r\\n`` with its checksum. Floats are written with ``repr`` (they parse back
    exactly), booleans as ``true``/``false`` (as in ``$RUN,true``), anything else with ``str``.
    ValueError for text that would break the framing (``$``, ``*``, control or non-ASCII bytes) or a
    command that is empty or holds a comma."""
    if not cmd or "," in cmd:
        raise ValueError(f"bad NMEA command {cmd!r}")
    parts = [cmd]
    for a in args:
        if isinstance(a, bool):
            parts.append("true" if a else "false")
        elif isinstance(a, float):
            parts.append(repr(float(a)))  # float(): a numpy float64 would repr as "np.float64(...)"
        else:
            parts.append(str(a))
    text = ",".join(parts)
    if not (text.isascii() and text.isprintable()) or "$" in text or "*" in text:
        raise ValueError(f"text not sendable in an NMEA line: {text!r}")
    body = text.encode("ascii")
    return b"$%s*%02X\r\n" % (body, checksum(body))


def subscribe_command() -> bytes:
    """The filter a tracker client sends after connecting: only the messages of a tracking step."""
    return encode_line("SUBSCRIBE", "STEP_START", "FRAMENUMBER", "PARTICLE", "STEP_STOP")


def strict_int(s: str) -> int | None:
    """The integer ``s`` spells in %d syntax, or None."""
    return int(s) if _INT.fullmatch(s) else None


def strict_float(s: str) -> float | None:
    """The finite number ``s`` spells in %d/%f/%e syntax, or None."""
    if not _FLOAT.fullmatch(s):
        return None
    v = float(s)
    return v if math.isfinite(v) else None  # "1e999" overflows to inf


class DollarLines:
    """The framing both line protocols here share (SwisTrack's NMEA stream, the range-and-bearing board's):
    ``$``-started lines ending in ``\\n`` or ``\\r\\n``, an optional ``*HH`` checksum verified when present,
    printable ASCII only, at most ``max_line`` bytes between ``$`` and the line end (bounded memory).

    Counts ``lines``, ``bad_checksum``, ``malformed`` (bad checksum syntax, control or non-ASCII bytes, a
    message cut by the next ``$``), ``overlong`` and ``noise_bytes`` (bytes outside any message) in ``stats``
    (which the subclass creates with its own counters); hands each good line's comma-separated fields to
    :meth:`_message`, which appends what it makes to ``_out``.
    """

    def __init__(self, stats: dict[str, int], max_line: int) -> None:
        self.stats = stats
        self.max_line = max_line
        self._buf: bytearray | None = None  # the message being read (after its '$'); None between messages
        self._skip = False  # discarding the rest of an overlong line
        self._out: list = []

    def _drop_partial(self) -> None:
        """A lost connection: a partial line is dropped, so nothing of the old one is glued to the new one."""
        self._buf = None
        self._skip = False

    def feed(self, data: bytes) -> list:
        """Parse the next bytes of the stream; what they completed, oldest first. Never raises."""
        data = bytes(data)
        i, n = 0, len(data)
        while i < n:
            if self._skip:
                j = data.find(b"\n", i)
                if j < 0:
                    break
                self._skip = False
                i = j + 1
            elif self._buf is None:
                j = data.find(b"$", i)
                if j < 0:
                    self.stats["noise_bytes"] += n - i
                    break
                self.stats["noise_bytes"] += j - i
                self._buf = bytearray()
                i = j + 1
            else:
                i = self._scan(data, i)
        out, self._out = self._out, []
        return out

    def _scan(self, data: bytes, i: int) -> int:
        """Extend the message being read from ``data[i:]``; the index to resume at."""
        buf = self._buf
        assert buf is not None
        # Look no further than one byte past the longest legal body (+1 for a '\r'), so a line that
        # never ends costs bounded memory and is detected as soon as it is too long.
        end = min(len(data), i + self.max_line + 2 - len(buf))
        nl = data.find(b"\n", i, end)
        dollar = data.find(b"$", i, nl if nl >= 0 else end)
        if dollar >= 0:  # a new message before this one ended: the sender restarted mid-line
            buf += data[i:dollar]
            self.stats["lines"] += 1
            self.stats["malformed"] += 1
            self._buf = bytearray()
            return dollar + 1
        if nl >= 0:
            buf += data[i:nl]
            self._buf = None
            self._line(bytes(buf))
            return nl + 1
        buf += data[i:end]
        if len(buf) > self.max_line + 1:
            self.stats["lines"] += 1
            self.stats["overlong"] += 1
            self._buf = None
            self._skip = True
        return end

    def _line(self, body: bytes) -> None:
        """One complete message: the bytes between '$' and '\\n'."""
        st = self.stats
        st["lines"] += 1
        if body.endswith(b"\r"):
            body = body[:-1]
        if len(body) > self.max_line:
            st["overlong"] += 1
            return
        star = body.rfind(b"*")
        if star >= 0:
            hh = body[star + 1 :]
            body = body[:star]
            if len(hh) != 2 or not HEX.issuperset(hh):
                st["malformed"] += 1
                return
            # Checked before the content: a line damaged in transit is a checksum failure, whatever it now holds.
            if int(hh, 16) != checksum(body):
                st["bad_checksum"] += 1
                return
        if not PRINTABLE.fullmatch(body):  # control or non-ASCII bytes: not from a SwisTrack server or the board
            st["malformed"] += 1
            return
        self._message(body.decode("ascii").split(","))

    def _message(self, fields: list[str]) -> None:
        raise NotImplementedError


class NmeaParser(DollarLines):
    """Incremental parser of one connection's stream.

    ``stats`` (all present from the start): ``lines`` (messages seen, whatever became of them),
    ``frames`` (emitted), ``bad_checksum``, ``malformed`` (wrong field count or syntax, bad bytes,
    cut by the next ``$``, a step message outside a frame), ``overlong`` (more than :data:`MAX_LINE`
    bytes), ``unknown`` (a command this parser does not know), ``cut_frames`` (a frame discarded by a
    new ``$STEP_START`` or by :meth:`reset`), ``noise_bytes`` (bytes outside any ``$`` message).
    Every line counted in ``lines`` is either used, silently ignored, or in exactly one of
    ``bad_checksum``, ``malformed``, ``overlong``, ``unknown``.
    """

    def __init__(self, layout: str = "2011") -> None:
        if layout not in LAYOUTS:
            raise ValueError(f"unknown $PARTICLE layout {layout!r}: expected one of {LAYOUTS}")
        super().__init__({k: 0 for k in COUNTERS}, MAX_LINE)
        self.layout = layout
        self._number: int | None = None
        self._particles: list[Particle] | None = None  # the open frame's; None outside a frame

    def reset(self) -> None:
        """The connection was lost: a frame in progress is discarded (counted in ``cut_frames``) and a
        partial line dropped, so nothing from the old connection is glued to the new one."""
        if self._particles is not None:
            self.stats["cut_frames"] += 1
        self._particles = None
        self._number = None
        self._drop_partial()

    def feed(self, data: bytes) -> list[Frame]:
        """Parse the next bytes of the stream; the frames completed by them, oldest first. Never raises."""
        return super().feed(data)

    def _message(self, fields: list[str]) -> None:
        st = self.stats
        cmd = fields[0]
        if cmd == "STEP_START":
            if self._particles is not None:  # the previous step's STEP_STOP was lost
                st["cut_frames"] += 1
            self._particles = []
            self._number = None
        elif cmd == "STEP_STOP":
            if self._particles is None:  # e.g. connected in the middle of a step
                st["malformed"] += 1
                return
            self._out.append(Frame(self._number, tuple(self._particles)))
            st["frames"] += 1
            self._particles = None
            self._number = None
        elif cmd == "FRAMENUMBER":
            number = strict_int(fields[1]) if len(fields) == 2 else None
            if number is None or self._particles is None:
                st["malformed"] += 1
                return
            self._number = number
        elif cmd == "PARTICLE":
            p = self._particle(fields) if self._particles is not None else None
            if p is None:
                st["malformed"] += 1
                return
            self._particles.append(p)  # type: ignore[union-attr]
        elif cmd in IGNORED or cmd.startswith(IGNORED_PREFIX):
            return
        elif not cmd:
            st["malformed"] += 1
        else:
            st["unknown"] += 1

    def _particle(self, fields: list[str]) -> Particle | None:
        if len(fields) != _PARTICLE_FIELDS[self.layout]:
            return None
        pid = strict_int(fields[1])
        vals = [strict_float(f) for f in fields[2:]]
        if pid is None or None in vals:
            return None
        if self.layout == "2011":
            x_img, y_img, theta, x_w, y_w = vals
            return Particle(pid, x_img, y_img, theta, x_w, y_w)  # type: ignore[arg-type]
        x_img, y_img, x_w, y_w, area, theta, compact = vals
        return Particle(pid, x_img, y_img, theta, x_w, y_w, area, compact)  # type: ignore[arg-type]
