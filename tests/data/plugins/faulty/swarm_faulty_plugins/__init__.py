"""Plugin code that fails: a law that raises, one that returns NaN (batched), one that asks for 1000 m/s, and an
estimator that raises at every step once it holds a reading."""

from __future__ import annotations

import numpy as np

from agents.core.plugins import NeighbourEstimator, NeighbourLaw


class Raises(NeighbourLaw):
    def twist(self, neighbours):  # type: ignore[no-untyped-def]
        raise ZeroDivisionError("a bug in the plugin")


def nan_law(m, ctx):  # type: ignore[no-untyped-def]
    a = m.px.shape[0]
    return np.full(a, np.nan), np.zeros(a)


class Huge(NeighbourLaw):
    def twist(self, neighbours):  # type: ignore[no-untyped-def]
        return (1000.0, 0.0) if neighbours else (0.0, 0.0)


class Broken(NeighbourEstimator):
    def __init__(self, cfg, z, rng) -> None:  # type: ignore[no-untyped-def]
        super().__init__(cfg, z, rng)
        self.z = z

    def predict(self, motion, dt, rng) -> None:  # type: ignore[no-untyped-def]
        raise RuntimeError("the estimator's prediction is broken")

    def update(self, z, rng) -> None:  # type: ignore[no-untyped-def]
        self.z = z

    def summary(self):  # type: ignore[no-untyped-def]
        r, a = self.z
        return (r * np.cos(a), r * np.sin(a)), ((0.01, 0.0), (0.0, 0.01)), 1.0
