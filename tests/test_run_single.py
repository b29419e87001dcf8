"""``run_single``, the in-process reference of a bus run: each robot's core sized as its own agent process sizes it.

No Zenoh here (tests/test_bus.py compares the bus run against it); these check its construction and that on a graph
whose robots have as many neighbours each it is still the padded batch-of-one run it was before.
"""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from agents.core.agent_step import AgentCore
from agents.core.belief import Observations
from agents.core.seeding import agent_generator, world_generators
from agents.core.world import World
from agents.settings import AgentSettings
from services.config.scenario import PROFILES, Scenario, WorldSection
from services.offline.experiment import robot_agents, run_single

RANGE_POSES = [(0.0, 0.0, 0.3), (1.0, 0.1, -2.0), (2.0, -0.1, 1.0), (0.9, 1.0, 2.5), (2.1, 1.1, -0.5), (0.1, 1.2, 0.0)]
STEPS = 60  # 3.84 s at 64 ms: enough for the filters' draws to have diverged if the widths were wrong


def _range_scn(law: str = "rendezvous") -> Scenario:
    """6 robots on a range-limited graph of 1.25 m: 2 or 3 neighbours each."""
    world = WorldSection(robots=6, arena=3.0, graph="range", graph_range=1.25, initial_poses=RANGE_POSES)
    base = PROFILES["square"] if law == "formation" else PROFILES["fig6b"]
    return msgspec.structs.replace(base, runs=1, world=world, agent=msgspec.structs.replace(base.agent, law=law))


def _padded(scn: Scenario, controller: str, steps: int) -> np.ndarray:
    """The former reference: every robot's core padded to the world's widest robot (its row of ``world.slot_valid``)."""
    rng_init, rng_world = world_generators(scn.seed, 0, controller)
    world = World(scn.world_config(), 1, rng_init)
    n = scn.world.robots
    dist = scn.formation_distances(world.slot_neighbor) if scn.agent.law == "formation" else None
    cores = [AgentCore(scn.agent_config(controller), world.slot_valid[i : i + 1], None if dist is None else dist[i : i + 1]) for i in range(n)]
    rngs = [agent_generator(scn.seed, 0, controller, i) for i in range(n)]
    poses = np.empty((steps + 1, n, 3))
    poses[0] = world.pose[0]
    for k in range(steps):
        obs = world.sense(rng_world)
        odom = world.odometry()
        u, w = np.zeros(n), np.zeros(n)
        for i, core in enumerate(cores):
            mine = obs.agent == i
            out = core.step(world.t, odom[i : i + 1], Observations(np.zeros(int(mine.sum()), np.intp), obs.slot[mine], obs.z[mine]), rngs[i])
            u[i], w[i] = out.u[0], out.omega[0]
        world.step(u, w)
        poses[k + 1] = world.pose[0]
    return poses


@pytest.mark.parametrize("profile", ["fig6b", "fig6c", "square", "pursuit"])
def test_equal_neighbour_counts_give_the_padded_run_byte_for_byte(profile: str) -> None:
    """Complete graphs (fig6b, fig6c, the square formation) and a directed cycle: every robot as wide as the widest."""
    scn = msgspec.structs.replace(PROFILES[profile], runs=1)
    controller = "bayesian"
    assert run_single(scn, controller, steps=STEPS).tobytes() == _padded(scn, controller, STEPS).tobytes()


@pytest.mark.parametrize("law", ["rendezvous", "formation"])
def test_each_robot_core_is_its_agent_process_core(law: str) -> None:
    """On a range graph: widths, slot order and formation distances [m] as ``AgentSettings.from_scenario`` gives the agent."""
    scn = _range_scn(law)
    world = World(scn.world_config(), 1, world_generators(scn.seed, 0, "bayesian")[0])
    agents = robot_agents(scn, "bayesian", world)
    names = scn.robot_names()
    degrees = scn.world_config().adjacency.sum(axis=1)  # type: ignore[union-attr]
    assert sorted(set(degrees.tolist())) == [2, 3]
    for i, a in enumerate(agents):
        s = AgentSettings.from_scenario(scn, a.robot, "bayesian")
        assert s.neighbors is not None
        assert a.core.slot_valid.shape == (1, len(s.neighbors)) == (1, degrees[i])
        assert a.core.slot_valid.all()
        # the world's k-th slot of robot i and the agent's slot of that neighbour name the same robot
        for k in np.flatnonzero(world.slot_valid[i]):
            assert s.neighbors[a.slot_of[k]] == names[world.slot_neighbor[i, k]]
        assert (a.slot_of[~world.slot_valid[i]] == -1).all()
        if law == "formation":
            assert s.formation_distance is not None
            np.testing.assert_array_equal(a.core.formation_distance[0], [s.formation_distance[m] for m in s.neighbors])  # type: ignore[index]
        # the same stream as the agent process's
        assert a.generator.bit_generator.state == s.generator.bit_generator.state


@pytest.mark.parametrize("law", ["rendezvous", "formation"])
def test_unequal_neighbour_counts_depart_from_the_padded_run(law: str) -> None:
    """The widths matter: on a range graph the padded cores draw other numbers (so the bus test is not vacuous)."""
    scn = _range_scn(law)
    own = run_single(scn, "bayesian", steps=STEPS)
    assert np.isfinite(own).all()
    assert np.array_equal(own, run_single(scn, "bayesian", steps=STEPS))  # deterministic
    assert not np.array_equal(own, _padded(scn, "bayesian", STEPS))
