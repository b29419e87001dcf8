"""The Monte Carlo experiment engine: R runs of every selected controller, vectorised.

Runs are processed in blocks of ``block_runs`` worlds; one block is one batch through the same
:class:`agents.core.agent_step.AgentCore` a robot process uses (batch = runs x robots). Blocks
are independent tasks, run by an :class:`~services.offline.executor.Executor`: worker processes on
this machine (``swarm experiment``) or Dask distributed (``swarm experiment --scheduler``, ``swarm sweep``).

Determinism: every block draws from the generators of :mod:`agents.core.seeding`: the initial
poses and observation phases are shared by every controller (so the controllers are compared on
the same worlds), the sensing noise and the filters have streams of their own. The numbers depend on the seed, the
scenario and ``block_runs`` only, not on the executor, the number of worker processes, the order in which blocks
finish or on which other controllers run beside.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from agents.core import plugins
from agents.core.agent_step import AgentCore
from agents.core.belief import Observations
from agents.core.seeding import agent_generator, batch_agent_generator, world_generators
from agents.core.world import CONVERGED_RMSE, World, pairwise_rmse, time_below
from agents.neighbors import Neighbors
from services.config.scenario import Scenario
from services.offline.executor import Executor, ProcessPoolExecutor

DEFAULT_BLOCK_RUNS = 25
SUMMARY_TIMES = (10.0, 20.0, 30.0, 60.0)
MAX_CURVE_BYTES = 4e9  # the (runs, steps) RMSE curves of every controller are kept in memory


def block_generators(seed: int, block: int, controller: str) -> tuple[np.random.Generator, np.random.Generator, np.random.Generator]:
    """(world init, sensing noise, agent filters) generators of one block and controller (see :mod:`agents.core.seeding`)."""
    init, noise = world_generators(seed, block, controller)
    return init, noise, batch_agent_generator(seed, block, controller)


@dataclass
class BlockResult:
    """rmse: (runs, T + 1) [m]; trajectory: (T + 1, N, 3) of the block's first run, or None."""

    block: int
    controller: str
    rmse: NDArray
    trajectory: NDArray | None
    seconds: float


def run_block(scn: Scenario, block: int, n_runs: int, controller: str, keep_trajectory: bool) -> BlockResult:
    """Simulate ``n_runs`` worlds of one block with one controller for the scenario's duration."""
    t0 = time.perf_counter()
    rng_init, rng_world, rng_agent = block_generators(scn.seed, block, controller)
    wcfg = scn.world_config()
    world = World(wcfg, n_runs, rng_init)
    n = wcfg.n_robots
    slot_valid = np.tile(world.slot_valid, (n_runs, 1))
    distance = None
    if scn.agent.law == "formation":
        distance = np.tile(scn.formation_distances(world.slot_neighbor), (n_runs, 1))
    agents = AgentCore(scn.agent_config(controller), slot_valid, distance)
    steps = scn.steps
    rmse = np.empty((n_runs, steps + 1))
    rmse[:, 0] = pairwise_rmse(world.pose)
    traj = np.empty((steps + 1, n, 3)) if keep_trajectory else None
    if traj is not None:
        traj[0] = world.pose[0]
    for k in range(steps):
        obs = world.sense(rng_world)
        out = agents.step(world.t, world.odometry(), obs, rng_agent)
        world.step(out.u, out.omega)
        rmse[:, k + 1] = pairwise_rmse(world.pose)
        if traj is not None:
            traj[k + 1] = world.pose[0]
    return BlockResult(block, controller, rmse, traj, time.perf_counter() - t0)


BlockTask = tuple[Scenario, int, int, str, bool]  # run_block's arguments: (scenario, block, runs, controller, keep trajectory)


def run_block_task(task: BlockTask) -> BlockResult:
    """:func:`run_block` of one task tuple: what an executor's workers run (a module-level function, picklable by name)."""
    return run_block(*task)


