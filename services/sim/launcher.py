"""``swarm sim``: the main job. An embedded Zenoh router, the simulator, and one agent *process* per robot
(or, with ``agents_per_process`` K > 1, one agent host process per K robots: :mod:`agents.host`).

The agents are fresh interpreters (``python -m services.cli agent ...``), never forks: a forked
child of a process with an open Zenoh session inherits a dead session. Everything the launcher
starts (router, session, recorder, agent processes, simulator) is entered on one ``ExitStack``,
so every exit path stops it, in reverse order. If the launcher itself is killed (SIGKILL), its
agents end too: each holds the read end of the launcher's lifeline pipe and, on Linux,
``PR_SET_PDEATHSIG`` (:func:`services.config.runtime.die_with_parent`).

Each run's agents read their scenario from a private file of the run (never from the output
folder, which another run may be rewriting), and the output folder is locked for the run.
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
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np

from agents.core.world import CONVERGED_RMSE, time_below
from agents.settings import host_groups as agent_groups
from services.config.paths import OutputLock, writable_dir, writable_file
from services.config.runtime import PARENT_FD_ENV, free_tcp_port, lifeline, session
from services.config.scenario import Scenario, encode_scenario
from services.config.zenoh_config import ZenohOptions
from services.sim.simulator import SimResult, Simulator, SimulatorSettings

log = logging.getLogger("swarm.sim")


@dataclass
class LaunchSettings:
    scenario: Scenario
    controller: str = "bayesian"
    clock: str = "lockstep"
    swarm: str = "demo"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    agent_mode: str = "auto"  # peer | client | auto: see agent_mode_for
    out: Path = Path("out/sim")
    tick_timeout: float = SimulatorSettings.tick_timeout
    wait_agents: float = SimulatorSettings.wait_agents
    log_level: str = "warning"
    status_every: float = 10.0
    record: Path | None = None
    agent_extra: list[str] = field(default_factory=list)
    force: bool = False  # share an output folder another run holds
    orphan_timeout: float = 30.0
    view: str | None = None  # swarm sim --view HOST:PORT: the browser viewer (services/view) on the launcher's session
    agents_per_process: int = 1  # K > 1: one agent host process per K robots (r0..rK-1, rK..r2K-1, ...)

    def __post_init__(self) -> None:
        if self.agent_mode not in ("auto", "peer", "client"):
            raise ValueError(f"agent mode must be auto, peer or client, not {self.agent_mode!r}")
        if int(self.agents_per_process) < 1:
            raise ValueError(f"agents per process must be >= 1, not {self.agents_per_process}")


def fresh_swarm_name() -> str:
    """A swarm name of its own for a run that starts its own router (unique on this machine while it runs)."""
    return f"sim-{os.getpid()}"


def check_settings(s: LaunchSettings) -> None:
    """Everything that can be refused before anything starts (PathError / ValueError, one line each)."""
    if s.connect and s.listen:
        raise ValueError("--listen sets where the embedded router listens; with --connect no router is started: give one or the other")
    if s.record is not None:
        writable_file(s.record, "recording")
    writable_dir(s.out)
    with OutputLock(s.out, force=s.force):  # refused now rather than once the run has begun (held again by launch)
        pass


@dataclass
class LaunchResult(SimResult):
    """The simulator's result, and the recorder's report when the run was recorded."""

    recording: str | None = None
    recording_failed: bool = False
    report: str | None = None

    @property
    def complete(self) -> bool:
        return super().complete and not self.recording_failed

    def faults(self) -> list[str]:
        return super().faults() + (["the recording failed"] if self.recording_failed else [])


PEER_AGENT_PROCESSES = 16  # up to this many agent processes are peers of the simulator; more are the router's clients


def agent_mode_for(s: LaunchSettings, processes: int) -> str:
    """The agents' Zenoh mode: ``s.agent_mode``, or for "auto" peers up to :data:`PEER_AGENT_PROCESSES` processes and
    clients beyond. Peers link to the simulator directly (one hop less than through the router: lockstep 8-15 %
    faster with agent hosts on bench/agent_host.py's swarm, an A/B of the two modes interleaved, 2 rounds) but also to each other through gossip, N^2 links whose
    set-up timed out past ~100 processes (agents never came up); a client keeps its one link to the router."""
    if s.agent_mode != "auto":
        return s.agent_mode
    return "peer" if processes <= PEER_AGENT_PROCESSES else "client"


def agent_command(s: LaunchSettings, robot: str | list[str], endpoint: str | tuple[str, ...], scenario_file: Path, mode: str = "peer") -> list[str]:
    """One agent process: ``--robot R`` for one robot (as deployed on a robot), ``--robots R0,R1,...`` for a host."""
    robots = [robot] if isinstance(robot, str) else list(robot)
    who = ["--robot", robots[0]] if len(robots) == 1 else ["--robots", ",".join(robots)]
    return [
        sys.executable, "-m", "services.cli", "agent",
        *who,
        "--scenario", str(scenario_file),
        "--controller", s.controller,
        "--clock", s.clock,
        "--swarm", s.swarm,
        "--mode", mode,
        *(a for e in ((endpoint,) if isinstance(endpoint, str) else endpoint) for a in ("--connect", e)),  # every router given
        "--log-level", s.log_level,
        "--status-every", str(s.status_every),
        "--orphan-timeout", str(s.orphan_timeout),
        *s.agent_extra,
    ]  # fmt: skip


class AgentProcesses:
    """The agent processes of a run (or any group of a run's processes, named by ``what``); a context
    manager that terminates every one of them on exit. ``commands``: process name (its robot, or its
    robots ``r0-r2`` for a host) -> command line."""

    def __init__(self, commands: dict[str, list[str]], output=None, what: str = "agent process") -> None:
        self.what = what
        # the lifeline: the children hold its read end; this process alone holds the write end
        read_end, self._lifeline = lifeline()
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        env[PARENT_FD_ENV] = str(read_end)
        self.procs: list[subprocess.Popen] = []
        self.robots: dict[int, str] = {}
        self.all_exited = threading.Event()
        self._ending = threading.Event()  # set once the run is over: exits are expected from then on
        try:
            for robot, cmd in commands.items():
                out: IO | None = output(robot) if output else None
                proc = subprocess.Popen(cmd, env=env, stdin=subprocess.DEVNULL, stdout=out, stderr=out, pass_fds=(read_end,))
                self.procs.append(proc)
                self.robots[proc.pid] = robot
        except BaseException:
            self.terminate(own_exit=0.0)
            os.close(self._lifeline)
            self._lifeline = None
            raise
        finally:
            os.close(read_end)

    def __enter__(self) -> "AgentProcesses":
        return self

    def __exit__(self, *exc: object) -> None:
        self.terminate()
        if self._lifeline is not None:
            os.close(self._lifeline)
            self._lifeline = None

    def watch(self, stop: threading.Event) -> None:
        """Report, from a thread, an agent that dies on its own (the simulator carries on without it)."""
        threading.Thread(target=self._watch, args=(stop,), name="agent-watch", daemon=True).start()

    def _watch(self, stop: threading.Event) -> None:
        reported: set[int] = set()
        while not stop.is_set() and not self._ending.is_set() and len(reported) < len(self.procs):
            for p in self.procs:
                rc = p.poll()
                if rc is not None and p.pid not in reported:
                    reported.add(p.pid)
                    log.warning("%s %d (%s) exited with status %d during the run", self.what, p.pid, self.robots[p.pid], rc)
            stop.wait(0.2)
        if len(reported) == len(self.procs):
            self.all_exited.set()  # none can come back: the simulator need not wait for them

    def terminate(self, grace: float = 5.0, own_exit: float = 3.0) -> None:
        self._ending.set()
        procs = self.procs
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


class RecorderThread:
    """``swarm sim --record`` (and ``swarm lab --record``): the recorder on the launcher's session, in a thread; stopped and joined on exit."""

    def __init__(self, sess, out: Path, swarm: str, manifest: dict[str, str]) -> None:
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
        from services.record.recorder import format_stats

        self.__exit__()
        if self.sink is None:
            return f"recording {self.recorder.s.out} failed: see the log"
        return format_stats(self.sink, self.recorder.rejections)


def launch(s: LaunchSettings, stop: threading.Event, progress=None, on_agents=None, agent_output=None, finish=None) -> LaunchResult:
    """Run the whole swarm; returns the simulator's result. Agents are terminated at the end.

    progress(step, t, poses): after each step. on_agents(procs): once the agent processes are started.
    agent_output(name) -> file object for that agent process's stderr and stdout (default: inherited); the name is
    its robot, or with ``agents_per_process`` > 1 its robots' (:func:`agents.settings.host_groups`: ``r0-r2``).
    finish(result) -> text: writes the run's files while the output folder is still locked; kept in ``result.report``.
    """
    check_settings(s)
    with ExitStack() as stack:
        stack.enter_context(OutputLock(s.out, force=s.force))
        text = encode_scenario(s.scenario)
        (s.out / "scenario.toml").write_text(text)  # for the user; the agents read the run's private copy
        private = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="swarm-sim-")))
        scenario_file = private / "scenario.toml"
        scenario_file.write_text(text)
        if s.connect:
            endpoint = s.connect[0]
            sim_opts = ZenohOptions(mode="peer", connect=tuple(s.connect))
        else:
            listen = list(s.listen) or [f"tcp/127.0.0.1:{free_tcp_port()}"]
            endpoint = listen[0]
            stack.enter_context(session(ZenohOptions(mode="router", listen=tuple(listen))))
            sim_opts = ZenohOptions(mode="peer", connect=(endpoint,))
        sess = stack.enter_context(session(sim_opts))
        sim_settings = SimulatorSettings(
            scenario=s.scenario, controller=s.controller, swarm=s.swarm, clock=s.clock, tick_timeout=s.tick_timeout, wait_agents=s.wait_agents
        )
        # first the simulator: it refuses a swarm another simulator runs before anything is written or started
        sim = stack.enter_context(Simulator(sess, sim_settings))
        recorder = stack.enter_context(RecorderThread(sess, s.record, s.swarm, run_manifest(s))) if s.record is not None else None
        if s.view is not None:  # swarm sim --view: the viewer beside the run, its URL printed; stopped with the stack
            from services.view.server import open_viewer

            stack.enter_context(open_viewer(sess, s.swarm, s.view))
        groups = agent_groups(s.scenario.robot_names(), s.agents_per_process)
        mode = agent_mode_for(s, len(groups))
        routers = tuple(s.connect) if s.connect else (endpoint,)
        commands = {name: agent_command(s, robots, routers, scenario_file, mode) for name, robots in groups.items()}
        agents = stack.enter_context(AgentProcesses(commands, agent_output))
        if on_agents is not None:
            on_agents(agents.procs)
        agents.watch(stop)
        result = sim.run(stop, on_step=progress, agents_gone=agents.all_exited)
        agents.terminate()  # before the recorder stops: the agents' last zero twists are still recorded
        recording = recorder.finish() if recorder is not None else None
        out = LaunchResult(**vars(result), recording=recording, recording_failed=recorder is not None and recorder.sink is None)
        if finish is not None:
            out.report = finish(out)
    return out


