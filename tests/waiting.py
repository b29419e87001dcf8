"""Waiting for a condition on the bus instead of sleeping: shared by the tests."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import pytest
import zenoh

POLL = 0.005  # [s] between two looks at a condition: short against the waits, long enough not to spin a core


def wait_for(cond: Callable[[], object], timeout: float, what: str | Callable[[], str]) -> float:
    """Poll ``cond()`` until it is true; the seconds waited. After ``timeout`` seconds the test fails
    with "``what`` not within ``timeout`` s" (``what`` may be a callable, read only then, to name the
    state reached: "3 of 10 messages")."""
    t0 = time.monotonic()
    while not cond():
        waited = time.monotonic() - t0
        if waited >= timeout:
            pytest.fail(f"{what() if callable(what) else what} not within {timeout:g} s (waited {waited:.2f} s)")
        time.sleep(POLL)
    return time.monotonic() - t0


def wait_until_matched(pub: zenoh.Publisher, timeout: float = 10.0) -> None:
    """Block until a subscriber matching ``pub`` is known to its session: from then on, what it publishes is routed there."""
    matched = threading.Event()
    listener = pub.declare_matching_listener(lambda status: status.matching and matched.set())
    try:
        assert matched.wait(timeout), f"no subscriber matched {pub.key_expr} within {timeout:g} s"
    finally:
        listener.undeclare()

