"""Faults on real processes and real Zenoh over loopback: a launcher killed, a simulator killed, every
agent terminated, the router lost and restarted mid-run (client mode and peer mode).

Every test starts its processes through the ``procs`` fixture, waits on lines, ticks or process exits
with deadlines (never on a sleep), prints what it measured (``-s`` shows it), and checks at its end
that every process it started, and every child of those, is gone (``/proc/<pid>/stat``: absent, a
zombie, or a reused pid all count as gone).
"""

from __future__ import annotations

import ctypes
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from processes import PR_SET_CHILD_SUBREAPER, ProcessTree, children_of, cmdline
from waiting import wait_for_step
from services.config.runtime import free_tcp_port

SWARM = [sys.executable, "-m", "services.cli"]
UP_WITHIN = 30.0  # [s] fresh interpreters import numpy and zenoh: slow on a loaded 2-core machine
ORPHANS_GONE_WITHIN = 5.0  # [s] a killed `swarm sim`'s agents
ORPHAN_TIMEOUT = 2.0  # [s] --orphan-timeout of the agent whose simulator is killed
ORPHAN_SLACK = 4.0  # [s] on top of it: the token's disappearance, the agent's shutdown
SIM_ENDS_WITHIN = 12.0  # [s] a `swarm sim` whose agents all exited ("well before" --wait-agents 30)
RESTART_RUN = 150.0  # [s] simulated: about 2300 lockstep steps, ~5 s of wall time with 4 agents in client mode
KILL_AT_STEP = 400  # the router is killed once the clock has passed this step: mid-run
RUN_ENDS_WITHIN = 60.0  # [s] after the router is back


# ---------------------------------------------------------------------------------- processes


def nothing_left(procs, tree: ProcessTree, what: str) -> None:  # type: ignore[no-untyped-def]
    """End of a test: whatever is still running gets the fixture's SIGTERM (then SIGKILL); then not one
    process the test started, nor a child of one, may still run."""
    for p in procs.started:
        if p.poll() is None:
            tree.add_tree(p.pid)
    procs.cleanup()
    left = set(tree.known) - set(tree.wait_gone(list(tree.known), 10.0))
    assert not left, f"{what}: still running after the test: " + "; ".join(f"{pid}: {cmdline(pid)}" for pid in sorted(left))
    print(f"[{what}] all {len(tree.known)} processes started by the test (and their children) are gone")


def exit_status(p, timeout: float, what: str) -> tuple[int, float]:  # type: ignore[no-untyped-def]
    """(exit status, seconds waited)."""
    t0 = time.monotonic()
    try:
        rc = p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{what}: still running {timeout:g} s later\n{p.output()}")
    return rc, time.monotonic() - t0


def stderr_lines(p, needle: str) -> list[str]:  # type: ignore[no-untyped-def]
    return [ln.rstrip() for ln in p.lines["stderr"] if needle in ln]


# ---------------------------------------------------------------------------------- bus helpers


@pytest.fixture(scope="module")
def scenario_text(module_procs) -> str:  # type: ignore[no-untyped-def]
    """The README's way: `swarm experiment fig6b --runs 1 --dump-scenario`."""
    p = module_procs.start([*SWARM, "experiment", "fig6b", "--runs", "1", "--dump-scenario"])
    rc, _ = exit_status(p, UP_WITHIN, "dump-scenario")
    p.close_streams()
    assert rc == 0, p.output()
    text = "".join(p.lines["stdout"])
    assert "robots = 4" in text, text
    return text


def write_scenario(tmp_path: Path, text: str, robots: int) -> Path:
    f = tmp_path / f"s{robots}.toml"
    f.write_text(text.replace("robots = 4", f"robots = {robots}"))
    return f





def start_router(procs, endpoint: str):  # type: ignore[no-untyped-def]
    p = procs.start([*SWARM, "router", "--listen", endpoint])
    p.wait_for_line("listening", timeout=UP_WITHIN)
    return p


def agent_pids(sim) -> list[int]:  # type: ignore[no-untyped-def]
    pids = children_of(sim.pid)
    agents = [pid for pid in pids if " agent " in f" {cmdline(pid)} "]
    assert len(agents) == 4, f"children of swarm sim {sim.pid}: " + "; ".join(f"{c}: {cmdline(c)}" for c in pids)
    return agents


