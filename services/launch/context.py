"""The run context every launcher shares (``swarm sim``, ``swarm lab``): one home for what a run of many processes is.

A :class:`RunContext` is entered once per run and owns, on one ``ExitStack`` left in reverse order on
every exit path: the output folder's lock, the run's private folder (the files its children read: a
scenario, each service's settings; never the output folder, which another run may be rewriting), the
embedded Zenoh router on a free loopback port (or, with ``connect``, none: the given routers), the
launcher's own session, the recorder and the live viewer when asked for, and every group of child
processes it starts (:class:`ChildProcesses`). A launcher only says what its process groups are and
what a run's result means.

**Every child dies with its launcher**, however the launcher ends (SIGKILL included), by one mechanism
for every kind of child: each is a fresh interpreter (``python -m services.cli ...``: a forked child of
a process with an open Zenoh session inherits a dead session) given the read end of the launcher's
lifeline pipe (``SWARM_PARENT_FD``); :func:`services.cli.main` arms it in every command
(:func:`services.config.runtime.die_with_parent`: ``PR_SET_PDEATHSIG`` on Linux, and end-of-file on the
lifeline everywhere), so the child stops as on SIGTERM (a gateway's wheels at zero) and exits 1.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from pathlib import Path
from typing import IO

import zenoh

from services.config.paths import OutputLock, writable_dir, writable_file
from services.config.runtime import PARENT_FD_ENV, free_tcp_port, lifeline, session
from services.config.zenoh_config import ZenohOptions

log = logging.getLogger("swarm.launch")


def cli(*args: str) -> list[str]:
    """A child's command line: this interpreter running one ``swarm`` command."""
    return [sys.executable, "-m", "services.cli", *args]


def check_run(out: Path, force: bool, connect: tuple[str, ...], listen: tuple[str, ...], record: Path | None) -> None:
    """What every launcher refuses before anything starts (PathError / ValueError, one line each)."""
    if connect and listen:
        raise ValueError("--listen sets where the embedded router listens; with --connect no router is started: give one or the other")
    if record is not None:
        writable_file(record, "recording")
    writable_dir(out)
    with OutputLock(out, force=force):  # refused now rather than once the run has begun (held again by the run)
        pass


class ChildProcesses:
    """One group of a run's child processes (``what``: "agent process", "service process", ...): a context manager
    that terminates every one of them on exit. ``commands``: process name (its robot, ``r0-r2`` for a host, a service's
    name) -> command line; ``output(name)`` -> the file object for its stdout and stderr (default: inherited)."""

    def __init__(self, commands: dict[str, list[str]], output: Callable[[str], IO] | None = None, what: str = "agent process") -> None:
        self.what = what
        self.commands = dict(commands)
        self._output = output
        # the lifeline: the children hold its read end; this process alone holds the write end (and keeps a read end
        # for the children it restarts: a read end here does not keep the lifeline open, the write end does)
        self._read_end, self._lifeline = lifeline()
        self._env = dict(os.environ)
        self._env.setdefault("PYTHONUNBUFFERED", "1")
        self._env[PARENT_FD_ENV] = str(self._read_end)
        self.procs: list[subprocess.Popen] = []
        self.names: dict[int, str] = {}
        self.all_exited = threading.Event()
        self._ending = threading.Event()  # set once the run is over: exits are expected from then on
        try:
            for name in self.commands:
                self._spawn(name)
        except BaseException:
            self.terminate(own_exit=0.0)
            self._close_lifeline()
            raise

    def _spawn(self, name: str) -> subprocess.Popen:
        out: IO | None = self._output(name) if self._output else None
        proc = subprocess.Popen(self.commands[name], env=self._env, stdin=subprocess.DEVNULL, stdout=out, stderr=out, pass_fds=(self._read_end,))
        self.procs.append(proc)
        self.names[proc.pid] = name
        return proc

    def restart(self, name: str) -> subprocess.Popen:
        """Start child ``name`` again with its command line (it has exited: its old process is forgotten)."""
        old = [p for p in self.procs if self.names[p.pid] == name]
        if any(p.poll() is None for p in old):
            raise RuntimeError(f"{self.what} {name} is still running")
        for p in old:
            self.procs.remove(p)
            del self.names[p.pid]
        return self._spawn(name)

    def _close_lifeline(self) -> None:
        for fd in (self._read_end, self._lifeline):
            if fd is not None:
                os.close(fd)
        self._read_end = self._lifeline = None  # type: ignore[assignment]

    def __enter__(self) -> "ChildProcesses":
        return self

    def __exit__(self, *exc: object) -> None:
        self.terminate()
        self._close_lifeline()

    def exited(self) -> list[tuple[str, int]]:
        """(name, status) of every child that has exited."""
        return [(self.names[p.pid], rc) for p in self.procs if (rc := p.poll()) is not None]

    def watch(self, stop: threading.Event) -> None:
        """Report, from a thread, a child that dies on its own (the run may carry on without it)."""
        threading.Thread(target=self._watch, args=(stop,), name=f"{self.what}-watch", daemon=True).start()

    def _watch(self, stop: threading.Event) -> None:
        reported: set[int] = set()
        while not stop.is_set() and not self._ending.is_set() and len(reported) < len(self.procs):
            for p in self.procs:
                rc = p.poll()
                if rc is not None and p.pid not in reported:
                    reported.add(p.pid)
                    log.warning("%s %d (%s) exited with status %d during the run", self.what, p.pid, self.names[p.pid], rc)
            stop.wait(0.2)
        if len(reported) == len(self.procs):
            self.all_exited.set()  # none can come back

    def terminate(self, grace: float = 5.0, own_exit: float = 3.0) -> None:
        """Give the children ``own_exit`` seconds to end on their own (agents leave on a lockstep run's stop tick),
        then SIGTERM, ``grace`` seconds, SIGKILL; every one is waited for."""
        self._ending.set()
        procs = self.procs
        # a SIGTERM must not land in an interpreter that is already shutting down (and has its default handlers back)
        deadline = time.monotonic() + own_exit
        while time.monotonic() < deadline and any(p.poll() is None for p in procs):
            time.sleep(0.05)
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace
        for p in procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


