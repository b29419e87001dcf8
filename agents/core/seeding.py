"""Where every random stream of a run comes from: ``SeedSequence(seed, spawn_key=...)``.

A run is identified by (seed, block, controller); ``c`` below is the controller's index in
:data:`agents.core.agent_step.CONTROLLERS`, or for an installed plugin's controller ``PLUGIN_STREAMS - 1 +
crc32(name) mod 10^6`` (the functions take the controller's name, so this mapping lives here only):

- ``(block, 0)``: initial poses and observation phases (shared by all controllers);
- ``(block, 1 + c, 0)``: the world's sensing noise and drops;
- ``(block, 1 + c, 1)``: the agents' filters, when all agents of a block are one batch (Monte Carlo);
- ``(block, 1 + c, 1, i)``: robot i's own agent, when each agent is its own process (or batch of one), or
  row i of an agent host's batch (one generator per row: :class:`agents.core.agent_step.AgentCore`);
- ``(SENSING_KEY,)``: virtual range-and-bearing sensing of real and mixed swarms (``swarm sense``: phases,
  noise and drops), a real-time service outside any Monte Carlo block.

A lockstep run over the bus (simulator + one process per agent, or agent hosts of several robots)
and the in-process run with per-agent streams therefore draw exactly the same numbers.
"""

from __future__ import annotations

import zlib

import numpy as np

from .agent_step import CONTROLLERS


def generator(seed: int, *key: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=tuple(int(k) for k in key))))


PLUGIN_STREAMS = 1_000  # a plugin's stream number starts here: past the built-ins' 1..4, far from SENSING_KEY


def _stream(controller: str) -> int:
    """The built-in controllers' streams are their order (1..4); a plugin's comes from its name (CRC-32), so it
    is the same in every process and every run with that seed, whatever else is installed."""
    if controller in CONTROLLERS:
        return 1 + CONTROLLERS.index(controller)
    from .plugins import check_name

    check_name(controller, "controller")
    return PLUGIN_STREAMS + zlib.crc32(controller.encode()) % 1_000_000


SENSING_KEY = 2**31  # a block number no experiment reaches


def sensing_generator(seed: int) -> np.random.Generator:
    """The stream of ``swarm sense`` (virtual range-and-bearing sensing)."""
    return generator(seed, SENSING_KEY)


def world_generators(seed: int, block: int, controller: str) -> tuple[np.random.Generator, np.random.Generator]:
    """(initial world, sensing noise) of a run whose agents use ``controller``."""
    return generator(seed, block, 0), generator(seed, block, _stream(controller), 0)


def batch_agent_generator(seed: int, block: int, controller: str) -> np.random.Generator:
    """All agents of a Monte Carlo block as one batch."""
    return generator(seed, block, _stream(controller), 1)


def agent_generator(seed: int, block: int, controller: str, robot_index: int) -> np.random.Generator:
    """Robot ``robot_index``'s own agent (its own process, or a batch of one)."""
    return generator(seed, block, _stream(controller), 1, robot_index)


def robot_index_from_name(name: str) -> int:
    """A stable index for a robot outside any scenario (a real robot): CRC-32 of its name, offset past
    any scenario index so the two never collide."""
    return 1_000_000 + zlib.crc32(name.encode())
