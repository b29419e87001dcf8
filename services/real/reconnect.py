"""A TCP client's connections to a device that may go away: the tracker's SwisTrack server, a gateway's robot.

One loop for both: connect; on failure wait and try again, the delay doubling from 0.2 s to 5 s;
each connection is handed to the caller, closed when the caller is done with it; a later
connection counts as a reconnect. Ends when ``stop`` is set.
"""

from __future__ import annotations

import logging
import socket
import threading
from collections.abc import Iterator

log = logging.getLogger("swarm.reconnect")
BACKOFF_START, BACKOFF_MAX = 0.2, 5.0  # [s]
CONNECT_TIMEOUT = 2.0  # [s]


def connections(host: str, port: int, what: str, stop: threading.Event, stats: dict[str, int]) -> Iterator[socket.socket]:
    """Connected sockets to ``host:port``, one after the other until ``stop``; ``stats["reconnects"]`` counts all but the first."""
    backoff = BACKOFF_START
    first = True
    while not stop.is_set():
        try:
            conn = socket.create_connection((host, port), timeout=CONNECT_TIMEOUT)
        except OSError as exc:
            log.warning("%s %s:%d: %s; retrying in %.1f s", what, host, port, exc.strerror or exc, backoff)
            if stop.wait(backoff):
                return
            backoff = min(2 * backoff, BACKOFF_MAX)
            continue
        if not first:
            stats["reconnects"] = stats.get("reconnects", 0) + 1
        first = False
        backoff = BACKOFF_START
        log.info("connected to %s %s:%d", what, host, port)
        with conn:
            yield conn
        if stop.wait(backoff):
            return
        backoff = min(2 * backoff, BACKOFF_MAX)
