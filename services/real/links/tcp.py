"""A device's TCP link: the SwisTrack server, a Khepera III's serial line, a range-and-bearing board.

One home for what every device service does with its socket: connect; on failure wait and try again,
the delay doubling from 0.2 s to 5 s; hand each connection to the service, closed when the service is
done with it (a later connection counts as a reconnect, a lost one as ``links_lost``); receive with a
timeout so the stop event is seen promptly; say that the peer closed; and a status timer, so a
service reports its counters every ``status_every`` seconds whatever its loop is doing. The bytes are
the protocol's business (:mod:`services.real.protocols`), the messages the mapper's.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable

log = logging.getLogger("swarm.link")
BACKOFF_START, BACKOFF_MAX = 0.2, 5.0  # [s]
CONNECT_TIMEOUT = 2.0  # [s]
RECV_TIMEOUT = 0.2  # [s] a blocking read looks at the stop event this often
COUNTERS = ("reconnects", "links_lost")


class LinkClosed(ConnectionError):
    """The device closed the connection."""


class Link:
    """Connections to ``host:port`` (``what`` names the device in log lines) until ``stop``.

    status(): called from :meth:`status_due` every ``status_every`` seconds (the service's status line).
    stats: ``reconnects`` (connections after the first), ``links_lost`` (connections that ended in an error).
    """

    def __init__(
        self, host: str, port: int, what: str, stop: threading.Event, status: Callable[[], None] | None = None, status_every: float = 10.0
    ) -> None:
        self.host, self.port, self.what = host, port, what
        self.stop = stop
        self.stats = {k: 0 for k in COUNTERS}
        self._status = status
        self._every = status_every
        self._next_status = time.monotonic() + status_every

    @property
    def endpoint(self) -> str:
        return f"{self.host}:{self.port}"

    def status_due(self) -> None:
        """Call the status callback if its time has come (every loop of a service calls this)."""
        now = time.monotonic()
        if self._status is not None and now >= self._next_status:
            self._next_status = now + self._every
            self._status()

    def run(self, use: Callable[["Connection"], None], lost: Callable[[], None] | None = None) -> None:
        """Until ``stop``: connect (with backoff), ``use(connection)``, close it; then the next one. An
        ``OSError`` out of ``use`` (a reset, :class:`LinkClosed`, a timeout) is logged and counted in
        ``links_lost``; ``lost()`` runs after every connection, however it ended (a parser drops its
        partial line there). Anything else is a bug and propagates."""
        backoff = BACKOFF_START
        first = True
        while not self.stop.is_set():
            try:
                sock = socket.create_connection((self.host, self.port), timeout=CONNECT_TIMEOUT)
            except OSError as exc:
                log.warning("%s %s: %s; retrying in %.1f s", self.what, self.endpoint, exc.strerror or exc, backoff)
                if self.stop.wait(backoff):
                    return
                backoff = min(2 * backoff, BACKOFF_MAX)
                continue
            if not first:
                self.stats["reconnects"] += 1
            first = False
            backoff = BACKOFF_START
            log.info("connected to %s %s", self.what, self.endpoint)
            with sock:
                try:
                    use(Connection(sock, self))
                except OSError as exc:
                    self.stats["links_lost"] += 1
                    log.warning("%s %s: link lost: %s", self.what, self.endpoint, exc.strerror or exc)
                finally:
                    if lost is not None:
                        lost()
            if self.stop.wait(backoff):
                return
            backoff = min(2 * backoff, BACKOFF_MAX)


class Connection:
    """One connected socket of a :class:`Link`."""

    def __init__(self, sock: socket.socket, link: Link) -> None:
        self.sock = sock
        self.link = link

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def recv(self, timeout: float) -> bytes | None:
        """The next bytes, or None when nothing came within ``timeout`` [s]; LinkClosed when the device closed."""
        self.sock.settimeout(max(timeout, 1e-3))
        try:
            data = self.sock.recv(65536)
        except TimeoutError:
            return None
        if not data:
            raise LinkClosed(f"{self.link.what} closed the connection")
        return data

    def stream(self, on_data: Callable[[bytes, float], None], recv_timeout: float = RECV_TIMEOUT) -> None:
        """Read until ``stop`` (returns) or the device closes (LinkClosed): ``on_data(bytes, t)`` with
        ``t`` the wall time [s, Unix] the bytes arrived; the status timer runs between reads."""
        while not self.link.stop.is_set():
            data = self.recv(recv_timeout)
            if data:
                on_data(data, time.time())
            self.link.status_due()
