"""``swarm replay``: republish a recording's messages on their original keys, original timing scaled."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import msgspec
import zenoh

from schemas.codec import CODECS
from agents.presence import alive_tokens
from schemas.keys import Keys
from schemas.messages import MESSAGE_TYPES
from services.record.mcap_io import read_records, topics


MIN_SPEED, MAX_SPEED = 1e-3, 1e6  # --speed: a thousandth of real time to a million times it

# Who publishes each key kind in a live swarm (their liveliness tokens, relative to swarm/<swarm>/; {robot}: the
# key's robot): a replay of that kind onto a swarm where one of them is alive doubles its messages.
LIVE_PUBLISHERS = {
    "clock": ("world/alive/simulator",),
    "pose": ("world/alive/simulator", "world/alive/tracker"),
    "obs": ("world/alive/simulator", "world/alive/sense", "{robot}/alive/gateway"),
    "odom": ("world/alive/simulator", "{robot}/alive/gateway"),
    "cmd_vel": ("{robot}/alive/agent",),
    "belief": ("{robot}/alive/agent",),
}


class LivePublishers(RuntimeError):
    """The keys a replay would publish have live publishers of their own."""


def _matches(topic: str, exprs: list[str]) -> bool:
    return not exprs or any(zenoh.KeyExpr(e).intersects(zenoh.KeyExpr(topic)) for e in exprs)


def live_publishers(session: zenoh.Session, path: Path, keys: list[str] | None = None) -> list[str]:
    """The liveliness tokens alive now of the processes that publish what ``path`` would replay (``keys``: the
    replay's key expressions): a live simulator, tracker, sense, gateway or agent of the recorded swarm and robots."""
    exprs = list(keys or [])
    wanted: set[str] = set()
    for topic in (t for t in topics(path) if t.startswith("swarm/") and _matches(t, exprs)):
        parts = topic.split("/")
        if len(parts) < 3:
            continue
        try:
            robot, kind = Keys(parts[1]).parse(topic)
        except ValueError:
            continue
        for token in LIVE_PUBLISHERS.get(kind, ()):
            wanted.add(f"swarm/{parts[1]}/" + token.format(robot=robot))
    return sorted(alive_tokens(session, sorted(wanted))) if wanted else []


def replay(
    session: zenoh.Session, path: Path, stop: threading.Event, keys: list[str] | None = None, speed: float | None = 1.0, loop: bool = False
) -> tuple[int, int]:
    """Publish every bus message of ``path`` (not Foxglove's /tf) in log-time order; returns (published, skipped).

    A lockstep recording includes the clock, and its last tick says stop: replayed onto a live
    lockstep swarm, the ticks drive its agents and the last one ends them.

    ``speed``: 1 = recorded timing, 2 = twice as fast, None = as fast as possible.
    """
    if speed is not None and not MIN_SPEED <= speed <= MAX_SPEED:
        raise ValueError(f"speed {speed:g} is not from {MIN_SPEED:g} to {MAX_SPEED:g}")
    exprs = list(keys or [])
    kinds = {f"swarm.{t.__name__}": (k, t) for k, t in MESSAGE_TYPES.items()}
    pubs: dict[str, zenoh.Publisher] = {}
    n = bad = 0
    while True:
        t0_log = None
        t0_wall = time.monotonic()
        before = n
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
        if not loop or stop.is_set() or n == before:
            return n, bad  # a loop over a pass that published nothing would spin for ever
