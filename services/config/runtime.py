"""The skeleton every service shares: logging, signals -> a stop event, a session that always closes,
exit statuses, and the tie between a launcher and the processes it starts.

Exit statuses of every command (the README's table):

- ``0``: the command did its whole job (a run complete; a service stopped by SIGINT/SIGTERM);
- ``1``: it ended, but the job is not whole (a run that lost an agent, missed twists or had no agent
  left; an agent whose simulator or launcher went away);
- ``2``: it refused to start (bad flags, scenario, file or endpoint; a robot or swarm already taken);
- ``130``: a bounded job (``sim``, ``simulator``, ``replay``, ``experiment``) interrupted by SIGINT/SIGTERM.
"""

from __future__ import annotations

import ctypes
import logging
import os
import queue
import signal
import socket
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import zenoh

from services.config.zenoh_config import ZenohOptions, open_session

EXIT_OK = 0
EXIT_INCOMPLETE = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
PARENT_FD_ENV = "SWARM_PARENT_FD"  # a launcher's children find the read end of its lifeline here

log = logging.getLogger("swarm")


def setup_logging(level: str = "info") -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), format="%(asctime)s %(name)s %(levelname)s %(message)s")


SIGNAL_POLL = 0.2  # [s] how often a wait that a signal must end looks again


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM; the loops end themselves cleanly when they see it.

    The handler does not set the event itself: Python runs a signal handler in the main thread
    between two bytecodes, possibly *inside* ``Event.wait``, which holds the event's lock there, so
    ``Event.set`` from the handler can deadlock the process (it did: a router hung on SIGINT). The
    handler only puts the signal on a ``SimpleQueue`` (whose ``put`` is safe in a signal handler) and
    a watcher thread sets the event.

    Wait on it with :func:`wait_until_stopped` or ``stop.wait(timeout)`` in a loop, never with an
    untimed ``stop.wait()``: Zenoh's threads do not block signals, so the kernel may deliver one to
    a Zenoh thread; CPython then runs the handler only once the main thread executes bytecode
    again, which an untimed wait on a lock never does.
    """
    stop = threading.Event()
    signals: queue.SimpleQueue[int] = queue.SimpleQueue()

    def handler(signum: int, frame: object) -> None:
        signals.put(signum)

    def watch() -> None:
        signals.get()
        stop.set()

    threading.Thread(target=watch, name="signals", daemon=True).start()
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


def lifeline() -> tuple[int, int]:
    """A pipe a launcher keeps the write end of; each child it starts gets the read end (inheritable).

    When the launcher dies, however it dies (SIGKILL included), the kernel closes the write end and
    every child reads end-of-file: the portable way for a child to notice its launcher is gone.
    """
    r, w = os.pipe()
    os.set_inheritable(r, True)
    return r, w


def die_with_parent(stop: threading.Event, fd: int | None = None) -> Callable[[], bool]:
    """Make this process stop when the process that started it dies; returns ``orphaned()``, true once it has.

    Linux: ``PR_SET_PDEATHSIG`` sends SIGTERM, which sets ``stop`` through :func:`stop_on_signals`'s
    handler. Everywhere: with ``fd`` (the read end of the launcher's :func:`lifeline`), a thread waits
    for end-of-file on it and sets ``stop``. Either way the process ends as on SIGTERM: cleanly, and
    ``orphaned()`` tells the command to exit 1 (a launcher that vanished is a fault, not a request).
    Without ``fd`` the process was not started by a launcher: nothing is armed.
    """
    parent = os.getppid()
    lost = threading.Event()

    def orphaned() -> bool:
        return lost.is_set() or (fd is not None and os.getppid() != parent)

    if fd is None:
        # not started by a launcher (a robot's start script, a shell): it lives on its own
        return orphaned

    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
        if os.getppid() != parent:  # the launcher died before the call: no signal will come
            stop.set()
    if fd is not None:

        def watch() -> None:
            try:
                while os.read(fd, 64):
                    pass
            except OSError:
                pass
            log.error("the launcher that started this process is gone: stopping")
            lost.set()
            stop.set()

        threading.Thread(target=watch, name="lifeline", daemon=True).start()
    return orphaned


def parent_fd_from_env() -> int | None:
    """The lifeline's read end given by a launcher in ``SWARM_PARENT_FD``, if any (and still open)."""
    text = os.environ.get(PARENT_FD_ENV)
    if not text:
        return None
    try:
        fd = int(text)
        os.fstat(fd)
    except (ValueError, OSError):
        return None
    return fd