# ---------------------------------------------------------------------------------- 1. orphans of a killed launcher


def kill_sim_and_reap(procs, tmp_path: Path) -> tuple[dict[int, float], dict[int, int], ProcessTree, object]:  # type: ignore[no-untyped-def]
    """Start `swarm sim` (lockstep, 600 s: still running), SIGKILL it once its agents are up; per agent pid
    the seconds until it was gone and its exit status. The test process is a child subreaper meanwhile,
    so the orphaned agents become its children and their exit statuses can be read."""
    libc = ctypes.CDLL(None, use_errno=True)
    assert libc.prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) == 0
    tree = ProcessTree()
    statuses: dict[int, int] = {}
    try:
        sim = procs.start([*SWARM, "sim", "--duration", "600", "--out", str(tmp_path / "out"), "--quiet", "--log-level", "info"])
        sim.wait_for_line("all 4 agents are up", stream="stderr", timeout=UP_WITHIN)
        tree.add_tree(sim.pid)
        agents = agent_pids(sim)
        sim.kill()
        t0 = time.monotonic()
        sim.wait()
        gone: dict[int, float] = {}
        while len(gone) < len(agents) and time.monotonic() - t0 < 2 * ORPHANS_GONE_WITHIN:
            for pid in agents:
                if pid in gone:
                    continue
                try:
                    done, status = os.waitpid(pid, os.WNOHANG)
                except ChildProcessError:  # not reparented to us (cannot happen with the subreaper), or already reaped
                    done, status = (pid, -1) if not tree.is_running(pid) else (0, 0)
                if done:
                    gone[pid] = time.monotonic() - t0
                    statuses[pid] = os.waitstatus_to_exitcode(status) if status != -1 else -1
            time.sleep(0.005)  # polling for the deadline, not a synchronisation
    finally:
        libc.prctl(PR_SET_CHILD_SUBREAPER, 0, 0, 0, 0)
    sim.close_streams()  # the orphans held the launcher's stderr: it ends once they are gone
    return gone, statuses, tree, sim


