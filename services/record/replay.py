"""``swarm replay``: republish a recording's messages on their original keys, original timing scaled."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import msgspec
import zenoh

from schemas.codec import CODECS
from schemas.messages import MESSAGE_TYPES
from services.record.mcap_io import read_records


def _matches(topic: str, exprs: list[str]) -> bool:
    return not exprs or any(zenoh.KeyExpr(e).intersects(zenoh.KeyExpr(topic)) for e in exprs)


def replay(
    session: zenoh.Session, path: Path, stop: threading.Event, keys: list[str] | None = None, speed: float | None = 1.0, loop: bool = False
) -> tuple[int, int]:
    """Publish every bus message of ``path`` (not Foxglove's /tf) in log-time order; returns (published, skipped).

    A lockstep recording includes the clock, and its last tick says stop: replayed onto a live
    lockstep swarm, the ticks drive its agents and the last one ends them.

    ``speed``: 1 = recorded timing, 2 = twice as fast, None = as fast as possible.
    """
    exprs = list(keys or [])
    kinds = {f"swarm.{t.__name__}": (k, t) for k, t in MESSAGE_TYPES.items()}
    pubs: dict[str, zenoh.Publisher] = {}
    n = bad = 0
    while True:
        t0_log = None
        t0_wall = time.monotonic()
        for r in read_records(path):
            if stop.is_set():
                return n, bad
            if r.schema not in kinds or not _matches(r.topic, exprs):
                continue
            kind, typ = kinds[r.schema]
            try:
                msg = msgspec.convert(r.data, typ)
            except msgspec.ValidationError:
                bad += 1  # a record that is not a valid message today (a foreign or older file): skipped, counted
                continue
            if speed is not None:
                if t0_log is None:
                    t0_log = r.log_time
                delay = (r.log_time - t0_log) / 1e9 / speed - (time.monotonic() - t0_wall)
                if delay > 0 and stop.wait(delay):
                    return n, bad
            pub = pubs.get(r.topic)
            if pub is None:
                pub = pubs[r.topic] = session.declare_publisher(r.topic, congestion_control=zenoh.CongestionControl.BLOCK)
            pub.put(CODECS[kind].encode(msg))
            n += 1
        if not loop or stop.is_set():
            return n, bad