def controller_order(controllers: list[str]) -> list[str]:
    """The particle filter dominates the cost: its blocks go first, so the workers finish together."""
    return sorted(controllers, key=lambda c: c not in ("bayesian",))


def block_tasks(scn: Scenario, controllers: list[str], block_runs: int = DEFAULT_BLOCK_RUNS, keep_trajectory: bool = True) -> list[BlockTask]:
    """The run blocks of one experiment, the costly controllers' first; block b holds runs
    b * block_runs .. and has seeds of its own, so a block's numbers depend on (scenario, block, controller) only."""
    blocks = [(b, min(block_runs, scn.runs - b * block_runs)) for b in range((scn.runs + block_runs - 1) // block_runs)]
    return [(scn, b, n, c, keep_trajectory and b == 0) for c in controller_order(controllers) for (b, n) in blocks]


def check_experiment(scn: Scenario, controllers: list[str], block_runs: int) -> None:
    """ValueError for what would fail only once the workers run (or not fit in memory)."""
    for c in controllers:
        plugins.check_name(c, "controller")  # UnknownName is a ValueError
    if block_runs < 1:
        raise ValueError(f"block_runs must be >= 1, got {block_runs}")
    scn.world_config()  # fail before starting workers
    curves = scn.runs * len(controllers) * (scn.steps + 1) * 8
    if curves > MAX_CURVE_BYTES:
        raise ValueError(
            f"{scn.runs} runs x {len(controllers)} controllers x {scn.steps + 1} steps need {curves / 1e9:.1f} GB for the RMSE curves "
            f"(at most {MAX_CURVE_BYTES / 1e9:.0f} GB): fewer runs or a shorter duration"
        )


@dataclass
class ExperimentResult:
    """times: (T + 1,) [s]; rmse[c]: (R, T + 1) [m]; trajectory[c]: (T + 1, N, 3) of run 0."""

    scenario: Scenario
    controllers: list[str]
    times: NDArray
    rmse: dict[str, NDArray]
    trajectory: dict[str, NDArray] = field(default_factory=dict)
    wall_seconds: float = 0.0
    cpu_seconds: dict[str, float] = field(default_factory=dict)
    block_runs: int = DEFAULT_BLOCK_RUNS
    jobs: int = 1

    def particle_updates(self) -> int:
        """Particle predictions made by the Bayesian agents: runs x robots x neighbours x particles x steps."""
        if "bayesian" not in self.rmse:
            return 0
        adj = self.scenario.world_config().adjacency
        assert adj is not None
        pairs = int(adj.sum())
        return self.scenario.runs * pairs * self.scenario.agent.particles * self.scenario.steps

    def summary(self) -> list[dict[str, object]]:
        """Per controller: mean RMSE at 10/20/30/60 s, time the mean curve first drops below 0.2 m,
        median over runs of that time, and the fraction of runs below 0.2 m at the end."""
        rows: list[dict[str, object]] = []
        for c in self.controllers:
            r = self.rmse[c]
            mean = r.mean(axis=0)
            row: dict[str, object] = {"controller": c, "runs": r.shape[0]}
            for ts in SUMMARY_TIMES:
                k = int(round(ts / self.scenario.world.dt))
                row[f"rmse_{ts:g}s"] = float(mean[k]) if k < mean.size else float("nan")
            row["t_mean_below_0.2m"] = time_below(mean, self.times)
            per_run = np.array([time_below(x, self.times) for x in r])
            reached = np.isfinite(per_run)
            row["median_t_below_0.2m"] = float(np.median(per_run[reached])) if reached.mean() >= 0.5 else float("nan")
            row["frac_below_0.2m_at_end"] = float((r[:, -1] < CONVERGED_RMSE).mean())
            rows.append(row)
        return rows


def assemble(
    scn: Scenario, controllers: list[str], results: list[BlockResult], wall: float = 0.0,
    block_runs: int = DEFAULT_BLOCK_RUNS, workers: int = 1,
) -> ExperimentResult:  # fmt: skip
    """One experiment's result from its blocks, in any order: each controller's runs in block order."""
    results = sorted(results, key=lambda r: (r.controller, r.block))
    rmse = {c: np.concatenate([r.rmse for r in results if r.controller == c]) for c in controllers}
    traj = {r.controller: r.trajectory for r in results if r.trajectory is not None}
    traj = {c: traj[c] for c in controllers if c in traj}
    cpu = {c: sum(r.seconds for r in results if r.controller == c) for c in controllers}
    times = np.arange(scn.steps + 1) * scn.world.dt
    return ExperimentResult(scn, controllers, times, rmse, traj, wall, cpu, block_runs, workers)  # type: ignore[arg-type]


def run_experiment(
    scn: Scenario,
    controllers: list[str] | None = None,
    jobs: int | None = None,
    block_runs: int = DEFAULT_BLOCK_RUNS,
    progress: Callable[[int, int], None] | None = None,
    keep_trajectory: bool = True,
    executor: Executor | None = None,
) -> ExperimentResult:
    """Run ``scn.runs`` runs of each controller; ``progress(done_runs, total_runs)`` after each block.

    The blocks run on ``executor`` (left open: the caller owns it), or on a
    :class:`~services.offline.executor.ProcessPoolExecutor` of ``jobs`` processes (default one per core)
    opened and closed here. Same numbers on either, in whatever order the blocks finish."""
    controllers = list(controllers or scn.controllers)
    check_experiment(scn, controllers, block_runs)
    tasks = block_tasks(scn, controllers, block_runs, keep_trajectory)
    total = scn.runs * len(controllers)
    own = executor is None
    ex: Executor = ProcessPoolExecutor(jobs) if executor is None else executor
    done = 0
    results: list[BlockResult] = []
    t0 = time.perf_counter()
    try:
        for i, res in ex.map_unordered(run_block_task, tasks):
            results.append(res)
            done += tasks[i][2]
            if progress:
                progress(done, total)
    finally:
        if own:
            ex.close()
    wall = time.perf_counter() - t0
    return assemble(scn, controllers, results, wall, block_runs, ex.workers)


@dataclass
class RobotAgent:
    """One robot's agent as its own process has it: core (a batch of one, one slot per neighbour of its own),
    generator (its random stream), and slot_of (K,): its slot of the neighbour in the world's slot k (-1: padding)."""

    robot: str
    core: AgentCore
    generator: np.random.Generator
    slot_of: NDArray[np.intp]


def robot_agents(scn: Scenario, controller: str, world: World, block: int = 0) -> list[RobotAgent]:
    """Every robot's agent of ``world`` (one world of ``scn``), built as its agent process builds it:
    :meth:`Scenario.agent_wiring` (neighbours in the graph's order, formation distances [m] by name,
    stream index) and :class:`agents.neighbors.Neighbors` (the core sized to those neighbours), with the
    stream of ``block`` (:mod:`agents.core.seeding`)."""
    names = scn.robot_names()
    cfg = scn.agent_config(controller)
    agents: list[RobotAgent] = []
    for i, robot in enumerate(names):
        neighbors, distance, index = scn.agent_wiring(robot)
        nb = Neighbors(robot, cfg, neighbors, distance)
        # the simulator names each reading's neighbour by the world's slot table and the agent looks the name
        # up in its own slots: the same lookup, done once
        own = np.array([nb.slots.get(names[j], -1) for j in world.slot_neighbor[i]], np.intp)
        slot_of = np.where(world.slot_valid[i], own, -1)
        agents.append(RobotAgent(robot, nb.core, agent_generator(scn.seed, block, controller, index), slot_of))
    return agents


def run_single(scn: Scenario, controller: str, block: int = 0, steps: int | None = None) -> NDArray:
    """One world, one :class:`AgentCore` of batch 1 per robot, each with its own generator.

    This is exactly what a lockstep run over the bus computes (simulator + one agent process per
    robot, or agent hosts of several); it is the reference the distributed run must reproduce.
    Each robot's core is its agent process's (:func:`robot_agents`): one slot per neighbour of its
    own. The width matters: what a core draws from its generator depends on it, so padding every
    robot to the world's widest (as :func:`run_block`'s batch does) would depart from the bus run
    on a graph whose robots have different neighbour counts; on a graph whose robots have as many
    neighbours each the two are the same. ``block`` selects the world and agent streams; ``steps``
    defaults to the scenario's. Returns poses (T + 1, N, 3) [m, m, rad].
    """
    rng_init, rng_world = world_generators(scn.seed, block, controller)
    world = World(scn.world_config(), 1, rng_init)
    agents = robot_agents(scn, controller, world, block)
    n = len(agents)
    steps = scn.steps if steps is None else steps
    poses = np.empty((steps + 1, n, 3))
    poses[0] = world.pose[0]
    for k in range(steps):
        obs = world.sense(rng_world)
        odom = world.odometry()
        u, w = np.zeros(n), np.zeros(n)
        for i, a in enumerate(agents):
            mine = obs.agent == i
            slots = a.slot_of[obs.slot[mine]]
            if (slots < 0).any():
                raise RuntimeError(f"robot {a.robot} observed a robot that is not its neighbour")
            sub = Observations(np.zeros(slots.size, np.intp), slots, obs.z[mine])
            out = a.core.step(world.t, odom[i : i + 1], sub, a.generator)
            u[i], w[i] = out.u[0], out.omega[0]
        world.step(u, w)
        poses[k + 1] = world.pose[0]
    return poses


def format_summary(rows: list[dict[str, object]]) -> str:
    """The summary table printed at the end of ``swarm experiment``."""
    w = max([10, *(len(str(r["controller"])) for r in rows)])  # a plugin's name may be longer than the built-ins'
    head = f"{'controller':{w}s} {'10 s':>7s} {'20 s':>7s} {'30 s':>7s} {'60 s':>7s}   {'t(mean<0.2m)':>12s} {'runs<0.2m@end':>13s}"
    lines = ["mean RMSE [m]", head]
    for r in rows:
        t = r["t_mean_below_0.2m"]
        t_txt = "never" if not np.isfinite(t) else f"{t:.1f} s"  # type: ignore[arg-type]
        lines.append(
            f"{r['controller']!s:{w}s} {r['rmse_10s']:7.3f} {r['rmse_20s']:7.3f} {r['rmse_30s']:7.3f} {r['rmse_60s']:7.3f}"
            f"   {t_txt:>12s} {100 * r['frac_below_0.2m_at_end']:12.1f}%"  # type: ignore[operator]
        )
    return "\n".join(lines)


def write_outputs(res: ExperimentResult, out: Path, trajectories: bool = False) -> list[Path]:
    """scenario.toml, rmse.csv, summary.csv, rmse.png and (``trajectories``) run 0's paths; the paths written."""
    from services.config.scenario import encode_scenario
    from services.offline.plots import plot_rmse, plot_trajectories
    from services.offline.results import write_rmse_csv, write_rows_csv

    scn = res.scenario
    (out / "scenario.toml").write_text(encode_scenario(scn))
    write_rmse_csv(out / "rmse.csv", res.times, {c: res.rmse[c] for c in res.controllers})
    write_rows_csv(out / "summary.csv", res.summary())
    plot_rmse(res.times, res.rmse, out / "rmse.png", title=scn.description or scn.name)
    written = [out / n for n in ("scenario.toml", "rmse.csv", "summary.csv", "rmse.png")]
    if trajectories:
        plot_trajectories(res.trajectory, out / "trajectories.png", scn.world.arena, title=f"{scn.name}: run 0")
        written.append(out / "trajectories.png")
    return written
