"""Scenario files: one TOML file describes a run (world, noise, agents) for every command.

Decoded into msgspec Structs with ``forbid_unknown_fields=True``: a misspelt key or an invalid
value fails with a message naming it (``scenario error: Object contains unknown field `robts` -
at `$.world` ``). New fields get defaults; field types never change.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal

import msgspec
import numpy as np

from agents.core import plugins
from agents.core.agent_step import AgentConfig
from agents.core.control_laws import Gains, square_offsets
from agents.core.graphs import GRAPH_KINDS, GraphError, make_graph
from agents.core.kinematics import DEFAULT_DT, KHEPERA3_AXLE, KHEPERA3_MAX_WHEEL_SPEED, Saturation
from agents.core.particle_belief import DEFAULT_PARTICLES, DEFAULT_RESAMPLE_THRESHOLD, DEFAULT_WALK_SIGMA
from agents.core.range_bearing import PAPER_MEASURED_COVARIANCE, RangeBearingNoise
from agents.core.resampling import SCHEMES
from agents.core.seeding import robot_index_from_name
from schemas.keys import check_name
from agents.core.world import WorldConfig

Positive = Annotated[float, msgspec.Meta(gt=0)]
NonNegative = Annotated[float, msgspec.Meta(ge=0)]
Probability = Annotated[float, msgspec.Meta(ge=0, lt=1)]

# A scenario file's words for the actuator limits, and the core's saturation mode each one means.
SATURATIONS = {"khepera3": "wheels", "forward": "forward", "none": "none"}
# The enumerations a file may use are the core's own tables: one list of names, in the core.
# a controller or law is any installed one (the built-ins, or a plugin's: agents.core.plugins), checked by check_scenario
Controller = Annotated[str, msgspec.Meta(min_length=1, max_length=128, description="an installed controller: basic, motion, bayesian, ukf, or a plugin's")]
Law = Annotated[str, msgspec.Meta(min_length=1, max_length=128, description="an installed law: rendezvous, formation, pursuit, or a plugin's")]
GraphKind = Literal[GRAPH_KINDS]  # type: ignore[valid-type]
Resampling = Literal[tuple(SCHEMES)]  # type: ignore[valid-type]
SaturationName = Literal[tuple(SATURATIONS)]  # type: ignore[valid-type]


MAX_STEPS = 10_000_000  # a run's trajectory (steps x robots x 3 floats) must fit in memory: 0.96 GB for 4 robots


class ScenarioError(ValueError):
    """A scenario that cannot be run, with the offending key in the message."""


class _Base(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    pass


class WorldSection(_Base):
    """The simulated world. Units: m, s, Hz, rad."""

    robots: Annotated[int, msgspec.Meta(ge=2, le=10_000)] = 4
    dt: Positive = DEFAULT_DT
    arena: Positive = 3.0
    obs_rate: Positive = 0.5
    max_range: Positive | None = None
    drop_prob: Probability = 0.0
    diameter: NonNegative = 0.0
    # "khepera3": wheel speeds <= 0.3 m/s (speed-regulated Khepera III); "forward": clip u and omega;
    # "none": the unbounded kinematic point of Eq. 8.
    saturation: SaturationName = "khepera3"
    max_speed: Positive = KHEPERA3_MAX_WHEEL_SPEED
    max_turn_rate: Positive | None = None
    axle: Positive = KHEPERA3_AXLE
    graph: GraphKind = "complete"
    graph_range: Positive | None = None
    edges: list[tuple[int, int]] | None = None
    initial_poses: list[tuple[float, float, float]] | None = None
    # the robots' bus names, in the order of initial_poses and edges (default r0, r1, ...): a lab names its robots
    names: list[str] | None = None


class NoiseSection(_Base):
    """Range-and-bearing noise: ``sigma_range`` [m], ``sigma_bearing`` [rad], or a full ``covariance``
    [[m^2, m rad], [m rad, rad^2]] (overrides the sigmas), or ``measured = true`` for the paper's Fig. 5 matrix."""

    # the defaults are Fig. 6b's, so an empty file, no file and the fig6b profile mean the same noise
    sigma_range: Positive = 0.5
    sigma_bearing: Positive = 0.14
    covariance: tuple[tuple[float, float], tuple[float, float]] | None = None
    measured: bool = False


