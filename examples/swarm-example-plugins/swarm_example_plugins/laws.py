"""``example:centroid``: drive to the centroid of the neighbours, but never closer than a minimum separation.

The per-robot form (:meth:`Centroid.twist`) is all a law needs; the batched form (:meth:`Centroid.batched`, the
same arithmetic on arrays with a leading batch axis) is what the Monte Carlo engine and agent hosts call when it
exists. Units: m, rad, m/s, rad/s; positions relative to the robot in its own frame (x forward, y left).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from agents.core.plugins import LawContext, Neighbour, NeighbourLaw

MIN_SEPARATION = 0.25  # [m] the robot slows to a stop as its nearest neighbour comes this close


def _speed_factor(nearest: float) -> float:
    """1 beyond twice the separation, 0 at it and closer, linear between: the robot halts before it touches."""
    return min(1.0, max(0.0, (nearest - MIN_SEPARATION) / MIN_SEPARATION))


class Centroid(NeighbourLaw):
    """u = K_u * c_x * s(d_min), omega = K_omega * sin(bearing of c): c the mean of the neighbours' positions,
    d_min the nearest one's distance, s the separation's speed factor. No neighbour: stand still."""

    def twist(self, neighbours: Sequence[Neighbour]) -> tuple[float, float]:
        if not neighbours:
            return 0.0, 0.0
        cx = sum(n.x for n in neighbours) / len(neighbours)
        cy = sum(n.y for n in neighbours) / len(neighbours)
        nearest = min(math.hypot(n.x, n.y) for n in neighbours)
        g = self.cfg.gains
        return g.k_u * cx * _speed_factor(nearest), g.k_omega * cy / max(math.hypot(cx, cy), 1e-12)

    @staticmethod
    def batched(m, ctx: LawContext) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def]
        """The same law for every row of ``m`` (Moments, each (A, K)) at once: (u (A,), omega (A,))."""
        n = m.valid.sum(axis=-1)
        safe = np.maximum(n, 1)
        cx = np.where(m.valid, m.px, 0.0).sum(axis=-1) / safe
        cy = np.where(m.valid, m.py, 0.0).sum(axis=-1) / safe
        dist = np.where(m.valid, np.hypot(m.px, m.py), np.inf).min(axis=-1, initial=np.inf)
        factor = np.clip((dist - MIN_SEPARATION) / MIN_SEPARATION, 0.0, 1.0)
        u = np.where(n > 0, ctx.gains.k_u * cx * factor, 0.0)
        omega = np.where(n > 0, ctx.gains.k_omega * cy / np.maximum(np.hypot(cx, cy), 1e-12), 0.0)
        return u, omega
