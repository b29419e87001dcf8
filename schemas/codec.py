"""Encoding and validated decoding of bus payloads, with counted, rate-limited rejections.

One :class:`Codec` per message type holds a reusable msgpack encoder and decoder. A
:class:`Rejections` tally counts every payload dropped, by key and reason, and logs at most one
line per ``interval`` seconds per key (with the count since the last line), so a flood of
garbage never floods the log or kills the process.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Generic, TypeVar

import msgspec

from .keys import Keys
from .messages import MESSAGE_TYPES

T = TypeVar("T", bound=msgspec.Struct)
log = logging.getLogger("swarm.codec")


class Rejections:
    """Thread-safe tally of dropped payloads: ``counts[(key, reason)]``; ``total``."""

    def __init__(self, interval: float = 5.0, logger: logging.Logger = log) -> None:
        self.interval = interval
        self.counts: Counter[tuple[str, str]] = Counter()
        self._last_log: dict[str, float] = {}
        self._since: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._log = logger

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def by_reason(self) -> dict[str, int]:
        out: Counter[str] = Counter()
        with self._lock:
            for (_, reason), n in self.counts.items():
                out[reason] += n
        return dict(out)

    def add(self, key: str, reason: str, detail: str) -> None:
        now = time.monotonic()
        with self._lock:
            self.counts[(key, reason)] += 1
            self._since[key] += 1
            last = self._last_log.get(key)
            if last is not None and now - last < self.interval:
                return
            n = self._since.pop(key)
            self._last_log[key] = now
        self._log.warning("dropped %d bad payload(s) on %s: %s: %s", n, key, reason, detail)


class Codec(Generic[T]):
    """msgpack codec of one message type."""

    def __init__(self, typ: type[T]) -> None:
        self.type = typ
        self._enc = msgspec.msgpack.Encoder()
        self._dec = msgspec.msgpack.Decoder(typ)

    def encode(self, msg: T) -> bytes:
        return self._enc.encode(msg)

    def decode(self, payload: bytes, key: str, rejections: Rejections, robot: str | None = None) -> T | None:
        """The message, or None after counting the rejection: malformed msgpack, wrong types, NaN/inf,
        out-of-range values, or (``robot`` given) a robot id that does not match the key's."""
        try:
            msg = self._dec.decode(payload)
        except msgspec.ValidationError as exc:
            rejections.add(key, "invalid", str(exc))
            return None
        except msgspec.DecodeError as exc:
            rejections.add(key, "malformed", str(exc))
            return None
        if robot is not None and getattr(msg, "robot", robot) != robot:
            rejections.add(key, "robot-mismatch", f"message robot {getattr(msg, 'robot')!r} on the key of {robot!r}")
            return None
        return msg


CODECS: dict[str, Codec] = {kind: Codec(t) for kind, t in MESSAGE_TYPES.items()}


class Publication:
    """One publisher's messages of one kind on one key, numbered: every message it sends gets the next
    ``seq`` (0, 1, 2, ...: the wire contract's per-publisher sequence, so receivers count gaps).

    put: what sends the encoded bytes (a Zenoh publisher's ``put``; a list's ``append`` in a test).
    """

    def __init__(self, kind: str, put: Callable[[bytes], object]) -> None:
        self.kind = kind
        self.type = MESSAGE_TYPES[kind]
        self.codec = CODECS[kind]
        self.put = put
        self.seq = 0

    def next(self, **fields: object) -> msgspec.Struct:
        """The next message: ``fields`` and the next ``seq`` (checked as a decoder would: ValueError for a bad field),
        numbered now, to be sent by :meth:`publish` (a publisher that builds a batch first, then sends it)."""
        msg = self.type(seq=self.seq, **fields)
        self.seq += 1
        return msg

    def publish(self, msg: msgspec.Struct) -> None:
        self.put(self.codec.encode(msg))

    def send(self, **fields: object) -> msgspec.Struct:
        """Build the next message (see :meth:`next`), send it, return it."""
        msg = self.next(**fields)
        self.publish(msg)
        return msg


def decode_data(keys: Keys, key: str, payload: bytes, rejections: Rejections) -> tuple[str, msgspec.Struct] | None:
    """A swarm data sample as (kind, validated message), for a subscriber of a whole swarm (recorder, Foxglove
    bridge). None for a liveliness token (not data), and None after counting it in ``rejections`` for a key outside
    the swarm's (``unknown-key``) or a payload its kind's codec refuses (see :meth:`Codec.decode`)."""
    try:
        robot, kind = keys.parse(key)
    except ValueError:
        rejections.add(key, "unknown-key", "not a swarm data key")
        return None
    if kind not in CODECS:
        return None  # liveliness tokens
    msg = CODECS[kind].decode(payload, key, rejections, robot=robot)
    return None if msg is None else (kind, msg)


def encode(msg: msgspec.Struct) -> bytes:
    return CODECS[_kind_of(type(msg))].encode(msg)


def _kind_of(typ: type) -> str:
    for kind, t in MESSAGE_TYPES.items():
        if t is typ:
            return kind
    raise TypeError(f"{typ.__name__} is not a bus message")


def json_schemas() -> dict[str, dict]:
    """A self-contained JSON Schema (top-level ``"type": "object"``) for every message, by key kind."""
    out: dict[str, dict] = {}
    for kind, typ in MESSAGE_TYPES.items():
        (ref,), components = msgspec.json.schema_components([typ], ref_template="#/$defs/{name}")
        name = ref["$ref"].rsplit("/", 1)[-1]
        schema = dict(components.pop(name))
        schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
        schema["title"] = name
        if components:
            schema["$defs"] = components
        out[kind] = schema
    return out
