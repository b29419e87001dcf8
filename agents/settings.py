"""What one robot's agent process needs to know: its core configuration, its neighbours and its random stream,
and how it runs (keys, clock, period). Built from a scenario in one place for every caller
(``swarm agent``, the ``swarm sim`` launcher, ``swarm refilter``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from agents.core.agent_step import AgentConfig
from agents.core.kinematics import DEFAULT_DT
from agents.core.seeding import agent_generator

if TYPE_CHECKING:  # the scenario lives with the services; an agent only reads it
    from services.config.scenario import Scenario

CLOCKS = ("realtime", "lockstep")


@dataclass
class AgentSettings:
    """robot: bus name; neighbors: slot order (from a scenario's graph) or None to add neighbours as they
    are first seen; formation_distance: desired distance [m] per neighbour (formation law);
    generator: the agent's random stream (see :mod:`agents.core.seeding`); period [s]: the real-time
    control period; odom_timeout [s]: no odometry for this long stops the robot; status_every [s];
    orphan_timeout [s]: a lockstep agent whose simulator's liveliness token has been gone this long exits."""

    robot: str
    agent: AgentConfig
    generator: np.random.Generator
    swarm: str = "demo"
    clock: str = "realtime"
    period: float = DEFAULT_DT
    belief_every: int = 4
    neighbors: list[str] | None = None
    formation_distance: dict[str, float] | None = None
    odom_timeout: float = 0.5
    status_every: float = 10.0
    orphan_timeout: float = 30.0  # [s] lockstep: exit once the simulator's token has been gone this long

    def __post_init__(self) -> None:
        if self.clock not in CLOCKS:
            raise ValueError(f"clock must be one of {', '.join(CLOCKS)}, not {self.clock!r}")
        if self.belief_every < 0:
            raise ValueError(f"belief_every must be >= 0 (0: never), got {self.belief_every}")

    @classmethod
    def from_scenario(
        cls,
        scn: "Scenario",
        robot: str,
        controller: str | None = None,
        seed: int | None = None,
        graph: bool = True,
        **runtime: Any,
    ) -> "AgentSettings":
        """Robot ``robot``'s agent in scenario ``scn`` with ``controller`` (default the scenario's first):
        the scenario's agent parameters and noise model, its wiring (:meth:`Scenario.agent_wiring`), and
        the random stream the in-process reference run gives that robot. ``runtime``: the other fields."""
        controller = controller or scn.controllers[0]
        neighbors, distance, index = scn.agent_wiring(robot, graph=graph)
        return cls(
            robot=robot,
            agent=scn.agent_config(controller),
            generator=agent_generator(scn.seed if seed is None else seed, 0, controller, index),
            neighbors=neighbors,
            formation_distance=distance,
            **runtime,
        )


def host_groups(robots: list[str], per_process: int) -> dict[str, list[str]]:
    """Robots split, in order, into agent processes of ``per_process`` robots each (:mod:`agents.runtime`), each named by its robots: ``r4`` alone, ``r0-r2`` for r0, r1, r2."""
    if per_process < 1:
        raise ValueError(f"agents per process must be >= 1, not {per_process}")
    groups = [robots[i : i + per_process] for i in range(0, len(robots), per_process)]
    return {(g[0] if len(g) == 1 else f"{g[0]}-{g[-1]}"): g for g in groups}
