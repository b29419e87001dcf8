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

import atexit
import ctypes
import logging
import os
import queue
import re
import signal
import socket
import sys
import threading
import time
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


class RepeatFilter(logging.Filter):
    """Third-party log lines repeated in a flood (the Foxglove SDK logs one ERROR per unknown channel id of a
    subscribe: 9 800 lines from two messages) collapse: of the records of one logger, level and shape (the message
    with its numbers blanked), the first passes, the rest within ``every`` seconds are counted, and the next one to
    pass (or the process's exit) says how many were held back. Our own loggers (``swarm.*``) rate-limit themselves
    and are not touched: their lines differ by robot names a shape would blank."""

    SHAPE = re.compile(r"\d+")

    def __init__(self, prefixes: tuple[str, ...] = ("foxglove",), every: float = 5.0) -> None:
        super().__init__()
        self.prefixes, self.every = prefixes, every
        self._seen: dict[tuple[str, int, str], list[float | int]] = {}  # shape -> [passed at, held back since]
        self._lock = threading.Lock()
        atexit.register(self.flush)

    def filter(self, record: logging.LogRecord) -> bool:
        if not record.name.startswith(self.prefixes):
            return True
        key = (record.name, record.levelno, self.SHAPE.sub("#", record.getMessage()))
        now = time.monotonic()
        with self._lock:
            st = self._seen.get(key)
            if st is not None and now - st[0] < self.every:
                st[1] += 1
                return False
            held = int(st[1]) if st is not None else 0
            self._seen[key] = [now, 0]
        if held:
            record.msg, record.args = f"{record.getMessage()} (and {held} more like it held back in the last {self.every:g} s)", None
        return True

    def flush(self) -> None:
        """Say what is still held back (at exit: nothing is dropped without a count)."""
        with self._lock:
            pending = [(k, int(st[1])) for k, st in self._seen.items() if st[1]]
            for k, _ in pending:
                self._seen[k][1] = 0
        for (name, level, shape), n in pending:
            logging.getLogger(name).log(level, "%d more log lines like %r were held back", n, shape)


def setup_logging(level: str = "info") -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    repeats = RepeatFilter()
    for handler in logging.getLogger().handlers:
        if not any(isinstance(f, RepeatFilter) for f in handler.filters):
            handler.addFilter(repeats)


SIGNAL_POLL = 0.2  # [s] how often a wait that a signal must end looks again


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)  # Ctrl-C, kill, a dropped SSH session, Ctrl-\\
_STOPS: list[threading.Event] = []  # every stop_on_signals() event of this process
_SIGNALS: queue.SimpleQueue[int] = queue.SimpleQueue()  # what the signal handlers hand to the watcher thread
_watcher: threading.Thread | None = None


def _watch_signals() -> None:
    while True:
        _SIGNALS.get()
        for stop in list(_STOPS):
            stop.set()


def _hand_over(signum: int, frame: object) -> None:
    _SIGNALS.put(signum)  # SimpleQueue.put is safe in a signal handler; Event.set is not (see stop_on_signals)


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT, SIGTERM, SIGHUP (what a dropped SSH session sends) or SIGQUIT, or by the
    launcher's death (:func:`die_with_parent`); the loops end themselves cleanly when they see it (a
    gateway's last command is zero speeds whichever it was).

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
    global _watcher
    stop = threading.Event()
    _STOPS.append(stop)
    if _watcher is None:
        _watcher = threading.Thread(target=_watch_signals, name="signals", daemon=True)
        _watcher.start()
    for sig in STOP_SIGNALS:
        signal.signal(sig, _hand_over)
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


def free_port_run(n: int) -> int:
    """The first of ``n`` consecutive free TCP ports on 127.0.0.1 (a lab's Khepera endpoints are consecutive)."""
    for _ in range(50):
        base = free_tcp_port()
        socks = []
        try:
            for i in range(n):
                s = socket.socket()
                s.bind(("127.0.0.1", base + i))
                socks.append(s)
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no run of free ports")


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


PARENT_DEATH_SIGNAL = signal.SIGUSR2  # ours alone: not a SIGTERM that a user or an orchestrator may also send


def die_with_parent(fd: int | None) -> Callable[[], bool]:
    """Make this process stop when the launcher that started it dies; returns ``orphaned()``, true once it has.

    ``fd``: the read end of the launcher's :func:`lifeline` (None: not started by a launcher, e.g. a robot's
    start script or a shell; nothing is armed). Linux: ``PR_SET_PDEATHSIG`` has the kernel send this process
    :data:`PARENT_DEATH_SIGNAL` when the launcher's thread that started it ends (once per exiting thread of a
    multithreaded launcher: the handler takes the first and ignores the rest). Everywhere: a thread waits
    for end-of-file on the lifeline (which also covers a launcher that died before the ``prctl``) and sends
    this process that signal. Its handler sets every :func:`stop_on_signals` event (the command ends as on
    SIGTERM: cleanly, a gateway's wheels at zero), or ends a command that has not started yet, and
    ``orphaned()`` tells :func:`services.cli.main` to exit 1 (a launcher that vanished is a fault).
    """
    if fd is None:
        return lambda: False
    lost = threading.Event()

    def on_parent_death(signum: int, frame: object) -> None:
        signal.signal(PARENT_DEATH_SIGNAL, signal.SIG_IGN)  # the first is enough; a later one must not end the interpreter
        first = not lost.is_set()
        lost.set()
        if first:
            os.write(2, b"swarm: the launcher that started this process is gone: stopping\n")  # no logging in a handler
        if _STOPS:
            _SIGNALS.put(signum)
        else:  # the command has not started its loop: nothing to stop cleanly
            raise SystemExit(EXIT_INCOMPLETE)

    signal.signal(PARENT_DEATH_SIGNAL, on_parent_death)
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(PARENT_DEATH_SIGNAL), 0, 0, 0)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass

    def watch() -> None:
        try:
            while os.read(fd, 64):
                pass
        except OSError:
            pass
        os.kill(os.getpid(), PARENT_DEATH_SIGNAL)

    threading.Thread(target=watch, name="lifeline", daemon=True).start()
    return lost.is_set


def parent_fd_from_env() -> int | None:
    """The lifeline's read end given by a launcher in ``SWARM_PARENT_FD``, if any (and still open). The variable
    is taken out of this process's environment: a process this one starts did not get the descriptor."""
    text = os.environ.pop(PARENT_FD_ENV, None)
    if not text:
        return None
    try:
        fd = int(text)
        os.fstat(fd)
    except (ValueError, OSError):
        return None
    return fd
