"""Sans-IO parser of the EPFL range-and-bearing board's line stream: bytes in, readings out.

From the protocol facts (``shared/reference/PROTOCOLS.md``): every 50 ms the board's toolbox program
prints one line per robot it saw in that cycle, ``$RELATIVEPOSITION,<id>,<range>,<bearing>``, with
``id`` the emitter's board id (0..31), ``range`` [m] and ``bearing`` [rad, the receiver's frame,
0 = straight ahead, counter-clockwise positive]. A line ends with ``\\n`` or ``\\r\\n``; an NMEA
checksum ``*HH`` (the XOR of the bytes between ``$`` and ``*``, :func:`services.real.nmea.checksum`)
is verified when present. Numbers are strict: finite, ``range >= 0``; the bearing is wrapped to
(-pi, pi].

:class:`RabParser` takes the bytes as they come off the socket (any split, any garbage); no sockets,
no threads, no clock: the gateway owns the connection and calls :meth:`RabParser.reset` when it is
lost. Nothing a peer sends can make :meth:`RabParser.feed` raise or keep more than :data:`MAX_LINE` + 1
bytes between calls; every line that is dropped is counted in :attr:`RabParser.stats`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from agents.core.geometry import wrap_angle
from services.real.nmea import HEX, PRINTABLE, checksum, strict_float, strict_int

COMMAND = "RELATIVEPOSITION"
MAX_LINE = 256  # bytes between '$' and the line end; longer lines are dropped and counted
MAX_ID = 31  # board ids are 0..31
COUNTERS = ("lines", "readings", "bad_checksum", "malformed", "overlong", "unknown", "noise_bytes")

_END = re.compile(rb"[\n$]")  # what ends the message being read: its line end, or the next message's '$'


@dataclass(frozen=True)
class BoardReading:
    """One ``$RELATIVEPOSITION`` line: the emitter's board ``id``, ``range`` [m] >= 0, ``bearing`` [rad] in (-pi, pi]."""

    id: int
    range: float
    bearing: float


class RabParser:
    """Incremental parser of one board connection's stream.

    ``stats`` (all present from the start): ``lines`` (``$`` messages seen, whatever became of them),
    ``readings`` (emitted), ``bad_checksum``, ``malformed`` (wrong field count or syntax, an id out of
    0..:data:`MAX_ID`, a negative or non-finite number, control or non-ASCII bytes, a message cut by
    the next ``$``), ``overlong`` (more than :data:`MAX_LINE` bytes), ``unknown`` (a command other than
    ``RELATIVEPOSITION``), ``noise_bytes`` (bytes outside any ``$`` message, blank lines included).
    Every line counted in ``lines`` is a reading or in exactly one of ``bad_checksum``,
    ``malformed``, ``overlong``, ``unknown``.
    """

    def __init__(self) -> None:
        self.stats: dict[str, int] = {k: 0 for k in COUNTERS}
        self._buf: bytearray | None = None  # the message being read (after its '$'); None between messages
        self._skip = False  # discarding the rest of an over-long line
        self._out: list[BoardReading] = []

    def reset(self) -> None:
        """The connection was lost: a partial line is dropped, so nothing of the old connection is glued to the new one."""
        self._buf = None
        self._skip = False

    def feed(self, data: bytes) -> list[BoardReading]:
        """Parse the next bytes of the stream; the readings completed by them, oldest first. Never raises."""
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
        end = min(len(data), i + MAX_LINE + 2 - len(buf))
        m = _END.search(data, i, end)
        if m is None:
            buf += data[i:end]
            if len(buf) > MAX_LINE + 1:
                self.stats["lines"] += 1
                self.stats["overlong"] += 1
                self._buf = None
                self._skip = True
            return end
        k = m.start()
        buf += data[i:k]
        if data[k] == 0x24:  # '$': a new message before this one ended (the board restarted mid-line)
            self.stats["lines"] += 1
            self.stats["malformed"] += 1
            self._buf = bytearray()
        else:
            self._buf = None
            self._line(bytes(buf))
        return k + 1

    def _line(self, body: bytes) -> None:
        """One complete message: the bytes between '$' and '\\n'."""
        st = self.stats
        st["lines"] += 1
        if body.endswith(b"\r"):
            body = body[:-1]
        if len(body) > MAX_LINE:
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
        if not PRINTABLE.fullmatch(body):  # control or non-ASCII bytes: not from the toolbox program
            st["malformed"] += 1
            return
        fields = body.decode("ascii").split(",")
        if fields[0] != COMMAND:
            st["unknown" if fields[0] else "malformed"] += 1
            return
        reading = self._reading(fields[1:])
        if reading is None:
            st["malformed"] += 1
            return
        st["readings"] += 1
        self._out.append(reading)

    @staticmethod
    def _reading(args: list[str]) -> BoardReading | None:
        if len(args) != 3 or not (args[0].isascii() and args[0].isdigit()):  # an id is unsigned: no "+3"
            return None
        board_id, rng, bearing = strict_int(args[0]), strict_float(args[1]), strict_float(args[2])
        if board_id is None or not 0 <= board_id <= MAX_ID or rng is None or bearing is None or rng < 0:
            return None
        if not -math.pi < bearing <= math.pi:  # wrap only what needs it: wrap_angle's pi - (pi - b) rounds the last bit
            bearing = float(wrap_angle(bearing))
        return BoardReading(board_id, rng, bearing)
