"""The stop tick: at the end of a lockstep run the simulator sends ``Tick(stop=True)`` and the agents leave on it,
status 0. Real processes (``python -m services.cli`` router, simulator, agents) on Zenoh over loopback: one agent
process of one robot (r0) and one agent process hosting two (r1, r2), so both ways an agent process is built
today are covered.

The contrast makes it a test of the stop tick and not of the run's end in general:

- with the stop tick, agents whose ``--orphan-timeout`` is 600 s (so the simulator's disappearance cannot end them
  within the test) exit 0 on their own, each robot logging "stop tick" at the run's last step;
- without it (the simulator SIGKILLed mid-run: no stop tick is ever sent), agents do not exit on their own: they
  stay until their orphan timeout has passed since the simulator vanished, then exit 1 ("token has been gone"),
  never logging "stop tick".

Every wait is on a line, a tick or a process exit, with a generous deadline (a loaded 2-core machine).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import pytest

from services.config.runtime import free_tcp_port
from services.config.scenario import PROFILES, encode_scenario
from waiting import wait_for_step

SWARM_CLI = [sys.executable, "-m", "services.cli"]
UP_WITHIN = 60.0  # [s] fresh interpreters import numpy and zenoh: slow on a loaded machine
RUN_WITHIN = 120.0  # [s] a 2 s lockstep run of three robots, start to end
EXIT_WITHIN = 60.0  # [s] agents leaving after the run's end (far below NEVER_ORPHANED: not the orphan timeout)
NEVER_ORPHANED = 600.0  # [s] --orphan-timeout when only the stop tick may end the agents within the test
ORPHAN_TIMEOUT = 5.0  # [s] --orphan-timeout of the agents whose simulator is killed
DURATION = 2.0  # [s] simulated: 31 lockstep steps of fig6b's 0.064 s
ROBOTS = ("r0", "r1", "r2")


def scenario():  # type: ignore[no-untyped-def]
    """fig6b with three robots (the run's duration is given to the simulator on its command line)."""
    fig6b = PROFILES["fig6b"]
    scn = msgspec.structs.replace(fig6b, runs=1, world=msgspec.structs.replace(fig6b.world, robots=len(ROBOTS)))
    assert scn.robot_names() == list(ROBOTS)
    return scn


def write_scenario(tmp_path: Path) -> Path:
    path = tmp_path / "three.toml"
    path.write_text(encode_scenario(scenario()))
    return path


def start_swarm(procs, tmp_path: Path, orphan_timeout: float, duration: float):  # type: ignore[no-untyped-def]
    """Router, the two agent processes (up and waiting for a simulator), then the simulator; (endpoint, swarm,
    simulator, agents)."""
    scn = write_scenario(tmp_path)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    swarm = f"rules-stop-{os.getpid()}"
    bus = ["--swarm", swarm, "--connect", endpoint, "--mode", "client", "--log-level", "info"]
    procs.start([*SWARM_CLI, "router", "--listen", endpoint]).wait_for_line("listening", timeout=UP_WITHIN)
    agent_args = ["--scenario", str(scn), "--controller", "bayesian", "--clock", "lockstep", "--orphan-timeout", f"{orphan_timeout:g}", *bus]
    agents = [
        procs.start([*SWARM_CLI, "agent", "--robot", "r0", *agent_args]),
        procs.start([*SWARM_CLI, "agent", "--robots", "r1,r2", *agent_args]),
    ]
    for a, robots in zip(agents, (["r0"], ["r1", "r2"])):
        for r in robots:
            a.wait_for_line(f"{r}: agent up", stream="stderr", timeout=UP_WITHIN)
    sim = procs.start([*SWARM_CLI, "simulator", "--scenario", str(scn), "--controller", "bayesian", "--duration", f"{duration:g}",
                       "--wait-agents", f"{UP_WITHIN:g}", *bus])  # fmt: skip
    return endpoint, swarm, sim, agents


def stderr_with(p, needle: str) -> list[str]:  # type: ignore[no-untyped-def]
    return [ln.rstrip() for ln in p.lines["stderr"] if needle in ln]


def exit_status(p, timeout: float, what: str) -> int:  # type: ignore[no-untyped-def]
    try:
        return p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{what}: still running {timeout:g} s later\n{p.output()}")


@pytest.mark.slow
def test_agents_leave_on_the_stop_tick_with_status_0(procs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    _, _, sim, agents = start_swarm(procs, tmp_path, NEVER_ORPHANED, DURATION)
    steps = msgspec.structs.replace(scenario(), duration=DURATION).steps  # the stop tick is numbered after the last step
    rc_sim = exit_status(sim, RUN_WITHIN, "the simulator")
    sim.close_streams()
    assert rc_sim == 0 and any(ln.startswith("run complete") for ln in sim.lines["stdout"]), sim.output()
    # the run is over and the simulator gone; nothing but the stop tick can end agents whose orphan timeout is 600 s
    for a in agents:
        rc = exit_status(a, EXIT_WITHIN, f"agent {' '.join(a.args[4:6])} after the simulator's stop tick (its orphan timeout is {NEVER_ORPHANED:g} s)")
        assert rc == 0, f"agent exit status {rc}, not 0\n{a.output()}"
        a.close_streams()  # every line it wrote has been read
    for a, robots in zip(agents, (["r0"], ["r1", "r2"])):
        for r in robots:
            lines = stderr_with(a, f"{r}: stop tick at step")
            assert lines and lines[0].endswith(f"stop tick at step {steps}"), f"{r}: {lines}\n{a.output()}"
        assert not stderr_with(a, "token has been gone") and "Traceback" not in a.output(), a.output()





@pytest.mark.slow
def test_without_a_stop_tick_agents_stay_until_their_orphan_timeout_and_exit_1(procs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    endpoint, swarm, sim, agents = start_swarm(procs, tmp_path, ORPHAN_TIMEOUT, 600.0)
    # 20 ticks answered by all three robots: the agents have seen the simulator and are in the run
    step = wait_for_step(endpoint, swarm, 20, RUN_WITHIN)
    sim.kill()  # SIGKILL: the simulator never sends its stop tick
    killed = time.monotonic()
    sim.wait()
    for a in agents:
        rc = exit_status(a, ORPHAN_TIMEOUT + EXIT_WITHIN, f"agent {' '.join(a.args[4:6])} after its simulator's SIGKILL")
        waited = time.monotonic() - killed
        assert rc == 1, f"agent exit status {rc}, not 1 (the simulator was killed at step >= {step})\n{a.output()}"
        # a lower bound only (a loaded machine makes it later, never earlier): the agent did not leave on its own
        assert waited >= ORPHAN_TIMEOUT, f"the agent exited {waited:.2f} s after the kill, before its orphan timeout\n{a.output()}"
        a.close_streams()  # every line it wrote has been read
        assert not stderr_with(a, "stop tick"), a.output()
    for a, robots in zip(agents, (["r0"], ["r1", "r2"])):
        for r in robots:
            assert stderr_with(a, f"{r}: the simulator's token has been gone"), a.output()
