"""Waiting for a condition on the bus instead of sleeping: shared by the tests."""

from __future__ import annotations

import threading

import zenoh


def wait_until_matched(pub: zenoh.Publisher, timeout: float = 10.0) -> None:
    """Block until a subscriber matching ``pub`` is known to its session: from then on, what it publishes is routed there."""
    matched = threading.Event()
    listener = pub.declare_matching_listener(lambda status: status.matching and matched.set())
    try:
        assert matched.wait(timeout), f"no subscriber matched {pub.key_expr} within {timeout:g} s"
    finally:
        listener.undeclare()


def wait_for(cond, timeout: float, what: str) -> float:  # type: ignore[no-untyped-def]
    """Poll ``cond()`` every 5 ms until it is true; the seconds it took. Fails naming ``what`` after ``timeout`` seconds."""
    import time

    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout, f"{what} not within {timeout:g} s"
        time.sleep(0.005)
    return time.monotonic() - t0