class AgentSection(_Base):
    """The agents' estimator and control law."""

    law: Law = "rendezvous"
    # the core's defaults (one home: agents/core), so a scenario file and a bare AgentConfig mean the same agent
    k_u: Positive = Gains.k_u
    k_omega: Positive = Gains.k_omega
    particles: Annotated[int, msgspec.Meta(ge=1, le=1_000_000)] = DEFAULT_PARTICLES
    walk_sigma: NonNegative = DEFAULT_WALK_SIGMA
    resample_threshold: Annotated[float, msgspec.Meta(ge=0, le=1)] = DEFAULT_RESAMPLE_THRESHOLD
    resampling: Resampling = "systematic"
    # stop-and-go [s] (Remark 2); "default": 2 s for basic, none for the others; "none": never stop
    max_obs_age: Positive | Literal["default", "none"] = "default"
    formation_diagonal: Positive = 0.6
    pursuit_beta: float = 0.5


class Scenario(_Base):
    """A whole run: ``swarm experiment --scenario FILE.toml`` and the simulator read this."""

    name: str = "custom"
    description: str = ""
    seed: Annotated[int, msgspec.Meta(ge=0)] = 0
    runs: Annotated[int, msgspec.Meta(ge=1)] = 1000
    duration: Positive = 60.0
    controllers: list[Controller] = msgspec.field(
        default_factory=lambda: ["basic", "motion", "bayesian"]
    )
    world: WorldSection = msgspec.field(default_factory=WorldSection)
    noise: NoiseSection = msgspec.field(default_factory=NoiseSection)
    agent: AgentSection = msgspec.field(default_factory=AgentSection)

    # --- derived configuration for the core -------------------------------------------------

    def robot_names(self) -> list[str]:
        """Bus names of the robots: ``world.names``, or r0, r1, ..."""
        if self.world.names is not None:
            return list(self.world.names)
        return [f"r{i}" for i in range(self.world.robots)]

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.world.dt))

    def with_diagonal_noise(self, sigma_range: float | None = None, sigma_bearing: float | None = None) -> "Scenario":
        """This scenario with a diagonal noise model: the given sigmas [m], [rad], the others kept
        (a board's noise given on the command line replaces a file's covariance or measured matrix)."""
        n = self.noise
        noise = msgspec.structs.replace(
            n,
            sigma_range=n.sigma_range if sigma_range is None else sigma_range,
            sigma_bearing=n.sigma_bearing if sigma_bearing is None else sigma_bearing,
            covariance=None,
            measured=False,
        )
        return msgspec.structs.replace(self, noise=noise)

    def noise_model(self) -> RangeBearingNoise:
        n = self.noise
        try:
            if n.measured:
                return RangeBearingNoise.full(PAPER_MEASURED_COVARIANCE)
            if n.covariance is not None:
                return RangeBearingNoise.full(n.covariance)
            return RangeBearingNoise.diagonal(n.sigma_range, n.sigma_bearing)
        except ValueError as exc:
            raise ScenarioError(f"noise: {exc}") from None

    def adjacency(self, initial_xy: np.ndarray | None = None) -> np.ndarray:
        w = self.world
        # name the file's keys before the core checks the rest
        if w.graph == "edges" and not w.edges:
            raise ScenarioError("world.edges: graph = 'edges' needs a list of [i, j] pairs")
        if w.graph == "range" and w.graph_range is None:
            raise ScenarioError("world.graph_range: graph = 'range' needs graph_range [m]")
        if w.graph == "range" and w.initial_poses is None:
            raise ScenarioError("world.initial_poses: graph = 'range' is fixed from the initial poses; give them")
        positions = None if w.initial_poses is None else np.asarray(w.initial_poses)[:, :2]
        try:
            return make_graph(w.graph, w.robots, edges=w.edges, positions=positions, max_range=w.graph_range)
        except GraphError as exc:
            raise ScenarioError(f"world.graph: {exc}") from None

    def saturation(self) -> Saturation:
        w = self.world
        turn = math.inf if w.max_turn_rate is None else w.max_turn_rate
        return Saturation(mode=SATURATIONS[w.saturation], max_speed=w.max_speed, max_turn_rate=turn, axle=w.axle)

    def world_config(self) -> WorldConfig:
        w = self.world
        if w.initial_poses is not None and len(w.initial_poses) != w.robots:
            raise ScenarioError(f"world.initial_poses: {len(w.initial_poses)} poses for {w.robots} robots")
        if w.names is not None:
            if len(w.names) != w.robots:
                raise ScenarioError(f"world.names: {len(w.names)} names for {w.robots} robots")
            if len(set(w.names)) != len(w.names):
                raise ScenarioError(f"world.names: a name appears twice in {w.names}")
            for n in w.names:
                try:
                    check_name(n, "robot")
                except ValueError as exc:
                    raise ScenarioError(f"world.names: {exc}") from None
        try:
            return WorldConfig(
                noise=self.noise_model(),
                n_robots=w.robots,
                dt=w.dt,
                arena=w.arena,
                obs_rate=w.obs_rate,
                max_range=math.inf if w.max_range is None else w.max_range,
                drop_prob=w.drop_prob,
                saturation=self.saturation(),
                diameter=w.diameter,
                adjacency=self.adjacency(),
                initial_poses=None if w.initial_poses is None else np.asarray(w.initial_poses, dtype=float),
                # cyclic pursuit runs on a directed ring on purpose
                require_symmetric=w.graph != "directed-cycle",
            )
        except GraphError as exc:
            raise ScenarioError(f"world.graph: {exc}") from None
        except ValueError as exc:
            raise ScenarioError(f"world: {exc}") from None

    def agent_config(self, controller: str) -> AgentConfig:
        a = self.agent
        age: float | None | str = {"default": "default", "none": None}.get(a.max_obs_age, a.max_obs_age)  # type: ignore[arg-type]
        return AgentConfig(
            noise=self.noise_model(),
            controller=controller,
            law=a.law,
            gains=Gains(a.k_u, a.k_omega),
            particles=a.particles,
            walk_sigma=a.walk_sigma,
            resample_threshold=a.resample_threshold,
            resampling=a.resampling,
            max_obs_age=age,
            pursuit_beta=a.pursuit_beta,
        )

    def formation_distance_matrix(self) -> np.ndarray:
        """(N, N) desired distances [m] between robots: the regular polygon of ``formation_diagonal`` (Fig. 7b)."""
        off = square_offsets(self.world.robots, self.agent.formation_diagonal)
        return np.linalg.norm(off[:, None, :] - off[None, :, :], axis=-1)

    def formation_distances(self, slot_neighbor: np.ndarray) -> np.ndarray:
        """(N, K) desired distances [m] to each neighbour slot (``slot_neighbor`` (N, K): the world's slot table)."""
        n = self.world.robots
        return self.formation_distance_matrix()[np.arange(n)[:, None], slot_neighbor]

    def agent_wiring(self, robot: str, graph: bool = True) -> tuple[list[str] | None, dict[str, float] | None, int]:
        """How robot ``robot``'s agent is wired in this scenario: (neighbour slot order, formation distance [m] per
        neighbour, robot index of its random stream).

        For one of the scenario's robots (``world.names``, default ``r0``..``rN-1``) with ``graph``: its neighbours in the graph's
        order, as the simulator's slots, and its index. Otherwise (a real robot, or ``graph`` false):
        no fixed neighbours (they are added as they are first seen), every other scenario robot's
        formation distance, and the index derived from the name.
        """
        names = self.robot_names()
        inside = robot in names
        distance = None
        if self.agent.law == "formation":
            if not inside:
                raise ScenarioError(f"the formation law assigns places to the scenario's robots {names[0]}..{names[-1]}, not {robot!r}")
            i = names.index(robot)
            row = self.formation_distance_matrix()[i]
            distance = {names[j]: float(row[j]) for j in range(len(names)) if j != i}
        if inside and graph:
            adjacency = self.world_config().adjacency
            assert adjacency is not None
            i = names.index(robot)
            return [names[j] for j in np.flatnonzero(adjacency[i])], distance, i
        return None, distance, robot_index_from_name(robot)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file; ScenarioError names the file and the key."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ScenarioError(f"cannot read scenario {p}: {exc.strerror}") from None
    return decode_scenario(data, str(p))


