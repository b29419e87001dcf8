"""Where every random stream of a run comes from: ``SeedSequence(seed, spawn_key=...)``.

A run is identified by (seed, block, controller index c):

- ``(block, 0)``: initial poses and observation phases (shared by all controllers);
- ``(block, 1 + c, 0)``: the world's sensing noise and drops;
- ``(block, 1 + c, 1)``: the agents' filters, when all agents of a block are one batch (Monte Carlo);
- ``(block, 1 + c, 1, i)``: robot i's own agent, when each agent is its own process (or batch of one).

A lockstep run over the bus (simulator + one process per agent) and the in-process run with
per-agent streams therefore draw exactly the same numbers.
"""

from __future__ import annotations

import zlib

import numpy as np


def generator(seed: int, *key: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=tuple(int(k) for k in key))))


def world_generators(seed: int, block: int, controller_index: int) -> tuple[np.random.Generator, np.random.Generator]:
    """(initial world, sensing noise)."""
    return generator(seed, block, 0), generator(seed, block, 1 + controller_index, 0)


def batch_agent_generator(seed: int, block: int, controller_index: int) -> np.random.Generator:
    return generator(seed, block, 1 + controller_index, 1)


def agent_generator(seed: int, block: int, controller_index: int, robot_index: int) -> np.random.Generator:
    return generator(seed, block, 1 + controller_index, 1, robot_index)


def robot_index_from_name(name: str) -> int:
    """A stable index for a robot outside any scenario (a real robot): CRC-32 of its name, offset past
    any scenario index so the two never collide."""
    return 1_000_000 + zlib.crc32(name.encode())
