"""A robot's neighbours: which filter slot each one has, and its readings as the core's observations.

Sans-IO and shared by the agent process and ``swarm refilter``, so an offline re-run folds the
readings in exactly as the live agent did: the same slots in the same order, and the same rule
when one step holds two readings of one neighbour (the newer one wins).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable

import numpy as np

from agents.core.agent_step import AgentConfig, AgentCore
from agents.core.belief import Observations
from schemas.messages import Reading

log = logging.getLogger("swarm.agent")
MAX_NEIGHBORS = 64  # neighbours met on the fly; each costs a filter (512 particles)
# no range-and-bearing sensor reads a kilometre: a longer range is a publisher's error (a pose of 1e300 m made into a
# reading), and folded into a filter it would command a speed of the same order (Basic: u = K_u * range)
MAX_RANGE = 1000.0  # [m]
COUNTERS = ("readings", "superseded", "not_neighbor", "too_many_neighbors", "implausible_readings")


class Neighbors:
    """The core of one robot (a batch of one) and its neighbour slots.

    neighbors: fixed slot order (a scenario's graph), or None to add a neighbour when it is first seen
    (at most ``MAX_NEIGHBORS``). formation_distance [m] per neighbour name, for the formation law.
    reject(reason, detail): told of every reading that is not used (counted in ``stats`` too).
    core, row: the robot's row of a core shared with other robots (an agent host), whose first
    ``len(neighbors)`` slots of that row are this robot's; default: a core of its own (a batch of one).
    """

    def __init__(
        self,
        robot: str,
        cfg: AgentConfig,
        neighbors: list[str] | None,
        formation_distance: dict[str, float] | None = None,
        stats: dict[str, int] | None = None,
        reject: Callable[[str, str], None] | None = None,
        core: AgentCore | None = None,
        row: int = 0,
    ) -> None:
        names = list(neighbors or [])
        if robot in names:
            raise ValueError(f"robot {robot} cannot be its own neighbour")
        if cfg.law == "formation" and not formation_distance:
            raise ValueError("the formation law needs formation distances per neighbour")
        self.robot = robot
        self.distance = formation_distance or {}
        self.fixed = neighbors is not None
        self.slots: dict[str, int] = {n: k for k, n in enumerate(names)}
        self.row = row
        if core is None:
            dist = np.array([[self.distance.get(n, 0.0) for n in names]]) if cfg.law == "formation" else None
            core = AgentCore(cfg, np.ones((1, len(names)), bool), dist)
        elif core.widths[row] != len(names):
            raise ValueError(f"row {row} of the shared core has {core.widths[row]} slots, robot {robot} {len(names)} neighbours")
        self.core = core
        self.stats = stats if stats is not None else {}
        for k in COUNTERS:
            self.stats.setdefault(k, 0)
        self._reject = reject or (lambda reason, detail: None)

    def names(self) -> dict[int, str]:
        """Slot -> neighbour name."""
        return {k: n for n, k in self.slots.items()}

    def slot(self, neighbor: str) -> int | None:
        """The slot of ``neighbor``, a new one for a neighbour first seen, or None (counted) if it cannot have one."""
        k = self.slots.get(neighbor)
        if k is not None:
            return k
        if self.fixed or neighbor == self.robot:
            self.stats["not_neighbor"] += 1
            self._reject("not-a-neighbour", f"reading of {neighbor!r}")
            return None
        k = len(self.slots)
        if k >= MAX_NEIGHBORS:
            self.stats["too_many_neighbors"] += 1
            self._reject("too-many-neighbours", f"reading of {neighbor!r}: {k} neighbours already")
            return None
        grown = self.core.grow_row(self.row, self.distance.get(neighbor, 0.0))
        assert grown == k, (grown, k)
        self.slots[neighbor] = k
        log.info("%s: new neighbour %s in slot %d", self.robot, neighbor, k)
        return k

    def observations(self, readings: Iterable[Reading]) -> Observations:
        """One step's readings as observations of this robot's row (agent 0 of its own core); of two
        readings of one neighbour the newer wins."""
        latest: dict[int, Reading] = {}
        for r in readings:
            if not r.range <= MAX_RANGE:
                self.stats["implausible_readings"] += 1
                self._reject("implausible-reading", f"reading of {r.neighbor!r}: range {r.range:g} m (at most {MAX_RANGE:g})")
                continue
            k = self.slot(r.neighbor)
            if k is None:
                continue
            if k in latest:
                self.stats["superseded"] += 1
                if r.t < latest[k].t:
                    continue
            latest[k] = r
        self.stats["readings"] += len(latest)
        slots = np.fromiter(latest.keys(), np.intp, len(latest))
        z = np.array([[r.range, r.bearing] for r in latest.values()]).reshape(-1, 2)
        return Observations(np.full(len(slots), self.row, np.intp), slots, z)
