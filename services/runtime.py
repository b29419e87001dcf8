"""The skeleton every service shares: logging, signals -> a stop event, a session that always closes."""

from __future__ import annotations

import logging
import signal
import socket
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import zenoh

from .zenoh_config import ZenohOptions, open_session


def setup_logging(level: str = "info") -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), format="%(asctime)s %(name)s %(levelname)s %(message)s")


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM (the handler only sets it: the loops end themselves cleanly)."""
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
