"""The interface every per-neighbour estimator implements (Basic, Motion, Bayesian, UKF).

An estimator is the model (noise, parameters); its state is a separate object holding
arrays with the batch axis A (agents) and K neighbour slots, mutated in place by
:meth:`Estimator.predict` and :meth:`Estimator.update`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .belief import BeliefSummary, Moments, Observations


class Estimator(ABC):
    """One belief per (agent, neighbour slot); see :mod:`agents.core.belief` for frames and shapes."""

    name: str = "?"

    def __init__(self, max_obs_age: float | None = None) -> None:
        if max_obs_age is not None and not max_obs_age > 0:
            raise ValueError(f"max_obs_age must be > 0 s or None, got {max_obs_age}")
        self.max_obs_age = max_obs_age

    @abstractmethod
    def init_state(self, n_agents: int, n_slots: int) -> Any:
        """Fresh state: no neighbour observed yet."""

    def predict(self, state: Any, dt: float, rng: np.random.Generator) -> None:
        """Propagate the belief over one step of ``dt`` [s] (Algorithm 1, prediction). Default: nothing."""

    def predict_rows(self, state: Any, dt: NDArray, rngs: Sequence[np.random.Generator], widths: NDArray) -> None:
        """:meth:`predict` row by row: row ``i`` over ``dt[i]`` [s] (NaN or <= 0: not at all) with its own
        generator ``rngs[i]``, drawing what a batch-of-one state of ``widths[i]`` slots would. Default: nothing."""

    @abstractmethod
    def _update(self, state: Any, obs: Observations, odom: NDArray, t: float, rng: np.random.Generator) -> None: ...

    def update(self, state: Any, obs: Observations, odom: NDArray, t: float, rng: np.random.Generator | Sequence[np.random.Generator]) -> None:
        """Fold in observations taken at time ``t`` [s] from odometry poses ``odom`` (A, 3).

        rng: one generator for the batch, or one per agent row (each row's draws from its own, as alone).

        The caller (:class:`agents.core.agent_step.AgentCore`) has already refused non-finite readings.
        """
        if len(obs) == 0:
            return
        state.t_obs[obs.agent, obs.slot] = t
        self._update(state, obs, odom, t, rng)

    @abstractmethod
    def moments(self, state: Any, odom: NDArray, t: float) -> Moments:
        """Expectations for the control law at time ``t`` from odometry poses ``odom`` (A, 3)."""

    def moments_rows(self, state: Any, odom: NDArray, t: float, widths: NDArray) -> Moments:
        """:meth:`moments` with each row computed as on its own (a batch-of-one state of ``widths[i]``
        slots): the same floating-point operations on the same numbers. Default: :meth:`moments`, for
        estimators whose moments are elementwise per slot or reduce per slot only."""
        return self.moments(state, odom, t)

    def predict_moments(self, state: Any, dt: float, rng: np.random.Generator, odom: NDArray, t: float) -> Moments:
        """:meth:`predict` over ``dt`` [s] then :meth:`moments` at ``t`` [s] from ``odom`` (A, 3), with no reading between
        (a step without observations): the same numbers as the two calls. Default: the two calls. On such a step
        :meth:`update` is not called (with no readings it does nothing): an estimator that overrides ``update`` to
        act on every step should override this too."""
        self.predict(state, dt, rng)
        return self.moments(state, odom, t)

    @abstractmethod
    def summary(self, state: Any, odom: NDArray, t: float) -> BeliefSummary:
        """Mean, covariance and effective sample size per neighbour, in the robot frame."""

    def fresh(self, state: Any, t: float) -> NDArray[np.bool_]:
        """(A, K) slots with an observation, no older than ``max_obs_age`` (stop-and-go, Remark 2)."""
        seen = np.isfinite(state.t_obs)
        if self.max_obs_age is None:
            return seen
        return seen & (t - state.t_obs <= self.max_obs_age + 1e-9)
