"""``swarm sim``: the main job. An embedded Zenoh router, the simulator, and one agent *process* per robot
(or, with ``agents_per_process`` K > 1, one agent process per K robots: :mod:`agents.runtime`).

What a run of processes is (the output lock, the private scenario file, the router or ``connect``, the
launcher's session, recorder, viewer, child processes that die with the launcher) is the
:class:`~services.launch.context.RunContext`'s; this module says what ``swarm sim``'s process groups
are: the simulator on the launcher's own session, and the agent processes.
"""

from __future__ import annotations

import logging
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agents.core.world import CONVERGED_RMSE, time_below
from agents.settings import AgentSettings
from agents.settings import host_groups as agent_groups
from services.config.settings import default
from services.config.scenario import Scenario, encode_scenario
from services.launch.context import RunContext, check_run, cli, manifest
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
    status_every: float = default(AgentSettings, "status_every")  # [s] of the agents' status lines
    record: Path | None = None
    agent_extra: list[str] = field(default_factory=list)
    force: bool = False  # share an output folder another run holds
    orphan_timeout: float = default(AgentSettings, "orphan_timeout")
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
    check_run(s.out, s.force, s.connect, s.listen, s.record)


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
    """One agent process: ``--robot R`` for one robot (as deployed on a robot), ``--robots R0,R1,...`` for several."""
    robots = [robot] if isinstance(robot, str) else list(robot)
    who = ["--robot", robots[0]] if len(robots) == 1 else ["--robots", ",".join(robots)]
    return cli(
        "agent",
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
    )  # fmt: skip


def launch(s: LaunchSettings, stop: threading.Event, progress=None, on_agents=None, agent_output=None, finish=None) -> LaunchResult:
    """Run the whole swarm; returns the simulator's result. Agents are terminated at the end.

    progress(step, t, poses): after each step. on_agents(procs): once the agent processes are started.
    agent_output(name) -> file object for that agent process's stderr and stdout (default: inherited); the name is
    its robot, or with ``agents_per_process`` > 1 its robots' (:func:`agents.settings.host_groups`: ``r0-r2``).
    finish(result) -> text: writes the run's files while the output folder is still locked; kept in ``result.report``.
    """
    check_settings(s)
    with RunContext(s.out, s.force, s.connect, s.listen, prefix="swarm-sim-") as run:
        text = encode_scenario(s.scenario)
        (s.out / "scenario.toml").write_text(text)  # for the user; the agents read the run's private copy
        scenario_file = run.file("scenario.toml", text)
        sim_settings = SimulatorSettings(
            scenario=s.scenario, controller=s.controller, swarm=s.swarm, clock=s.clock, tick_timeout=s.tick_timeout, wait_agents=s.wait_agents
        )
        # first the simulator: it refuses a swarm another simulator runs before anything is written or started
        sim = run.enter(Simulator(run.session, sim_settings))
        if s.record is not None:
            run.record(s.record, s.swarm, run_manifest(s))
        if s.view is not None:  # swarm sim --view: the viewer beside the run, its URL printed; stopped with the run
            run.view(s.swarm, s.view)
        groups = agent_groups(s.scenario.robot_names(), s.agents_per_process)
        mode = agent_mode_for(s, len(groups))
        commands = {name: agent_command(s, robots, run.routers, scenario_file, mode) for name, robots in groups.items()}
        agents = run.start(commands, agent_output)
        if on_agents is not None:
            on_agents(agents.procs)
        agents.watch(stop)
        result = sim.run(stop, on_step=progress, agents_gone=agents.all_exited, history_dir=s.out)  # the poses wait on the output folder's disk
        agents.terminate()  # before the recorder stops: the agents' last zero twists are still recorded
        recording, failed = run.finish_recording()
        out = LaunchResult(**vars(result), recording=recording, recording_failed=failed)
        if finish is not None:
            out.report = finish(out)
    return out


def run_manifest(s: LaunchSettings) -> dict[str, str]:
    """What a recording needs to say about its run."""
    return manifest(s.scenario, s.controller, s.clock, s.swarm)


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
