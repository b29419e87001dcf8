"""The skeleton every service shares: logging, signals -> a stop event, a session that always closes."""

from __future__ import annotations

import logging
import signal
import socket
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import zenoh

from services.config.zenoh_config import ZenohOptions, open_session


def setup_logging(level: str = "info") -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), format="%(asctime)s %(name)s %(levelname)s %(message)s")


SIGNAL_POLL = 0.2  # [s] how often a wait that a signal must end looks again


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM (the handler only sets it: the loops end themselves cleanly).

    Wait on it with :func:`wait_until_stopped` or ``stop.wait(timeout)`` in a loop, never with an
    untimed ``stop.wait()``: Zenoh's threads do not block signals, so the kernel may deliver one to
    a Zenoh thread; CPython then runs the handler only once the main thread executes bytecode
    again, which an untimed wait on a lock never does.
    """
    stop = threading.Event()

    def handler(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


@contextmanager
def session(opts: ZenohOptions) -> Iterator[zenoh.Session]:
    """A session closed on every exit path: a Python process with an open session does not exit."""
    s = open_session(opts)
    try:
        yield s
    finally:
        try:
            s.close()
        except Exception as exc:  # zenoh raises on a close that times out (a machine under heavy load)
            logging.getLogger("swarm").warning("zenoh session close: %s", str(exc).split("  at ")[0])


def free_tcp_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def wait_until_stopped(stop: threading.Event, poll: float = SIGNAL_POLL) -> None:
    """Block until ``stop`` is set, waking every ``poll`` seconds so that a signal's handler gets to run."""
    while not stop.wait(poll):
        pass


def serve_router(opts: ZenohOptions, stop: threading.Event) -> int:
    """``swarm router``: a Zenoh router session until ``stop`` is set."""
    with session(opts) as sess:
        print(f"zenoh router {sess.zid()} listening on {', '.join(opts.listen) or 'the configured endpoints'}", flush=True)
        wait_until_stopped(stop)
    return 0
