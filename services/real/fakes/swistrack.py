"""``swarm fake-swistrack --replay FILE``: a SwisTrack TCP server that streams a capture, for tests and dry runs.

Written from the protocol facts (``shared/reference/PROTOCOLS.md``): a TCP server that accepts
many clients and sends each of them every message. The capture's lines are sent as they are
(their own checksums and line endings), one tracking step (``$STEP_START`` .. ``$STEP_STOP``) every
``1 / rate`` seconds; lines outside a step go out with the next step; a last step the capture
cuts off is completed with its ``$STEP_STOP``. What clients send
(``$SUBSCRIBE,...``) is read and ignored. Without ``loop`` a client gets the capture once and the
connection then stays open and silent, as a server with nothing more to track would be.
"""

from __future__ import annotations

import logging
import socket
import threading
from dataclasses import dataclass
from pathlib import Path

from services.real.fakes.listener import Listener

log = logging.getLogger("swarm.fake-swistrack")
STEP_STOP = b"$STEP_STOP*55\r\n"


def capture_steps(path: Path) -> list[bytes]:
    """The capture as tracking steps: each item the bytes of the lines up to and including a ``$STEP_STOP``."""
    steps: list[bytes] = []
    pending = b""
    for line in path.read_bytes().splitlines(keepends=True):
        pending += line
        if line.startswith(b"$STEP_STOP"):
            steps.append(pending)
            pending = b""
    if pending.strip():
        # a capture cut off inside a step (the 2009 one ends after its last frame's particles): a server
        # sends $STEP_STOP even when a step fails, so the fake completes the step rather than leave it open
        if b"$STEP_START" in pending and not pending.rstrip().endswith(b"*55"):
            pending += STEP_STOP
        steps.append(pending)
    return steps


@dataclass
class FakeSwisTrackSettings:
    replay: Path
    host: str = "127.0.0.1"
    port: int = 3000
    rate: float = 30.0  # [Hz] tracking steps per second
    loop: bool = False


class FakeSwisTrack(Listener):
    """The server; ``with`` binds it (so ``port`` is known, 0 picks a free one), ``serve(stop)`` runs it."""

    def __init__(self, s: FakeSwisTrackSettings) -> None:
        self.s = s
        self.steps = capture_steps(s.replay)
        if not self.steps:
            raise ValueError(f"{s.replay}: no tracking step in the capture")
        self.clients = 0

    def __enter__(self) -> "FakeSwisTrack":
        self._listen(self.s.host, self.s.port)
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def serve(self, stop: threading.Event) -> None:
        threads = []
        while (client := self.accept(stop)) is not None:
            conn, addr = client
            self.clients += 1
            log.info("client %s:%d connected", *addr[:2])
            t = threading.Thread(target=self._stream, args=(conn, stop), daemon=True)
            t.start()
            threads.append(t)
        for t in threads:
            t.join(timeout=2.0)

    def _stream(self, conn: socket.socket, stop: threading.Event) -> None:
        period = 1.0 / self.s.rate
        with conn:
            conn.settimeout(period)
            try:
                while not stop.is_set():
                    for step in self.steps:
                        if stop.is_set():
                            return
                        conn.sendall(step)
                        self._drain(conn, period)
                    if not self.s.loop:
                        while not stop.is_set():
                            self._drain(conn, 0.2)
                        return
            except OSError:
                log.info("client went away")

    @staticmethod
    def _drain(conn: socket.socket, seconds: float) -> None:
        """Wait ``seconds``, reading (and ignoring) what the client sends; OSError when it has gone."""
        conn.settimeout(seconds)
        try:
            if conn.recv(4096) == b"":
                raise ConnectionResetError("client closed")
        except TimeoutError:
            pass
