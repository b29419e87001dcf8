"""The ``$``-line framing two device protocols share: SwisTrack's NMEA-style stream and the EPFL
range-and-bearing board's lines. Sans-IO: bytes in, fields out, bounded memory, never raises.

A line is ``$CMD,arg1,...,argN`` with an optional ``*HH`` checksum (the XOR of every byte between ``$``
and ``*``, two hex digits), ending in ``\n`` or ``\r\n``; printable ASCII only. Numbers are strict
(``%d``/``%f``/``%e`` syntax, finite): ``int()`` and ``float()`` alone would also take ``" 5"``,
``"1_0"``, ``"nan"`` or non-ASCII digits.
"""

from __future__ import annotations

import math
import re

_INT = re.compile(r"[+-]?[0-9]+")
_FLOAT = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
# what a line of these ASCII protocols may hold, and a checksum's digits
PRINTABLE = re.compile(rb"[\x20-\x7e]*")
HEX = frozenset(b"0123456789abcdefABCDEF")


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