def decode_scenario(data: bytes | str, origin: str = "scenario") -> Scenario:
    try:
        scn = msgspec.toml.decode(data, type=Scenario)
    except msgspec.ValidationError as exc:
        raise ScenarioError(f"{origin}: {exc}") from None
    except msgspec.DecodeError as exc:
        raise ScenarioError(f"{origin}: not valid TOML: {exc}") from None
    return check_scenario(scn, origin)


def revalidate(scn: Scenario, origin: str = "scenario") -> Scenario:
    """A scenario built in code (a profile with changes: ``msgspec.structs.replace`` checks nothing) validated as a
    file is: every field's bounds by ``msgspec.convert``, then :func:`check_scenario`."""
    try:
        scn = msgspec.convert(msgspec.to_builtins(scn), Scenario)
    except msgspec.ValidationError as exc:
        raise ScenarioError(f"{origin}: {exc}") from None
    return check_scenario(scn, origin)


def check_scenario(scn: Scenario, origin: str = "scenario") -> Scenario:
    """What a scenario's field types cannot say: its controllers and law are installed ones, its length in steps,
    its graph, poses and noise (ScenarioError naming the key)."""
    for key, name, kind in [*((f"controllers[{i}]", c, "controller") for i, c in enumerate(scn.controllers)), ("agent.law", scn.agent.law, "law")]:
        try:
            plugins.check_name(name, kind)
        except plugins.UnknownName as exc:
            raise ScenarioError(f"{origin}: {key}: {exc}") from None
    if scn.steps > MAX_STEPS:
        days = MAX_STEPS * scn.world.dt / 86400
        raise ScenarioError(
            f"{origin}: duration: {scn.duration:g} s is {scn.duration / scn.world.dt:.3g} steps of {scn.world.dt:g} s; "
            f"a run holds at most {MAX_STEPS} steps ({days:.1f} days at this dt)"
        )
    try:
        scn.world_config()  # graph, poses and noise checks, with key names
    except ScenarioError as exc:
        raise ScenarioError(f"{origin}: {exc}") from None
    return scn


