"""The listening side every fake device has (a Khepera's serial-to-TCP bridge, a SwisTrack server)."""

from __future__ import annotations

import socket
import threading

ACCEPT_POLL = 0.2  # [s] a waiting accept looks at the stop event this often


class Listener:
    """A fake's listening socket on ``host:port`` (0: a free port): ``with`` binds it, so ``port`` is known before
    anything connects; :meth:`accept` waits for the next client until ``stop``."""

    def _listen(self, host: str, port: int) -> None:
        self.sock = socket.create_server((host, port))
        self.sock.settimeout(ACCEPT_POLL)
        self.port: int = self.sock.getsockname()[1]

    def close(self) -> None:
        self.sock.close()

    def accept(self, stop: threading.Event) -> tuple[socket.socket, tuple] | None:
        """The next client's connection and address, or None once ``stop`` is set or the socket is closed."""
        while not stop.is_set():
            try:
                return self.sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return None
        return None
