"""The paper's two reactive estimators: Basic (Eq. 10 with stop-and-go) and Motion.

Both keep only the latest observation of each neighbour. Basic uses it raw; Motion keeps it
as a point in the odometry frame, so the robot's own motion since the observation is
accounted for when it is read back (the paper's "motion model based on wheel encoders").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .belief import BeliefSummary, Moments, Observations, polar_jacobian_cov
from .estimator import Estimator
from .geometry import odom_to_relative, relative_to_odom
from .range_bearing import RangeBearingNoise


@dataclass
class LatestState:
    """z: (A, K, 2) latest raw reading; q: (A, K, 2) same point in the odometry frame [m];
    t_obs: (A, K) its time [s] (-inf: never observed)."""

    z: NDArray
    q: NDArray
    t_obs: NDArray


class _Latest(Estimator):
    def __init__(self, noise: RangeBearingNoise, max_obs_age: float | None) -> None:
        super().__init__(max_obs_age)
        self.noise = noise

    def init_state(self, n_agents: int, n_slots: int) -> LatestState:
        return LatestState(
            z=np.zeros((n_agents, n_slots, 2)),
            q=np.zeros((n_agents, n_slots, 2)),
            t_obs=np.full((n_agents, n_slots), -np.inf),
        )

    def _update(self, state: LatestState, obs: Observations, odom: NDArray, t: float, rng: np.random.Generator) -> None:
        state.z[obs.agent, obs.slot] = obs.z
        px, py = obs.z[:, 0] * np.cos(obs.z[:, 1]), obs.z[:, 0] * np.sin(obs.z[:, 1])
        qx, qy = relative_to_odom(px, py, odom[obs.agent])
        state.q[obs.agent, obs.slot, 0] = qx
        state.q[obs.agent, obs.slot, 1] = qy

    def _relative(self, state: LatestState, odom: NDArray) -> tuple[NDArray, NDArray]:
        raise NotImplementedError

    def moments(self, state: LatestState, odom: NDArray, t: float) -> Moments:
        px, py = self._relative(state, odom)
        e = np.hypot(px, py)
        inv = 1.0 / np.maximum(e, 1e-12)
        return Moments(px=px, py=py, cos_a=px * inv, sin_a=py * inv, valid=self.fresh(state, t))

    def summary(self, state: LatestState, odom: NDArray, t: float) -> BeliefSummary:
        px, py = self._relative(state, odom)
        # the reading's own noise, linearised into Cartesian coordinates of the robot frame
        zrel = np.stack([np.hypot(px, py), np.arctan2(py, px)], axis=-1)
        cov = polar_jacobian_cov(zrel, np.asarray(self.noise.covariance))
        return BeliefSummary(
            mean=np.stack([px, py], axis=-1), cov=cov, ess=np.ones(px.shape), valid=self.fresh(state, t)
        )


class BasicEstimator(_Latest):
    """Latest raw observation (Eq. 10). ``max_obs_age`` [s] is Remark 2's stop-and-go (default 2 s).

    Under Fig. 6's strictly periodic 0.5 Hz schedule a reading is never older than 2 s when the next
    one arrives, so stop-and-go never fires there (a Basic run without it gives the same numbers);
    it matters when readings are rarer than the threshold, as in Fig. 4 (one every 10 s).
    """

    name = "basic"

    def __init__(self, noise: RangeBearingNoise, max_obs_age: float | None = 2.0) -> None:
        super().__init__(noise, max_obs_age)

    def _relative(self, state: LatestState, odom: NDArray) -> tuple[NDArray, NDArray]:
        return state.z[..., 0] * np.cos(state.z[..., 1]), state.z[..., 0] * np.sin(state.z[..., 1])


class MotionEstimator(_Latest):
    """Latest observation moved by the robot's own odometry since it was taken."""

    name = "motion"

    def __init__(self, noise: RangeBearingNoise, max_obs_age: float | None = None) -> None:
        super().__init__(noise, max_obs_age)

    def _relative(self, state: LatestState, odom: NDArray) -> tuple[NDArray, NDArray]:
        return odom_to_relative(state.q[..., 0], state.q[..., 1], odom)
