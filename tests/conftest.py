from __future__ import annotations

import signal
import subprocess
import threading
import time
from collections.abc import Iterator, Sequence

import numpy as np
import pytest

TERM_GRACE = 5.0  # [s] teardown: how long the processes still running get after SIGTERM, before SIGKILL


DOCKER_FIXTURES = {"image", "zenohd_image"}  # below: they build the images, so a test using one needs the engine


@pytest.hookimpl(tryfirst=True)  # before -m deselects by marker
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """A test that uses the image fixtures is marked ``docker`` wherever it lives, so that `make test-fast`
    (``-m "not docker ..."``) never starts a build of several minutes because a marker was forgotten."""
    for item in items:
        if DOCKER_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.docker)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


class Proc(subprocess.Popen):
    """A ``subprocess.Popen`` (stdin from /dev/null, text output) whose piped stdout and stderr are read
    line by line by threads: the pipes never fill, and a test can wait for a line with a deadline."""

    def __init__(self, args: Sequence[str], **kw: object) -> None:
        kw.setdefault("stdin", subprocess.DEVNULL)
        kw.setdefault("stdout", subprocess.PIPE)
        kw.setdefault("stderr", subprocess.PIPE)
        kw.setdefault("text", True)
        super().__init__(args, **kw)  # type: ignore[arg-type]
        self.lines: dict[str, list[str]] = {"stdout": [], "stderr": []}
        self._eof = {"stdout": True, "stderr": True}
        self._cursor = {"stdout": 0, "stderr": 0}
        self._cond = threading.Condition()
        self._readers: list[threading.Thread] = []
        for name in ("stdout", "stderr"):
            stream = getattr(self, name)
            if stream is not None and kw["text"]:
                self._eof[name] = False
                th = threading.Thread(target=self._pump, args=(name, stream), daemon=True)
                th.start()
                self._readers.append(th)

    def _pump(self, name: str, stream) -> None:  # type: ignore[no-untyped-def]
        try:
            for line in stream:
                with self._cond:
                    self.lines[name].append(line)
                    self._cond.notify_all()
        finally:
            with self._cond:
                self._eof[name] = True
                self._cond.notify_all()

    def output(self) -> str:
        """Everything read so far, for assertion messages."""
        with self._cond:
            return f"--- stdout of {' '.join(map(str, self.args))}\n{''.join(self.lines['stdout'])}--- stderr\n{''.join(self.lines['stderr'])}"

    def wait_for_line(self, needle: str, stream: str = "stdout", timeout: float = 30.0) -> str:
        """The next line of ``stream`` (after the one an earlier call returned) that contains ``needle``;
        fails the test when the stream ends or ``timeout`` passes first."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                lines = self.lines[stream]
                for i in range(self._cursor[stream], len(lines)):
                    if needle in lines[i]:
                        self._cursor[stream] = i + 1
                        return lines[i]
                self._cursor[stream] = len(lines)
                if self._eof[stream]:
                    break
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._cond.wait(remaining)
        state = "ended" if self._eof[stream] else f"still running after {timeout:g} s"
        pytest.fail(f"no line with {needle!r} on {stream} (process {state}, exit {self.poll()}):\n{self.output()}")

    def close_streams(self, timeout: float = 5.0) -> None:
        for th in self._readers:
            th.join(timeout)
        for name in ("stdout", "stderr"):
            stream = getattr(self, name)
            if stream is not None and not any(th.is_alive() for th in self._readers):
                stream.close()


class Procs:
    """Owns every process a test starts: whatever is still running at teardown gets SIGTERM,
    ``TERM_GRACE`` seconds, then SIGKILL; every process is waited for."""

    def __init__(self) -> None:
        self.started: list[Proc] = []

    def start(self, args: Sequence[str], **kw: object) -> Proc:
        p = Proc(args, **kw)
        self.started.append(p)
        return p

    def cleanup(self) -> None:
        running = [p for p in reversed(self.started) if p.poll() is None]  # clients before the router they use
        for p in running:
            p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + TERM_GRACE
        for p in running:
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for p in self.started:
            p.close_streams()


@pytest.fixture
def procs() -> Iterator[Procs]:
    owner = Procs()
    try:
        yield owner
    finally:
        owner.cleanup()


@pytest.fixture(scope="module")
def module_procs() -> Iterator[Procs]:
    """Like ``procs``, for processes a whole test module shares (a router)."""
    owner = Procs()
    try:
        yield owner
    finally:
        owner.cleanup()


@pytest.fixture(scope="session")
def image() -> dict[str, object]:
    """The project's image, built as `make image` builds it, once per session: build time, output, inspection."""
    from tests.docker_env import IMAGE, make_image

    return make_image("image", IMAGE)


@pytest.fixture(scope="session")
def zenohd_image(image: dict[str, object]) -> dict[str, object]:
    """zenohd's image (`make zenohd-image`), for compose files with --router zenohd."""
    from tests.docker_env import ZENOHD_IMAGE, make_image

    return make_image("zenohd-image", ZENOHD_IMAGE)


@pytest.fixture
def bus():  # type: ignore[no-untyped-def]
    """A router on a free loopback port and two client sessions of it: (a, b, endpoint)."""
    import zenoh

    from services.config.runtime import free_tcp_port
    from services.config.zenoh_config import ZenohOptions, make_config

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with zenoh.open(make_config(ZenohOptions(mode="router", listen=(endpoint,)))):
        with zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,)))) as a, zenoh.open(
            make_config(ZenohOptions(mode="client", connect=(endpoint,)))
        ) as b:
            yield a, b, endpoint