def run_manifest(s: LaunchSettings) -> dict[str, str]:
    """What a recording needs to say about its run."""
    return manifest(s.scenario, s.controller, s.clock, s.swarm)


def manifest(scenario: Scenario, controller: str, clock: str, swarm: str) -> dict[str, str]:
    """A recording's run manifest: version, commit, scenario, seed, noise, controllers, clock, robots and keys."""
    from importlib.metadata import PackageNotFoundError, version

    from schemas.keys import Keys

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


def report(s: LaunchSettings, res: LaunchResult) -> str:
    """Write ``rmse.csv``, ``rmse.png`` and ``trajectories.png`` into ``s.out``; the run's summary as text."""
    from services.offline.plots import plot_rmse, plot_trajectories
    from services.offline.results import write_rmse_csv

    out, c, scn = s.out, s.controller, s.scenario
    rmse = res.rmse
    write_rmse_csv(out / "rmse.csv", res.times, {c: rmse[None]})
    plot_trajectories({c: res.poses}, out / "trajectories.png", scn.world.arena, title=f"swarm sim: {c}, seed {scn.seed}")
    plot_rmse(res.times, {c: rmse[None]}, out / "rmse.png", title=f"swarm sim: {c}")
    conv = time_below(rmse, res.times)
    st = res.stats
    lines = [
        f"simulated {res.times[-1]:.1f} s in {res.wall_seconds:.1f} s wall; RMSE {rmse[0]:.3f} -> {rmse[-1]:.3f} m; "
        f"below {CONVERGED_RMSE:g} m " + ("never" if not np.isfinite(conv) else f"at {conv:.1f} s"),
        f"twists {st['twists']}, missing {st['missing_twists']}, stale {st['stale_twists']}, deadman stops {st['deadman_stops']}; "
        f"rejected payloads {res.rejections or 0}; agents dropped {res.dropped_agents or 'none'}",
        f"wrote {out / 'rmse.csv'}, {out / 'rmse.png'}, {out / 'trajectories.png'}, {out / 'scenario.toml'}",
    ]
    for o in res.outages:
        lines.append(f"outage at step {o['step']:.0f}: no route for {o['outage']:.1f} s, resumed after {o['resume']:.1f} s")
    if res.recording is not None:
        lines.append(res.recording)
    faults = res.faults()
    lines.append("run complete" if not faults else "run INCOMPLETE: " + "; ".join(faults))
    return "\n".join(lines)