def test_agents_of_a_killed_sim_are_gone_within_5_s(procs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    gone, statuses, tree, sim = kill_sim_and_reap(procs, tmp_path)
    agents = [pid for pid in tree.known if pid != sim.pid]
    per_agent = ", ".join(f"{pid}: {gone[pid]:.3f}" if pid in gone else f"{pid}: STILL RUNNING" for pid in agents)
    print(f"\n[orphans] swarm sim SIGKILLed with 4 agents running; agent gone after (s): {per_agent}")
    print(f"[orphans] the last one gone after {max(gone.values(), default=float('nan')):.3f} s; exit statuses {statuses}")
    print("[orphans] " + "\n[orphans] ".join(stderr_lines(sim, "launcher that started this process is gone")))
    assert len(gone) == 4, f"agents still running {2 * ORPHANS_GONE_WITHIN:g} s after the launcher's SIGKILL: " + ", ".join(
        f"{pid}: {cmdline(pid)}" for pid in agents if pid not in gone
    )
    assert max(gone.values()) < ORPHANS_GONE_WITHIN, f"orphaned agents took {max(gone.values()):.2f} s to go\n{sim.output()}"
    nothing_left(procs, tree, "orphans")


def test_agents_of_a_killed_sim_exit_with_status_1(procs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """services/config/runtime.py's table and `swarm agent --help`: an agent whose launcher went away exits 1."""
    gone, statuses, tree, sim = kill_sim_and_reap(procs, tmp_path)
    print(f"\n[orphan status] agents of the SIGKILLed swarm sim exited with {statuses} after {gone}")
    nothing_left(procs, tree, "orphan status")
    assert len(statuses) == 4, statuses
    assert all(rc == 1 for rc in statuses.values()), (
        f"agents whose launcher died exited with {sorted(statuses.values())}, not 1 (documented: 'an agent whose simulator "
        f"or launcher went away' exits 1)\n{sim.output()}"
    )


# ---------------------------------------------------------------------------------- 2. the simulator of a lockstep agent dies


@pytest.mark.realtime
def test_lockstep_agent_exits_1_once_its_simulator_is_gone(procs, tmp_path: Path, scenario_text: str) -> None:  # type: ignore[no-untyped-def]
    scn = write_scenario(tmp_path, scenario_text, robots=2)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    swarm = f"faults-orphan-{os.getpid()}"
    tree = ProcessTree()
    router = start_router(procs, endpoint)
    agent = procs.start([*SWARM, "agent", "--robot", "r0", "--scenario", str(scn), "--controller", "bayesian", "--clock", "lockstep",
                         "--swarm", swarm, "--connect", endpoint, "--mode", "client", "--orphan-timeout", str(ORPHAN_TIMEOUT),
                         "--log-level", "info"])  # fmt: skip
    agent.wait_for_line("agent up", stream="stderr", timeout=UP_WITHIN)
    sim = procs.start([*SWARM, "simulator", "--scenario", str(scn), "--controller", "bayesian", "--swarm", swarm, "--connect", endpoint,
                       "--mode", "client", "--wait-agents", "1", "--tick-timeout", "2", "--duration", "600", "--log-level", "info"])  # fmt: skip
    sim.wait_for_line("simulator up", stream="stderr", timeout=UP_WITHIN)
    # r1 has no agent: after --wait-agents the world steps with r0 alone; 50 ticks reached in seconds
    # (not 2 s each) prove that r0's agent answers them, so it has seen the simulator
    step = wait_for_step(endpoint, swarm, 50, UP_WITHIN)
    for p in procs.started:
        tree.add_tree(p.pid)
    sim.kill()
    t0 = time.monotonic()
    sim.wait()
    rc, _ = exit_status(agent, ORPHAN_TIMEOUT + ORPHAN_SLACK + 5.0, "agent after its simulator's SIGKILL")
    elapsed = time.monotonic() - t0
    why = stderr_lines(agent, "token has been gone")
    print(f"\n[simulator gone] simulator SIGKILLed at step >= {step}; the agent (--orphan-timeout {ORPHAN_TIMEOUT:g}) "
          f"exited with status {rc} after {elapsed:.2f} s; {why}")  # fmt: skip
    assert rc == 1, f"agent exit status {rc}, not 1\n{agent.output()}"
    assert elapsed < ORPHAN_TIMEOUT + ORPHAN_SLACK, f"the agent took {elapsed:.2f} s to exit\n{agent.output()}"
    assert elapsed >= ORPHAN_TIMEOUT, f"the agent exited after {elapsed:.2f} s, before its orphan timeout\n{agent.output()}"
    assert any("simulator's token has been gone" in ln for ln in why), agent.output()
    assert "Traceback" not in agent.output(), agent.output()
    router.send_signal(signal.SIGTERM)
    rc_router, _ = exit_status(router, 10.0, "router after SIGTERM")
    assert rc_router == 0, router.output()
    nothing_left(procs, tree, "simulator gone")


# ---------------------------------------------------------------------------------- 3. every agent of a swarm sim terminated


def test_sim_ends_incomplete_at_once_when_every_agent_exited(procs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    tree = ProcessTree()
    sim = procs.start([*SWARM, "sim", "--duration", "600", "--wait-agents", "30", "--out", str(tmp_path / "out"), "--quiet",
                       "--log-level", "info"])  # fmt: skip
    sim.wait_for_line("all 4 agents are up", stream="stderr", timeout=UP_WITHIN)
    tree.add_tree(sim.pid)
    agents = agent_pids(sim)
    t0 = time.monotonic()
    for pid in agents:
        os.kill(pid, signal.SIGTERM)
    rc, _ = exit_status(sim, 30.0 + 15.0, "swarm sim after SIGTERM to all its agents")
    elapsed = time.monotonic() - t0
    sim.close_streams()
    verdict = [ln.rstrip() for ln in sim.lines["stdout"] if ln.startswith("run ")]
    exits = stderr_lines(sim, "exited with status")
    print(f"\n[agents terminated] swarm sim exited with status {rc} {elapsed:.2f} s after SIGTERM to its 4 agents; {verdict}")
    print("[agents terminated] " + "\n[agents terminated] ".join(exits + stderr_lines(sim, "ending the run")))
    assert rc == 1, f"exit status {rc}, not 1\n{sim.output()}"
    assert verdict and verdict[-1].startswith("run INCOMPLETE"), sim.output()
    assert "every agent process has exited" in verdict[-1], f"the verdict does not say why: {verdict[-1]}"
    assert elapsed < SIM_ENDS_WITHIN, f"swarm sim took {elapsed:.1f} s to end (its --wait-agents is 30 s)\n{sim.output()}"
    assert "Traceback" not in sim.output(), sim.output()
    nothing_left(procs, tree, "agents terminated")


# ---------------------------------------------------------------------------------- 4, 5. the router lost and restarted mid-run


def router_restart(procs, tmp_path: Path, scenario_text: str, mode: str, down: float, tag: str) -> None:  # type: ignore[no-untyped-def]
    scn = write_scenario(tmp_path, scenario_text, robots=4)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    swarm = f"faults-{mode}-{os.getpid()}"
    tree = ProcessTree()
    router = start_router(procs, endpoint)
    sim = procs.start([*SWARM, "simulator", "--scenario", str(scn), "--controller", "bayesian", "--swarm", swarm, "--connect", endpoint,
                       "--mode", mode, "--wait-agents", "20", "--duration", str(RESTART_RUN), "--log-level", "info"])  # fmt: skip
    agent_args = ["--scenario", str(scn), "--controller", "bayesian", "--clock", "lockstep", "--swarm", swarm, "--connect", endpoint,
                  "--mode", mode, "--log-level", "info"]  # fmt: skip
    agents = [procs.start([*SWARM, "agent", "--robot", r, *agent_args]) for r in ("r0", "r1", "r2", "r3")]
    sim.wait_for_line("all 4 agents are up", stream="stderr", timeout=UP_WITHIN)
    t_run = time.monotonic()
    step = wait_for_step(endpoint, swarm, KILL_AT_STEP, UP_WITHIN)
    for p in procs.started:
        tree.add_tree(p.pid)
    router.kill()
    t_kill = time.monotonic()
    router.wait()
    seen_loss = None
    if mode == "client":
        # every process reached the swarm through this router alone: the simulator must notice
        sim.wait_for_line("route to the swarm", stream="stderr", timeout=down + 10.0)
        seen_loss = time.monotonic() - t_kill
    remaining = t_kill + down - time.monotonic()
    if remaining > 0:
        time.sleep(remaining)  # the outage's length: the fault being injected, not a synchronisation
    router2 = start_router(procs, endpoint)
    t_back = time.monotonic()
    tree.add_tree(router2.pid)
    rc, _ = exit_status(sim, RUN_ENDS_WITHIN, f"simulator after the router's restart ({mode} mode)")
    t_end = time.monotonic()
    sim.close_streams()
    out = "".join(sim.lines["stdout"])
    err = sim.lines["stderr"]
    outage = [ln.rstrip() for ln in err if re.search(r"route|no live agent|resum|left at step|back after", ln)]
    resumed = [re.search(r"resumed ([\d.]+) s after the route was lost \(outage ([\d.]+) s\)", ln) for ln in err]
    resumed = [m for m in resumed if m]
    agent_rcs = [exit_status(a, 15.0, f"agent {a.args[5]} after the run")[0] for a in agents]
    print(f"\n[router {tag}] {mode} mode: router SIGKILLed at step >= {step} ({t_kill - t_run:.2f} s into the run), "
          f"restarted {t_back - t_kill:.2f} s later (listening again); the simulator noticed the loss after "
          + (f"{seen_loss:.2f} s" if seen_loss is not None else "- (not waited for in peer mode)")
          + f"; the run ended {t_end - t_back:.2f} s after the restart ({t_end - t_run:.2f} s in all), simulator exit status {rc}, "
          f"agents {agent_rcs}")  # fmt: skip
    for m in resumed:
        print(f"[router {tag}] simulator: outage {m.group(2)} s, resumed {m.group(1)} s after the route was lost")
    print(f"[router {tag}] " + f"\n[router {tag}] ".join(outage + [ln for ln in out.splitlines() if ln.startswith(("simulated", "run "))]))
    assert rc == 0, f"simulator exit status {rc} after a {down:g} s router restart ({mode} mode)\n{sim.output()}"
    assert "run complete" in out, sim.output()
    assert not [ln for ln in err if "left at step" in ln], f"agents dropped during the outage\n{sim.output()}"
    if mode == "client":
        assert resumed, f"no 'resumed ... after the route was lost' line\n{sim.output()}"
    assert agent_rcs == [0, 0, 0, 0], "\n".join(a.output() for a in agents)
    assert "Traceback" not in sim.output() + "".join(a.output() for a in agents)
    router2.send_signal(signal.SIGTERM)
    rc_router, _ = exit_status(router2, 10.0, "restarted router after SIGTERM")
    assert rc_router == 0, router2.output()
    nothing_left(procs, tree, f"router {tag}")


@pytest.mark.slow
@pytest.mark.parametrize("down", [1.0, 3.0], ids=["down-1s", "down-3s"])
def test_client_mode_run_rides_out_a_router_restart(procs, tmp_path: Path, scenario_text: str, down: float) -> None:  # type: ignore[no-untyped-def]
    router_restart(procs, tmp_path, scenario_text, "client", down, f"client, down {down:g} s")


@pytest.mark.slow
def test_peer_mode_run_rides_out_a_router_restart(procs, tmp_path: Path, scenario_text: str) -> None:  # type: ignore[no-untyped-def]
    router_restart(procs, tmp_path, scenario_text, "peer", 1.0, "peer, down 1 s")


# ---------------------------------------------------------------------------------- 6. one agent terminated mid-run

DROP_AFTER_STEP = 100  # of 625 (40 s): r1's agent is terminated between this step and the next, mid-run


def test_sim_with_one_agent_terminated_mid_run_is_incomplete(procs, tmp_path: Path, monkeypatch, caplog) -> None:  # type: ignore[no-untyped-def]
    """README ("Time"): an agent that disappears is dropped and its robot stops; `swarm sim` exits 0 only for a
    complete run (no agent dropped). A run that lost r1's agent at step 100 of 625 may not say "run complete".

    The agent's token may go just after a tick is sent (the simulator waits for r1's answer and drops it at
    that step: "left at step") or just before, after r1 answered the last one: then r1 is not expected at the
    next tick, and a run once ended "complete" with a dead agent. That second order is the finding, and one run
    makes it happen every time: `swarm sim`'s launcher runs in this process (its agents are real processes on
    real Zenoh), and after step 100, in the simulator's own per-step callback, so before the next tick is built,
    r1's agent gets SIGTERM and the simulator goes on only once its own view of the tokens has lost r1."""
    import logging
    import threading

    import msgspec
    import numpy as np

    from services.config.scenario import PROFILES
    from services.launch import sim as launcher
    from services.sim.simulator import Simulator
    from waiting import wait_for

    box: dict[str, object] = {}

    class WatchedSimulator(Simulator):
        """The launcher's simulator, unchanged, kept where the test can ask which agents' tokens it sees."""

        def __enter__(self) -> "WatchedSimulator":
            box["sim"] = self
            return super().__enter__()  # type: ignore[return-value]

    monkeypatch.setattr(launcher, "Simulator", WatchedSimulator)
    caplog.set_level(logging.INFO, logger="swarm")
    tree = ProcessTree()
    scn = msgspec.structs.replace(PROFILES["fig6b"], runs=1, duration=40.0)
    settings = launcher.LaunchSettings(scenario=scn, out=tmp_path / "out", swarm=f"faults-drop-{os.getpid()}", log_level="info")
    waited: list[float] = []

    def on_agents(agents) -> None:  # type: ignore[no-untyped-def]
        box["agents"] = agents
        for a in agents:
            tree.add_tree(a.pid)

    def progress(k: int, t: float, pose: np.ndarray) -> None:
        if k != DROP_AFTER_STEP:
            return
        sim: Simulator = box["sim"]  # type: ignore[assignment]
        assert sim.alive_agents() == {"r0", "r1", "r2", "r3"}, sim.alive_agents()
        victim = next(a for a in box["agents"] if " --robot r1 " in f" {cmdline(a.pid)} ")  # type: ignore[attr-defined]
        victim.send_signal(signal.SIGTERM)
        waited.append(wait_for(lambda: "r1" not in sim.alive_agents(), UP_WITHIN, "r1's token gone from the simulator's view"))

    res = launcher.launch(settings, threading.Event(), progress=progress, on_agents=on_agents, finish=lambda r: launcher.report(settings, r))
    verdict = [ln for ln in res.report.splitlines() if ln.startswith(("run ", "twists "))]
    notes = [r.getMessage() for r in caplog.records if "r1" in r.getMessage() and ("left" in r.getMessage() or "exited" in r.getMessage())]
    print(f"\n[one agent terminated] r1's agent SIGTERMed after step {DROP_AFTER_STEP} of {scn.steps}, its token gone from the "
          f"simulator's view {waited[0] if waited else float('nan'):.2f} s later; {verdict}; {notes}")  # fmt: skip
    nothing_left(procs, tree, "one agent terminated")
    assert waited, f"the run ended before step {DROP_AFTER_STEP}\n{res.report}"
    # what `swarm sim` prints and its exit status (1: services/cli/sim.py returns EXIT_OK only for res.complete)
    assert not res.complete and verdict and verdict[-1].startswith("run INCOMPLETE") and "agents dropped: r1" in verdict[-1], res.report
    assert res.dropped_agents == ["r1"], res.report
    # the order made: the departure was noticed before the next step, not as a missing answer to a tick
    assert f"agent r1 left before step {DROP_AFTER_STEP}: its robot stops" in notes, notes
    # the run went on to its end with the others; r1's robot stood still from then on, after moving before
    assert res.poses.shape[0] == scn.steps + 1, res.report
    r1 = res.poses[:, 1]
    np.testing.assert_array_equal(r1[DROP_AFTER_STEP:], np.broadcast_to(r1[DROP_AFTER_STEP], r1[DROP_AFTER_STEP:].shape))
    assert not np.allclose(r1[:DROP_AFTER_STEP], r1[DROP_AFTER_STEP]), "r1's robot never moved before its agent left"
    assert not np.allclose(res.poses[-1, [0, 2, 3]], res.poses[DROP_AFTER_STEP, [0, 2, 3]]), "the others stopped too"


# ---------------------------------------------------------------------------------- an agent alive but useless

USELESS_RUN = 30.0  # [s] simulated: 469 lockstep steps


@pytest.mark.slow
def test_an_agent_alive_but_useless_is_dropped_after_its_missed_ticks(procs, tmp_path: Path, scenario_text: str) -> None:  # type: ignore[no-untyped-def]
    """Tried as a new user would: r1's agent started by hand without `--clock lockstep` (the agent's default is
    realtime). Its token is alive, its twists carry no tick, so every lockstep tick waited --tick-timeout (2 s) for
    it: a 30 s run would have taken about 15 minutes, counted as stale and missing twists but never ended. Now,
    after --max-missed-ticks ticks in a row without its answer, the simulator drops r1 (its robot stops), says
    which and why, and the run ends INCOMPLETE."""
    scn = write_scenario(tmp_path, scenario_text, robots=3)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    swarm = f"faults-useless-{os.getpid()}"
    tree = ProcessTree()
    router = start_router(procs, endpoint)
    common = ["--scenario", str(scn), "--controller", "bayesian", "--swarm", swarm, "--connect", endpoint, "--mode", "client", "--log-level", "info"]
    agents = [procs.start([*SWARM, "agent", "--robot", r, *common, *(["--clock", "lockstep"] if r != "r1" else [])]) for r in ("r0", "r1", "r2")]
    for a in agents:
        a.wait_for_line("agent up", stream="stderr", timeout=UP_WITHIN)
    t0 = time.monotonic()
    sim = procs.start([*SWARM, "simulator", *common, "--duration", str(USELESS_RUN), "--tick-timeout", "2", "--max-missed-ticks", "3"])
    rc, waited = exit_status(sim, 120.0, "the simulator with r1's agent answering no tick")
    for p in procs.started:
        tree.add_tree(p.pid)
    out = sim.output()
    why = [ln for ln in out.splitlines() if "r1" in ln and ("dropped" in ln or "INCOMPLETE" in ln)]
    print(f"\n[alive but useless] r1's agent in real time: the 30 s lockstep run ended after {time.monotonic() - t0:.1f} s, "
          f"exit {rc}; {why}")  # fmt: skip
    assert rc == 1, out
    assert "answered none of the last 3 ticks" in out and "its token is alive" in out, out
    assert re.search(r"run INCOMPLETE: .*agents dropped: r1", out), out
    assert "Traceback" not in out, out
    for a in (agents[0], agents[2]):  # the others ran to the end: their stop tick
        assert exit_status(a, 30.0, "a lockstep agent after the stop tick")[0] == 0, a.output()
    agents[1].send_signal(signal.SIGTERM)
    assert exit_status(agents[1], 10.0, "r1's agent after SIGTERM")[0] == 0, agents[1].output()
    router.send_signal(signal.SIGTERM)
    exit_status(router, 10.0, "router after SIGTERM")
    nothing_left(procs, tree, "alive but useless")


# ---------------------------------------------------------------------------------- a real-time outage, said


@pytest.mark.slow
@pytest.mark.realtime
def test_a_real_time_run_that_spent_its_steps_in_deadman_says_so_and_is_incomplete(tmp_path: Path, caplog) -> None:  # type: ignore[no-untyped-def]
    """Found by a hostile operator: a secure real-time compose swarm whose router was killed for 8.6 s and whose
    simulator was cut off for 5 s printed `deadman_stops 796` (38 % of robot-steps), logged nothing about either
    outage, then `run complete`, exit 0. Here r1's agent is stopped (SIGSTOP) for 3 s of a 12 s real-time run:
    the simulator says when r1's deadman began and how long it held, and a run whose robots stood in deadman for
    more than --max-deadman-share (5 %) of their steps is INCOMPLETE, saying the share."""
    import logging
    import threading

    import msgspec

    from services.config.scenario import PROFILES
    from services.launch import sim as launcher

    caplog.set_level(logging.INFO, logger="swarm")
    scn = msgspec.structs.replace(PROFILES["fig6b"], runs=1, duration=12.0, world=msgspec.structs.replace(PROFILES["fig6b"].world, robots=2))
    settings = launcher.LaunchSettings(scenario=scn, out=tmp_path / "out", swarm=f"faults-deadman-{os.getpid()}", clock="realtime", log_level="info")
    box: dict[str, object] = {}
    stopped = threading.Event()

    def progress(k: int, t: float, pose) -> None:  # type: ignore[no-untyped-def]
        if k == 40 and not stopped.is_set():  # 2.6 s in: every agent is driving
            stopped.set()
            victim = next(a for a in box["agents"] if " --robot r1 " in f" {cmdline(a.pid)} ")  # type: ignore[attr-defined]
            victim.send_signal(signal.SIGSTOP)
            threading.Timer(3.0, lambda: victim.send_signal(signal.SIGCONT)).start()

    res = launcher.launch(settings, threading.Event(), progress=progress, on_agents=lambda agents: box.__setitem__("agents", agents),
                          finish=lambda r: launcher.report(settings, r))  # fmt: skip
    notes = [r.getMessage() for r in caplog.records if "deadman" in r.getMessage()]
    verdict = res.report.splitlines()[-1]
    print(f"\n[3 s in deadman] deadman share {100 * res.deadman_share:.1f} %; {notes}; {verdict}")
    assert stopped.is_set(), res.report
    assert any(n.startswith("r1: no twist for") and "stopped (deadman)" in n for n in notes), notes
    assert any(n.startswith("r1: twists again") and "in deadman" in n for n in notes), notes
    assert 0.05 < res.deadman_share < 0.4, res.deadman_share
    assert not res.complete and verdict.startswith("run INCOMPLETE") and "held by the deadman" in verdict, res.report


@pytest.mark.realtime
def test_a_real_time_run_whose_route_never_came_back_says_so(procs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """Found by the chaos run's Docker twin: a router cut off and then killed left every client without a route to the
    end of the run; the simulator said `1 outage(s) of the route` (the one before, which had ended) and nothing of
    the outage still going at its end. Here the router is killed 1 s into a 6 s real-time run and never comes back:
    the run is INCOMPLETE and says from which step the route was gone, and that it never came back."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = start_router(procs, endpoint)
    sim = procs.start([*SWARM, "simulator", "--connect", endpoint, "--realtime", "--wait-agents", "0", "--duration", "6",
                       "--swarm", f"neverback{os.getpid()}", "--log-level", "info"])  # fmt: skip
    sim.wait_for_line("simulator up", stream="stderr", timeout=UP_WITHIN)
    time.sleep(1.0)  # the run under way: its route is there, then gone for good
    router.kill()
    rc, _ = exit_status(sim, 30, "simulator")
    out = sim.output()
    print(f"\n[route never back] exit {rc}; {next((ln for ln in out.splitlines() if 'run INCOMPLETE' in ln), '')}")
    assert rc == 1, out
    assert stderr_lines(sim, "has no route to the swarm"), out
    m = re.search(r"no route to the swarm from step (\d+) to the end \(([\d.]+) s\): the route never came back", out)
    assert m and int(m[1]) > 0 and 3.0 < float(m[2]) < 6.0, out
