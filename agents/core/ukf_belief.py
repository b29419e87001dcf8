"""Beyond the paper: an unscented Kalman filter per neighbour, a cheap Bayesian alternative.

The state is the neighbour's position in the robot's odometry frame (as in
:mod:`agents.core.particle_belief`): the same random walk ``Sigma_m = walk_sigma^2 dt I``
for prediction, the same range-and-bearing measurement with ``Sigma_z`` for the update.
Sigma-point weights come from filterpy's ``MerweScaledSigmaPoints``; the filter itself is written
out here, vectorised over every (agent, neighbour) pair, because filterpy's
``UnscentedKalmanFilter`` is one Python object per filter (a test checks that both give the
same update). Unlike filterpy, the update draws its sigma points from the *predicted* covariance.

Two measurement updates:

- ``"polar"``: the textbook UKF, sigma points of the state pushed through ``h(x) = (range, bearing)``.
  It breaks down when the neighbour is close compared with the state's spread (sigma points on
  both sides of the robot give meaningless bearing means and wild updates); after a rendezvous
  that is the usual case.
- ``"cartesian"`` (default): sigma points of the *measurement noise* convert the reading into a
  relative position with its covariance (an unscented converted measurement); the measurement
  is then linear in the state and the update is an exact Kalman update. It stays sane at any range.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .belief import BeliefSummary, Moments, Observations
from .estimator import Estimator
from .geometry import local_rotation, odom_to_relative, relative_to_odom, wrap_angle
from .particle_belief import DEFAULT_WALK_SIGMA
from .range_bearing import RangeBearingNoise


@dataclass
class UKFState:
    """mean: (A, K, 2) odometry-frame position [m]; cov: (A, K, 2, 2) [m^2]; initialized, t_obs: (A, K)."""

    mean: NDArray
    cov: NDArray
    initialized: NDArray[np.bool_]
    t_obs: NDArray


class UnscentedBelief(Estimator):
    """UKF per neighbour. ``alpha, beta, kappa``: Van der Merwe's scaled sigma-point parameters."""

    name = "ukf"

    def __init__(
        self,
        noise: RangeBearingNoise,
        walk_sigma: float = DEFAULT_WALK_SIGMA,
        alpha: float = 1.0,
        beta: float = 2.0,
        kappa: float = 1.0,
        measurement: str = "cartesian",
        max_obs_age: float | None = None,
    ) -> None:
        super().__init__(max_obs_age)
        if measurement not in ("cartesian", "polar"):
            raise ValueError(f"ukf measurement must be 'cartesian' or 'polar', not {measurement!r}")
        self.measurement = measurement
        if not walk_sigma >= 0:
            raise ValueError(f"walk_sigma must be >= 0 m/sqrt(s), got {walk_sigma}")
        # imported here: filterpy pulls in scipy, a second and a half of start-up every agent process
        # that does not run a UKF should not pay
        from filterpy.kalman import MerweScaledSigmaPoints

        points = MerweScaledSigmaPoints(2, alpha=alpha, beta=beta, kappa=kappa)
        self.noise = noise
        self.walk_sigma = float(walk_sigma)
        self.wm = np.asarray(points.Wm, dtype=np.float64)  # (5,)
        self.wc = np.asarray(points.Wc, dtype=np.float64)
        lam = alpha**2 * (2 + kappa) - 2
        self.spread = float(np.sqrt(2 + lam))
        self.r = np.asarray(noise.covariance, dtype=np.float64)

    def init_state(self, n_agents: int, n_slots: int) -> UKFState:
        return UKFState(
            mean=np.zeros((n_agents, n_slots, 2)),
            cov=np.tile(np.eye(2), (n_agents, n_slots, 1, 1)),
            initialized=np.zeros((n_agents, n_slots), bool),
            t_obs=np.full((n_agents, n_slots), -np.inf),
        )

    def predict(self, state: UKFState, dt: float, rng: np.random.Generator) -> None:
        if dt > 0:
            q = self.walk_sigma**2 * dt
            state.cov[..., 0, 0] += q
            state.cov[..., 1, 1] += q

    def predict_rows(self, state: UKFState, dt: NDArray, rngs, widths: NDArray) -> None:
        with np.errstate(invalid="ignore"):
            step = dt > 0
        if not step.any():
            return
        q = self.walk_sigma**2 * dt[step]  # the same float operations as predict's, row by row
        state.cov[step, :, 0, 0] += q[:, None]
        state.cov[step, :, 1, 1] += q[:, None]

    def sigma_points(self, mean: NDArray, cov: NDArray) -> NDArray:
        """(..., 2), (..., 2, 2) -> (..., 5, 2): the mean, then mean +/- spread * columns of chol(cov)."""
        chol = np.linalg.cholesky(0.5 * (cov + np.swapaxes(cov, -1, -2)) + 1e-12 * np.eye(2))
        cols = self.spread * np.swapaxes(chol, -1, -2)  # (..., 2, 2): row k = column k of L
        return np.concatenate([mean[..., None, :], mean[..., None, :] + cols, mean[..., None, :] - cols], axis=-2)

    def _converted(self, z: NDArray, odom: NDArray) -> tuple[NDArray, NDArray]:
        """Readings z (M, 2) -> odometry-frame position (M, 2) and covariance (M, 2, 2), by the unscented
        transform of ``N(z, Sigma_z)`` through ``(e, a) -> e [cos a, sin a]``."""
        zs = self.sigma_points(z, np.broadcast_to(self.r, z.shape[:-1] + (2, 2)))  # (M, 5, 2)
        px, py = zs[..., 0] * np.cos(zs[..., 1]), zs[..., 0] * np.sin(zs[..., 1])
        qx, qy = relative_to_odom(px, py, odom)
        q = np.stack([qx, qy], axis=-1)
        mean = np.einsum("n,mni->mi", self.wm, q)
        d = q - mean[:, None, :]
        return mean, np.einsum("n,mni,mnj->mij", self.wc, d, d)

    def _measure(self, x: NDArray, odom: NDArray) -> NDArray:
        """Sigma points (M, 5, 2) in the odometry frame -> predicted [range, bearing] (M, 5, 2)."""
        px, py = odom_to_relative(x[..., 0], x[..., 1], odom)
        return np.stack([np.hypot(px, py), np.arctan2(py, px)], axis=-1)

    def _update(self, state: UKFState, obs: Observations, odom: NDArray, t: float, rng: np.random.Generator) -> None:
        first = ~state.initialized[obs.agent, obs.slot]
        if first.any():
            a, k, z = obs.agent[first], obs.slot[first], obs.z[first]
            state.mean[a, k], state.cov[a, k] = self._converted(z, odom[a])
            state.initialized[a, k] = True
        seen = ~first
        if not seen.any():
            return
        a, k, z = obs.agent[seen], obs.slot[seen], obs.z[seen]
        if self.measurement == "cartesian":
            mean, cov = state.mean[a, k], state.cov[a, k]
            zq, rq = self._converted(z, odom[a])
            s = cov + rq
            gain = cov @ np.linalg.inv(s)
            state.mean[a, k] = mean + np.einsum("mij,mj->mi", gain, zq - mean)
            new_cov = cov - gain @ cov
            state.cov[a, k] = 0.5 * (new_cov + np.swapaxes(new_cov, -1, -2))
            return
        mean, cov = state.mean[a, k], state.cov[a, k]
        x = self.sigma_points(mean, cov)
        zs = self._measure(x, odom[a])
        zhat = np.stack(
            [
                zs[..., 0] @ self.wm,
                np.arctan2(np.sin(zs[..., 1]) @ self.wm, np.cos(zs[..., 1]) @ self.wm),
            ],
            axis=-1,
        )
        dz = zs - zhat[:, None, :]
        dz[..., 1] = wrap_angle(dz[..., 1])
        dx = x - mean[:, None, :]
        s = np.einsum("n,mni,mnj->mij", self.wc, dz, dz) + self.r
        pxz = np.einsum("n,mni,mnj->mij", self.wc, dx, dz)
        gain = pxz @ np.linalg.inv(s)
        y = z - zhat
        y[:, 1] = wrap_angle(y[:, 1])
        state.mean[a, k] = mean + np.einsum("mij,mj->mi", gain, y)
        new_cov = cov - gain @ s @ np.swapaxes(gain, -1, -2)
        state.cov[a, k] = 0.5 * (new_cov + np.swapaxes(new_cov, -1, -2))

    def moments(self, state: UKFState, odom: NDArray, t: float) -> Moments:
        px, py = odom_to_relative(state.mean[..., 0], state.mean[..., 1], odom)
        x = self.sigma_points(state.mean, state.cov)  # (A, K, 5, 2)
        sx, sy = odom_to_relative(x[..., 0], x[..., 1], odom)
        inv = 1.0 / np.maximum(np.hypot(sx, sy), 1e-12)
        return Moments(
            px=px,
            py=py,
            cos_a=(sx * inv) @ self.wm,
            sin_a=(sy * inv) @ self.wm,
            valid=self.fresh(state, t) & state.initialized,
        )

    def moments_rows(self, state: UKFState, odom: NDArray, t: float, widths: NDArray) -> Moments:
        """``(A, K, 5) @ wm`` is one BLAS call per agent over its K slots (a dot product for one slot, a
        matrix-vector product for several): a padded row is summed differently from the same row alone.
        So the sigma-point means are taken per group of rows of one width, on their own slots."""
        k = state.mean.shape[1]
        if (widths == k).all():
            return self.moments(state, odom, t)
        px, py = odom_to_relative(state.mean[..., 0], state.mean[..., 1], odom)
        x = self.sigma_points(state.mean, state.cov)
        sx, sy = odom_to_relative(x[..., 0], x[..., 1], odom)
        inv = 1.0 / np.maximum(np.hypot(sx, sy), 1e-12)
        cos_a, sin_a = np.zeros(px.shape), np.zeros(px.shape)
        for w in np.unique(widths):
            if w == 0:
                continue
            sel = np.flatnonzero(widths == w)
            cos_a[sel, :w] = (sx[sel, :w] * inv[sel, :w]) @ self.wm
            sin_a[sel, :w] = (sy[sel, :w] * inv[sel, :w]) @ self.wm
        return Moments(px=px, py=py, cos_a=cos_a, sin_a=sin_a, valid=self.fresh(state, t) & state.initialized)

    def summary(self, state: UKFState, odom: NDArray, t: float) -> BeliefSummary:
        px, py = odom_to_relative(state.mean[..., 0], state.mean[..., 1], odom)
        rot = local_rotation(odom[:, 2])[:, None]  # R(-theta), (A, 1, 2, 2)
        cov = rot @ state.cov @ np.swapaxes(rot, -1, -2)
        return BeliefSummary(
            mean=np.stack([px, py], -1), cov=cov, ess=np.ones(px.shape), valid=self.fresh(state, t) & state.initialized
        )
