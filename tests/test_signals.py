"""Every long-running command ends cleanly on SIGINT, every time.

Zenoh's threads do not block signals, so the kernel may hand SIGINT to one of them; CPython runs the
Python handler only when the main thread executes bytecode again. A main thread parked in an untimed
wait would then never see it. Each command is started, waited for until it is up, interrupted, and
must exit with status 0 within EXIT_WITHIN seconds, REPEATS times (a rare hang shows up). The starts
come AT_ONCE at a time, each on its own swarm (a fresh interpreter's imports are most of a start: on 2
cores, four at once take half the time of four in a row); each is interrupted and waited for alone.
"""

from __future__ import annotations

import queue
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from services.config.runtime import free_tcp_port
from services.config.zenoh_config import ZenohOptions, make_config

pytestmark = pytest.mark.slow  # REPEATS fresh interpreters per test: 8-15 s each on 2 cores

SWARM = [sys.executable, "-m", "services.cli"]
REPEATS = 20
AT_ONCE = 4  # starts side by side, each its own swarm (one agent per robot and one simulator per swarm are unique)
EXIT_WITHIN = 2.0  # [s]
UP_WITHIN = 30.0  # [s] a fresh interpreter imports numpy and zenoh: slow on a loaded machine


def rounds() -> list[range]:
    """The REPEATS start indices, AT_ONCE at a time."""
    return [range(k, min(k + AT_ONCE, REPEATS)) for k in range(0, REPEATS, AT_ONCE)]


def interrupt(p, what: str, i: int, expected: int = 0) -> None:  # type: ignore[no-untyped-def]
    """SIGINT, then a clean exit within EXIT_WITHIN: 0 for a service (its normal end), 130 for a bounded run cut short."""
    p.send_signal(signal.SIGINT)
    try:
        rc = p.wait(timeout=EXIT_WITHIN)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{what}, start {i + 1} of {REPEATS}: still running {EXIT_WITHIN:g} s after SIGINT\n{p.output()}")
    assert rc == expected, f"{what}, start {i + 1} of {REPEATS}: exit status {rc} after SIGINT, not {expected}\n{p.output()}"
    assert "Traceback" not in p.output(), p.output()


@pytest.fixture(scope="module")
def router(module_procs) -> str:  # type: ignore[no-untyped-def]
    """One router for every client below; its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    p = module_procs.start([*SWARM, "router", "--listen", endpoint])
    p.wait_for_line("listening", timeout=UP_WITHIN)
    yield endpoint
    assert p.poll() is None, f"the shared router died during the tests\n{p.output()}"


def test_router_stops_on_sigint(procs) -> None:  # type: ignore[no-untyped-def]
    for starts in rounds():
        ps = {i: procs.start([*SWARM, "router", "--listen", f"tcp/127.0.0.1:{free_tcp_port()}"]) for i in starts}
        for i, p in ps.items():
            p.wait_for_line("listening", timeout=UP_WITHIN)
        for i, p in ps.items():
            interrupt(p, "router", i)


def test_agent_stops_on_sigint(router: str, procs) -> None:  # type: ignore[no-untyped-def]
    for starts in rounds():
        ps = {i: procs.start([*SWARM, "agent", "--robot", "r0", "--swarm", f"sig{i}", "--connect", router]) for i in starts}
        for i, p in ps.items():
            p.wait_for_line("agent up", stream="stderr", timeout=UP_WITHIN)
        for i, p in ps.items():
            interrupt(p, "agent", i)
            p.wait_for_line("final periods", stream="stderr", timeout=5)  # it went through its own shutdown


def test_record_stops_on_sigint_and_finishes_its_file(router: str, procs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    for starts in rounds():
        out = {i: tmp_path / f"r{i}.mcap" for i in starts}
        ps = {i: procs.start([*SWARM, "record", str(out[i]), "--swarm", f"sig{i}", "--connect", router, "--mode", "client"]) for i in starts}
        for i, p in ps.items():
            p.wait_for_line("recording", timeout=UP_WITHIN)
        for i, p in ps.items():
            interrupt(p, "record", i)
            with open(out[i], "rb") as f:  # a file the seeking reader opens: summary and footer written
                assert make_reader(f).get_summary() is not None, f"record, start {i + 1}: no summary in {out[i]}"


def test_simulator_stops_on_sigint(router: str, procs) -> None:  # type: ignore[no-untyped-def]
    # real time, so that the 600 s run is still going when the signal comes (lockstep without agents
    # would finish in about a second); a simulator is up once its liveliness token is seen
    events: dict[str, queue.Queue[zenoh.SampleKind]] = {f"sig{i}": queue.Queue() for i in range(REPEATS)}

    def seen(sample: zenoh.Sample) -> None:
        events[str(sample.key_expr).split("/")[1]].put(sample.kind)

    def next_event(i: int, timeout: float) -> zenoh.SampleKind | None:
        try:
            return events[f"sig{i}"].get(timeout=timeout)
        except queue.Empty:
            return None

    with zenoh.open(make_config(ZenohOptions(mode="client", connect=(router,)))) as s, s.liveliness().declare_subscriber(
        "swarm/*/world/alive/simulator", seen
    ):
        for starts in rounds():
            ps = {i: procs.start([*SWARM, "simulator", "--swarm", f"sig{i}", "--connect", router, "--realtime", "--wait-agents", "0",
                                  "--duration", "600"]) for i in starts}  # fmt: skip
            for i, p in ps.items():
                kind = next_event(i, UP_WITHIN)
                assert kind is not None, f"simulator, start {i + 1}: no liveliness token within {UP_WITHIN:g} s (exit {p.poll()})\n{p.output()}"
                assert kind == zenoh.SampleKind.PUT, kind
            for i, p in ps.items():
                interrupt(p, "simulator", i, expected=130)  # its run had a defined end: interrupted, incomplete
                p.wait_for_line("simulated", timeout=5)  # its summary line: run() returned, not killed
                kind = next_event(i, 10)
                assert kind is not None, f"simulator, start {i + 1}: its token outlived the process"
                assert kind == zenoh.SampleKind.DELETE, kind
