"""Sans-IO parser of the EPFL range-and-bearing board's line stream: bytes in, readings out.

From the protocol facts (``shared/reference/PROTOCOLS.md``): every 50 ms the board's toolbox program
prints one line per robot it saw in that cycle, ``$RELATIVEPOSITION,<id>,<range>,<bearing>``, with
``id`` the emitter's board id (0..31), ``range`` [m] and ``bearing`` [rad, the receiver's frame,
0 = straight ahead, counter-clockwise positive]. A line ends with ``\\n`` or ``\\r\\n``; an NMEA
checksum ``*HH`` (the XOR of the bytes between ``$`` and ``*``, :func:`services.real.protocols.lines.checksum`)
is verified when present. Numbers are strict: finite, ``range >= 0``; the bearing is wrapped to
(-pi, pi].

:class:`RabParser` takes the bytes as they come off the socket (any split, any garbage); no sockets,
no threads, no clock: the gateway owns the connection and calls :meth:`RabParser.reset` when it is
lost. Nothing a peer sends can make :meth:`RabParser.feed` raise or keep more than :data:`MAX_LINE` + 1
bytes between calls; every line that is dropped is counted in :attr:`RabParser.stats`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from agents.core.geometry import wrap_angle
from services.real.protocols.lines import DollarLines, strict_float, strict_int

COMMAND = "RELATIVEPOSITION"
MAX_LINE = 256  # bytes between '$' and the line end; longer lines are dropped and counted
MAX_ID = 31  # board ids are 0..31
COUNTERS = ("lines", "readings", "bad_checksum", "malformed", "overlong", "unknown", "noise_bytes")

@dataclass(frozen=True)
class BoardReading:
    """One ``$RELATIVEPOSITION`` line: the emitter's board ``id``, ``range`` [m] >= 0, ``bearing`` [rad] in (-pi, pi]."""

    id: int
    range: float
    bearing: float


class RabParser(DollarLines):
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
        super().__init__({k: 0 for k in COUNTERS}, MAX_LINE)

    def reset(self) -> None:
        """The connection was lost: a partial line is dropped, so nothing of the old connection is glued to the new one."""
        self._drop_partial()

    def feed(self, data: bytes) -> list[BoardReading]:
        """Parse the next bytes of the stream; the readings completed by them, oldest first. Never raises."""
        return super().feed(data)

    def _message(self, fields: list[str]) -> None:
        st = self.stats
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
