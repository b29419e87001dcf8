"""``swarm sim``: the main job. An embedded Zenoh router, the simulator, and one agent *process* per robot.

The agents are fresh interpreters (``python -m services.cli agent ...``), never forks: a forked
child of a process with an open Zenoh session inherits a dead session.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .runtime import free_tcp_port, session
from .scenario import Scenario, encode_scenario
from .simulator import SimResult, Simulator, SimulatorSettings
from .zenoh_config import ZenohOptions

log = logging.getLogger("swarm.sim")


@dataclass
class LaunchSettings:
    scenario: Scenario
    controller: str = "bayesian"
    clock: str = "lockstep"
    swarm: str = "demo"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    agent_mode: str = "peer"
    out: Path = Path("out/sim")
    tick_timeout: float = 2.0
    wait_agents: float = 60.0
    log_level: str = "warning"
    status_every: float = 10.0
    record: Path | None = None
    agent_extra: list[str] = field(default_factory=list)


def agent_command(s: LaunchSettings, robot: str, endpoint: str, scenario_file: Path) -> list[str]:
    return [
        sys.executable, "-m", "services.cli", "agent",
        "--robot", robot,
        "--scenario", str(scenario_file),
        "--controller", s.controller,
        "--clock", s.clock,
        "--swarm", s.swarm,
        "--mode", s.agent_mode,
        "--connect", endpoint,
        "--log-level", s.log_level,
        "--status-every", str(s.status_every),
        *s.agent_extra,
    ]  # fmt: skip


def launch(s: LaunchSettings, stop: threading.Event, progress=None, on_agents=None, agent_output=None) -> SimResult:
    """Run the whole swarm; returns the simulator's result. Agents are terminated at the end.

    progress(step, t, poses): after each step. on_agents(procs): once the agent processes are started.
    agent_output(robot) -> file object for that agent's stderr and stdout (default: inherited).
    """
    s.out.mkdir(parents=True, exist_ok=True)
    scenario_file = s.out / "scenario.toml"
    scenario_file.write_text(encode_scenario(s.scenario))
    router = None
    if s.connect:
        endpoint = s.connect[0]
        sim_opts = ZenohOptions(mode="peer", connect=tuple(s.connect))
    else:
        listen = list(s.listen) or [f"tcp/127.0.0.1:{free_tcp_port()}"]
        endpoint = listen[0]
        router = session(ZenohOptions(mode="router", listen=tuple(listen)))
        router.__enter__()
        sim_opts = ZenohOptions(mode="peer", connect=(endpoint,))
    procs: list[subprocess.Popen] = []
    rec_thread = None
    rec_stop = threading.Event()
    rec_box: dict = {}
    try:
        with session(sim_opts) as sess:
            if s.record is not None:
                rec_thread = _start_recorder(s, sess, rec_stop, rec_box)
            env = dict(os.environ)
            env.setdefault("PYTHONUNBUFFERED", "1")
            for robot in s.scenario.robot_names():
                out = agent_output(robot) if agent_output else None
                procs.append(
                    subprocess.Popen(
                        agent_command(s, robot, endpoint, scenario_file), env=env, stdin=subprocess.DEVNULL, stdout=out, stderr=out
                    )
                )
            if on_agents is not None:
                on_agents(procs)
            sim = Simulator(
                sess,
                SimulatorSettings(
                    scenario=s.scenario,
                    controller=s.controller,
                    swarm=s.swarm,
                    clock=s.clock,
                    tick_timeout=s.tick_timeout,
                    wait_agents=s.wait_agents,
                ),
            )
            watcher = threading.Thread(target=_watch_agents, args=(procs, stop), daemon=True)
            watcher.start()
            result = sim.run(stop, on_step=progress)
            _terminate(procs)  # the agents' last zero twists are still recorded
            if rec_thread is not None:
                rec_stop.set()
                rec_thread.join()
                result.recording = rec_box.get("sink"), rec_box.get("recorder")
            return result
    finally:
        _terminate(procs)
        if rec_thread is not None and rec_thread.is_alive():
            rec_stop.set()
            rec_thread.join()
        if router is not None:
            router.__exit__(None, None, None)


def run_manifest(s: LaunchSettings) -> dict[str, str]:
    """What a recording needs to say about its run."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        ver = version("bayesian-rendezvous-swarm")
    except PackageNotFoundError:
        ver = "unknown"
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    from schemas.keys import Keys

    keys = Keys(s.swarm)
    return {
        "project_version": ver,
        "git_commit": commit or "unavailable",
        "scenario_toml": encode_scenario(s.scenario),
        "seed": str(s.scenario.seed),
        "noise": repr(s.scenario.noise_model().covariance),
        "controllers": s.controller,
        "clock": s.clock,
        "robots": ",".join(s.scenario.robot_names()),
        "key_map": "; ".join(f"{k}={keys.robot('ROBOT', k) if k != 'clock' else keys.clock()}" for k in ("pose", "obs", "odom", "cmd_vel", "belief", "clock")),
    }


def _start_recorder(s: LaunchSettings, sess, stop: threading.Event, box: dict) -> threading.Thread:
    from .recorder import Recorder, RecorderSettings

    rec = Recorder(sess, RecorderSettings(out=Path(s.record), swarm=s.swarm, manifest=run_manifest(s)))  # type: ignore[arg-type]
    box["recorder"] = rec

    def run() -> None:
        box["sink"] = rec.run(stop)

    t = threading.Thread(target=run, name="recorder", daemon=True)
    t.start()
    rec.ready.wait(10)
    return t


def _watch_agents(procs: list[subprocess.Popen], stop: threading.Event) -> None:
    """Report an agent that dies on its own (the simulator carries on without it)."""
    reported: set[int] = set()
    while not stop.is_set():
        for p in procs:
            rc = p.poll()
            if rc is not None and p.pid not in reported:
                reported.add(p.pid)
                if rc != 0:
                    log.warning("agent process %d exited with status %d", p.pid, rc)
        if len(reported) == len(procs):
            return
        time.sleep(0.2)


def _terminate(procs: list[subprocess.Popen], grace: float = 5.0, own_exit: float = 3.0) -> None:
    # after a lockstep run the agents leave on the stop tick: give them a moment, so a SIGTERM
    # does not land in an interpreter that is already shutting down (and has its default handlers back)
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


def summarize(res: SimResult) -> dict[str, float]:
    r = res.rmse
    below = np.flatnonzero(r < 0.2)
    return {
        "final_rmse": float(r[-1]),
        "initial_rmse": float(r[0]),
        "t_below_0.2m": float(res.times[below[0]]) if below.size else float("nan"),
        "sim_seconds": float(res.times[-1]),
        "wall_seconds": res.wall_seconds,
    }