class RecorderThread:
    """The recorder on the launcher's session, in a thread (``--record`` of ``swarm sim`` and ``swarm lab``); stopped and joined on exit."""

    def __init__(self, sess: zenoh.Session, out: Path, swarm: str, manifest: dict[str, str]) -> None:
        from services.record.recorder import Recorder, RecorderSettings

        self.recorder = Recorder(sess, RecorderSettings(out=out, swarm=swarm, manifest=manifest))
        self.stop = threading.Event()
        self.sink = None
        self.thread = threading.Thread(target=self._run, name="recorder", daemon=True)

    def _run(self) -> None:
        self.sink = self.recorder.run(self.stop)

    def __enter__(self) -> "RecorderThread":
        self.thread.start()
        self.recorder.ready.wait(10)
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join()

    def finish(self) -> str:
        """Stop, and the recorder's report (files, messages per channel, sequence gaps, rejections)."""
        from services.record.recorder import format_report

        self.__exit__()
        if self.sink is None:
            return f"recording {self.recorder.s.out} failed: see the log"
        return format_report(self.recorder, self.sink)


class RunContext:
    """One run's context (see the module docstring); ``with`` enters it, every exit path leaves it.

    After entering: ``private`` (the run's private folder), ``endpoint`` (where children connect: the embedded
    router's first listener, or the first ``connect``), ``routers`` (every router a child may use), ``session``
    (the launcher's own, a peer of the router), ``groups`` (the child groups started, in order)."""

    def __init__(self, out: Path, force: bool = False, connect: tuple[str, ...] = (), listen: tuple[str, ...] = (), prefix: str = "swarm-run-") -> None:
        self.out, self.force, self.connect, self.listen, self.prefix = out, force, connect, listen, prefix
        self.groups: list[ChildProcesses] = []
        self.recorder: RecorderThread | None = None

    def __enter__(self) -> "RunContext":
        with ExitStack() as stack:
            stack.enter_context(OutputLock(self.out, force=self.force))
            self.private = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix=self.prefix)))
            if self.connect:
                self.endpoint, self.routers = self.connect[0], tuple(self.connect)
            else:
                listen = list(self.listen) or [f"tcp/127.0.0.1:{free_tcp_port()}"]
                self.endpoint, self.routers = listen[0], (listen[0],)
                stack.enter_context(session(ZenohOptions(mode="router", listen=tuple(listen))))
            self.session = stack.enter_context(session(ZenohOptions(mode="peer", connect=self.routers)))
            self._stack = stack.pop_all()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    def enter(self, cm):  # type: ignore[no-untyped-def]
        """Enter ``cm`` on the run's stack (left before everything entered earlier)."""
        return self._stack.enter_context(cm)

    def record(self, path: Path, swarm: str, manifest: dict[str, str]) -> RecorderThread:
        """Record every key of ``swarm`` into ``path`` from the launcher's session until :meth:`finish_recording`."""
        self.recorder = self.enter(RecorderThread(self.session, path, swarm, manifest))
        return self.recorder

    def finish_recording(self) -> tuple[str | None, bool]:
        """(the recorder's report or None when not recording, whether the recording failed)."""
        if self.recorder is None:
            return None, False
        return self.recorder.finish(), self.recorder.sink is None or self.recorder.recorder.error is not None

    def view(self, swarm: str, where: str) -> None:
        """The browser viewer (services/view) on the launcher's session, its URL printed; stopped with the run."""
        from services.view.server import open_viewer

        self.enter(open_viewer(self.session, swarm, where))

    def start(self, commands: dict[str, list[str]], output: Callable[[str], IO] | None = None, what: str = "agent process") -> ChildProcesses:
        """Start a group of child processes, terminated when the run is left (after the groups started later)."""
        group = self.enter(ChildProcesses(commands, output, what))
        self.groups.append(group)
        return group

    def file(self, name: str, text: str) -> Path:
        """A file of the run's private folder (a child's scenario or settings), readable by this user only."""
        path = self.private / name
        path.write_text(text)
        path.chmod(0o600)
        return path


def manifest(scenario, controller: str, clock: str, swarm: str) -> dict[str, str]:  # type: ignore[no-untyped-def]
    """A recording's run manifest: version, commit, scenario, seed, noise, controllers, clock, robots and keys."""
    from importlib.metadata import PackageNotFoundError, version

    from schemas.keys import Keys
    from services.config.scenario import encode_scenario

    try:
        ver = version("bayesian-rendezvous-swarm")
    except PackageNotFoundError:
        ver = "unknown"
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    keys = Keys(swarm)
    return {
        "project_version": ver,
        "git_commit": commit or "unavailable",
        "scenario_toml": encode_scenario(scenario),
        "seed": str(scenario.seed),
        "noise": repr(scenario.noise_model().covariance),
        "controllers": controller,
        "clock": clock,
        "robots": ",".join(scenario.robot_names()),
        "key_map": "; ".join(f"{k}={keys.robot('ROBOT', k) if k != 'clock' else keys.clock()}" for k in ("pose", "obs", "odom", "cmd_vel", "belief", "clock")),
    }
