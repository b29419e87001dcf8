"""Waiting for a condition on the bus instead of sleeping: shared by the tests."""

from __future__ import annotations

import queue
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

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


@contextmanager
def running(target: Callable[..., object], *args: object) -> Iterator[threading.Event]:
    """``target(*args, stop)`` in a thread for the ``with`` block; its stop event set and the thread joined (10 s at most) after."""
    stop = threading.Event()
    th = threading.Thread(target=target, args=(*args, stop), daemon=True)
    th.start()
    try:
        yield stop
    finally:
        stop.set()
        th.join(timeout=10)
        assert not th.is_alive(), f"{target} still running 10 s after its stop"


def wait_for_step(endpoint: str, swarm: str, step: int, timeout: float) -> int:
    """Watch the swarm's clock from a client session of the test until a tick of ``step`` or later; that tick's step
    (the session is closed before returning). Fails when no such tick comes within ``timeout`` s, or the run's stop
    tick comes first."""
    from schemas.codec import CODECS, Rejections
    from schemas.keys import Keys
    from services.config.zenoh_config import ZenohOptions, make_config

    ticks: queue.Queue[bytes] = queue.Queue()
    key = Keys(swarm).clock()
    rej = Rejections()
    deadline = time.monotonic() + timeout
    with zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,)))) as s, s.declare_subscriber(
        key, lambda sample: ticks.put(sample.payload.to_bytes())
    ):
        while True:
            try:
                tick = CODECS["clock"].decode(ticks.get(timeout=max(0.01, deadline - time.monotonic())), key, rej)
            except queue.Empty:
                pytest.fail(f"no tick of step {step} or later on {key} within {timeout:g} s")
            if tick is not None and tick.step >= step:
                assert not tick.stop, f"the run ended (stop tick at step {tick.step}) before step {step} was watched"
                return tick.step


def wait_port(port: int, proc: subprocess.Popen, timeout: float = 20.0) -> None:
    """Until something listens on 127.0.0.1:``port``; fails the test when ``proc`` (the server) exits first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"the process exited ({proc.returncode}) before listening:\n{proc.output()}")  # type: ignore[attr-defined]
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    pytest.fail(f"nothing listens on 127.0.0.1:{port} after {timeout:g} s")
