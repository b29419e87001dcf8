"""``example:last-k``: a neighbour's position as the mean of its last k readings, each carried along the robot's motion.

A per-robot estimator (one object per neighbour, one reading at a time): enough to write one; the swarm runs it
inside its batched core for every robot and neighbour. It draws no random numbers (had it any, it would take them
from the generator handed in, the robot's own stream from the run's seed).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from agents.core.plugins import NeighbourEstimator

K = 5  # readings averaged


class LastK(NeighbourEstimator):
    """The mean of the last K readings as points in the robot's frame [m]; covariance: the readings' own noise
    (linearised at the mean) over their count, plus their spread; weight of evidence: how many readings."""

    def __init__(self, cfg, z, rng) -> None:  # type: ignore[no-untyped-def]
        super().__init__(cfg, z, rng)
        self.points: deque[tuple[float, float]] = deque(maxlen=K)
        self.update(z, rng)

    def update(self, z, rng) -> None:  # type: ignore[no-untyped-def]
        r, a = z
        self.points.append((r * math.cos(a), r * math.sin(a)))

    def predict(self, motion, dt, rng) -> None:  # type: ignore[no-untyped-def]
        dx, dy, dth = motion  # the robot moved by (dx, dy) and turned dth: each point, seen from its new pose
        c, s = math.cos(dth), math.sin(dth)
        self.points = deque(((c * (x - dx) + s * (y - dy), -s * (x - dx) + c * (y - dy)) for x, y in self.points), maxlen=K)

    def summary(self):  # type: ignore[no-untyped-def]
        p = np.array(self.points)
        mean = p.mean(axis=0)
        r, a = float(np.hypot(*mean)), float(np.arctan2(mean[1], mean[0]))
        jac = np.array([[math.cos(a), -r * math.sin(a)], [math.sin(a), r * math.cos(a)]])
        cov = jac @ np.asarray(self.cfg.noise.covariance) @ jac.T / len(p) + (np.cov(p.T) if len(p) > 1 else 0.0)
        return (float(mean[0]), float(mean[1])), tuple(map(tuple, cov)), float(len(p))
