"""The interface every per-neighbour estimator implements (Basic, Motion, Bayesian, UKF).

An estimator is the model (noise, parameters); its state is a separate object holding
arrays with the batch axis A (agents) and K neighbour slots, mutated in place by
:meth:`Estimator.predict` and :meth:`Estimator.update`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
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

    @abstractmethod
    def _update(self, state: Any, obs: Observations, odom: NDArray, t: float, rng: np.random.Generator) -> None: ...

    def update(self, state: Any, obs: Observations, odom: NDArray, t: float, rng: np.random.Generator) -> None:
        """Fold in observations taken at time ``t`` [s] from odometry poses ``odom`` (A, 3).

        The caller (:class:`agents.core.agent_step.AgentCore`) has already refused non-finite readings.
        """
        if len(obs) == 0:
            return
        state.t_obs[obs.agent, obs.slot] = t
        self._update(state, obs, odom, t, rng)

    @abstractmethod
    def moments(self, state: Any, odom: NDArray, t: float) -> Moments:
        """Expectations for the control law at time ``t`` from odometry poses ``odom`` (A, 3)."""

    @abstractmethod
    def summary(self, state: Any, odom: NDArray, t: float) -> BeliefSummary:
        """Mean, covariance and effective sample size per neighbour, in the robot frame."""

    def fresh(self, state: Any, t: float) -> NDArray[np.bool_]:
        """(A, K) slots with an observation, no older than ``max_obs_age`` (stop-and-go, Remark 2)."""
        seen = np.isfinite(state.t_obs)
        if self.max_obs_age is None:
            return seen
        return seen & (t - state.t_obs <= self.max_obs_age + 1e-9)
