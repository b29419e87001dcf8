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

from dataclasses import dataclass

from services.real.protocols.lines import DollarLines, checksum, encode_line, strict_float, strict_int

__all__ = ["LAYOUTS", "Frame", "NmeaParser", "Particle", "checksum", "encode_line", "subscribe_command"]

LAYOUTS = ("2011", "2022")  # $PARTICLE field orders: SwisTrack 2008-2021, and since March 2022
MAX_LINE = 1024  # bytes between '$' and the line end; longer lines are dropped and counted
COUNTERS = ("lines", "frames", "bad_checksum", "malformed", "overlong", "unknown", "cut_frames", "noise_bytes")

# Server messages a tracker client has no use for: accepted without a count.
IGNORED = frozenset({"START", "STOP", "TRIGGER_START", "TRIGGER_STOP", "MARK"})
IGNORED_PREFIX = "STATS_"

# Field counts of $PARTICLE, the command included.
_PARTICLE_FIELDS = {"2011": 7, "2022": 9}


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


def subscribe_command() -> bytes:
    """The filter a tracker client sends after connecting: only the messages of a tracking step."""
    return encode_line("SUBSCRIBE", "STEP_START", "FRAMENUMBER", "PARTICLE", "STEP_STOP")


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
            if number is None or number < 0 or self._particles is None:  # frames are counted from 0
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
