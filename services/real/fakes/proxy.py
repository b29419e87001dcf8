"""A TCP link that a test can cut and heal: between a gateway and its (fake) robot, as a flaky serial-to-TCP bridge.

Listens on ``host:port`` (0: a free one) and forwards every connection to ``upstream`` byte for byte, both
ways. :meth:`CuttableLink.cut` shuts the connection in progress down at once (both ends see it closed) and,
until :meth:`CuttableLink.heal`, closes every new connection as soon as it is accepted: the robot is out of
reach. What happened is counted (``connections``, ``refused``, ``cuts``) for the test's report.
"""

from __future__ import annotations

import socket
import threading

from services.real.fakes.listener import Listener


class CuttableLink(Listener):
    """``with`` binds the socket (``port``), ``serve(stop)`` forwards; ``cut()`` and ``heal()`` from any thread."""

    def __init__(self, upstream: tuple[str, int], host: str = "127.0.0.1", port: int = 0) -> None:
        self.upstream = upstream
        self.host, self._port = host, port
        self._lock = threading.Lock()
        self._open: list[socket.socket] = []  # both sockets of the connection in progress
        self.is_cut = False
        self.connections = 0  # forwarded
        self.refused = 0  # accepted while cut, and closed at once
        self.cuts = 0

    def __enter__(self) -> "CuttableLink":
        self._listen(self.host, self._port)
        return self

    def __exit__(self, *exc: object) -> None:
        self.cut()
        self.close()

    def cut(self) -> None:
        with self._lock:
            self.cuts += not self.is_cut
            self.is_cut = True
            for s in self._open:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
            self._open = []

    def heal(self) -> None:
        with self._lock:
            self.is_cut = False

    def serve(self, stop: threading.Event) -> None:
        while (client := self.accept(stop)) is not None:
            conn, _ = client
            with self._lock:
                cut = self.is_cut
            if cut:
                self.refused += 1
                conn.close()
                continue
            try:
                far = socket.create_connection(self.upstream, timeout=2.0)
            except OSError:
                conn.close()
                continue
            far.settimeout(None)
            with self._lock:
                self._open = [conn, far]
                self.connections += 1
            for a, b in ((conn, far), (far, conn)):
                threading.Thread(target=_pump, args=(a, b), name="link-pump", daemon=True).start()


def _pump(src: socket.socket, dst: socket.socket) -> None:
    """Bytes from ``src`` to ``dst`` until either end closes; then both are closed (the other pump ends too)."""
    try:
        while data := src.recv(4096):
            dst.sendall(data)
    except OSError:
        pass
    finally:
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()
