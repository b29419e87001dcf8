"""Control laws on the belief moments: rendezvous (Eq. 6 / 10 / 14), square formation, cyclic pursuit.

All take :class:`~agents.core.belief.Moments` (each (A, K)) and return ``(u [m/s], omega [rad/s])``,
each (A,). Slots that are not valid (no neighbour, not yet observed, or stale under stop-and-go)
contribute nothing, so a robot that sees no one stops.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .belief import Moments

LAWS = ("rendezvous", "formation", "pursuit")


@dataclass(frozen=True)
class Gains:
    """K_u [1/s] and K_omega [rad/s]; the paper uses 1/2 and 2 everywhere."""

    k_u: float = 0.5
    k_omega: float = 2.0

    def __post_init__(self) -> None:
        if not (self.k_u > 0 and self.k_omega > 0):
            raise ValueError(f"gains must be > 0, got k_u={self.k_u}, k_omega={self.k_omega}")


def rendezvous(m: Moments, gains: Gains) -> tuple[NDArray, NDArray]:
    """``u = K_u sum_j E[e cos a]``, ``omega = K_omega sum_j E[sin a]`` (Eq. 14; Eq. 6/10 on point estimates)."""
    both = m.joint()
    if both is not None:
        # px and sin_a side by side: mask and sum both at once (each row's sum over its slots in the same order)
        sums = np.add.reduce(np.where(m.valid, both, 0.0), axis=-1)
        return gains.k_u * sums[0], gains.k_omega * sums[1]
    u = gains.k_u * np.where(m.valid, m.px, 0.0).sum(axis=-1)
    omega = gains.k_omega * np.where(m.valid, m.sin_a, 0.0).sum(axis=-1)
    return u, omega


def formation(m: Moments, distance: NDArray, gains: Gains) -> tuple[NDArray, NDArray]:
    """Distance-based formation (Fig. 7b): rendezvous on the point at ``distance`` (A, K) [m] short of each neighbour.

    The law of Eq. 6 applied to ``v_ij = p_ij - d_ij p_ij / |p_ij|``: ``u = K_u sum E[v_x]`` and
    ``omega = K_omega sum sign(|E p| - d) E[sin a]`` (turn towards a neighbour that is too far, away
    from one that is too close). It needs only ranges and bearings, so it is rotation-invariant:
    the swarm settles into the shape, at an orientation of its own.
    """
    spread = np.hypot(m.px, m.py) - distance
    vx = m.px - distance * m.cos_a
    u = gains.k_u * np.where(m.valid, vx, 0.0).sum(axis=-1)
    omega = gains.k_omega * np.where(m.valid, np.sign(spread) * m.sin_a, 0.0).sum(axis=-1)
    return u, omega


def cyclic_pursuit(m: Moments, gains: Gains, beta: float) -> tuple[NDArray, NDArray]:
    """Cyclic pursuit (Fig. 7c) on a directed ring: chase the next robot with a bearing offset ``beta`` [rad].

    ``u = K_u sum E[e cos a]``, ``omega = K_omega sum E[sin(a - beta)]``; with ``beta > 0`` each robot
    keeps its target on its left, and the ring turns instead of collapsing.
    """
    u = gains.k_u * np.where(m.valid, m.px, 0.0).sum(axis=-1)
    s = m.sin_a * np.cos(beta) - m.cos_a * np.sin(beta)
    omega = gains.k_omega * np.where(m.valid, s, 0.0).sum(axis=-1)
    return u, omega


def square_offsets(n: int, diagonal: float = 0.6) -> NDArray:
    """Formation offsets [m] (n, 2): the vertices of a regular n-gon (a square for n = 4) of the given diagonal."""
    ang = 2 * np.pi * np.arange(n) / n
    return 0.5 * diagonal * np.stack([np.cos(ang), np.sin(ang)], axis=-1)