def encode_scenario(scn: Scenario) -> str:
    """TOML text of a scenario, every set field written out (a starting point for a file of one's own)."""
    return encode_toml(scn)


def encode_toml(obj: msgspec.Struct) -> str:
    """TOML text of a config struct (a scenario, a lab file). TOML has no null: fields left at None
    (meaning "not set") are omitted."""
    import tomli_w

    def drop_none(v: object) -> object:
        if isinstance(v, dict):
            return {k: drop_none(x) for k, x in v.items() if x is not None}
        if isinstance(v, list):
            return [drop_none(x) for x in v]
        return v

    return tomli_w.dumps(drop_none(msgspec.to_builtins(obj, str_keys=True)))  # type: ignore[arg-type]  # TOML keys are text: 8 = "r0"


# The paper's experiments (PAPER.md). Fig. 6: kinematic simulator, 4 robots, 3 x 3 m, 0.5 Hz, 60 s.
PROFILES: dict[str, Scenario] = {
    "fig6b": Scenario(
        name="fig6b",
        description="Fig. 6b: sigma_range 0.5 m, sigma_bearing 0.14 rad",
        noise=NoiseSection(sigma_range=0.5, sigma_bearing=0.14),
    ),
    "fig6c": Scenario(
        name="fig6c",
        description="Fig. 6c: sigma_range 0.15 m, sigma_bearing 1.0 rad",
        noise=NoiseSection(sigma_range=0.15, sigma_bearing=1.0),
    ),
    "fig6a-sim": Scenario(
        name="fig6a-sim",
        description="Fig. 6a's setting in simulation: the board's measured covariance, 12 cm robots",
        noise=NoiseSection(measured=True),
        world=WorldSection(diameter=0.12),
    ),
    "fig3": Scenario(
        name="fig3",
        description="Fig. 3b: sigma_range 0.05 m, sigma_bearing 0.15 rad, an observation every 0.2 s",
        controllers=["basic"],
        noise=NoiseSection(sigma_range=0.05, sigma_bearing=0.15),
        world=WorldSection(obs_rate=5.0),
    ),
    "fig4a": Scenario(
        name="fig4a",
        description="Fig. 4a: an observation every 10 s, Basic without stop-and-go",
        controllers=["basic"],
        noise=NoiseSection(sigma_range=0.05, sigma_bearing=0.15),
        world=WorldSection(obs_rate=0.1),
        agent=AgentSection(max_obs_age="none"),
    ),
    "fig4b": Scenario(
        name="fig4b",
        description="Fig. 4b: an observation every 10 s, Basic with stop-and-go at 2 s",
        controllers=["basic"],
        noise=NoiseSection(sigma_range=0.05, sigma_bearing=0.15),
        world=WorldSection(obs_rate=0.1),
        agent=AgentSection(max_obs_age=2.0),
    ),
    "square": Scenario(
        name="square",
        description="Fig. 7b: square formation with a 0.6 m diagonal (Bayesian, measured noise)",
        controllers=["bayesian"],
        noise=NoiseSection(measured=True),
        agent=AgentSection(law="formation"),
    ),
    "pursuit": Scenario(
        name="pursuit",
        description="Fig. 7c: cyclic pursuit on a directed ring (Bayesian, measured noise)",
        controllers=["bayesian"],
        noise=NoiseSection(measured=True),
        world=WorldSection(graph="directed-cycle"),
        agent=AgentSection(law="pursuit"),
    ),
}
