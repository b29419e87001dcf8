"""The simulated world: a batch of independent swarms, their sensing schedule and their motion.

This is the simulator's core (no middleware): poses (B, N, 3) of N robots in each of B worlds,
range-and-bearing observations drawn on each robot's own schedule, and the Euler step of Eq. 8
after actuator saturation and a minimum distance between robots of finite size.

Sensing schedule (not stated in the paper): each (observer, neighbour) pair is observed
periodically at ``obs_rate`` [Hz] with a uniformly random phase, so observations of different
neighbours arrive asynchronously; an observation is taken at the first simulation step at or
after its due time. Out-of-range neighbours and dropped readings still use up their slot.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .belief import Observations
from .graphs import check_graph, complete, neighbor_table
from .kinematics import DEFAULT_DT, Saturation, euler_step, separate
from .range_bearing import RangeBearingNoise, range_bearing


@dataclass(frozen=True)
class WorldConfig:
    """Units: m, rad, s, Hz. ``adjacency`` (N, N) bool, default complete; ``initial_poses`` (N, 3) or None
    for uniform positions in the ``arena`` x ``arena`` square and uniform headings."""

    noise: RangeBearingNoise
    n_robots: int = 4
    dt: float = DEFAULT_DT
    arena: float = 3.0
    obs_rate: float = 0.5
    max_range: float = np.inf
    drop_prob: float = 0.0
    saturation: Saturation = field(default_factory=Saturation)
    diameter: float = 0.0
    adjacency: NDArray[np.bool_] | None = None
    initial_poses: NDArray | None = None
    require_symmetric: bool = True

    def __post_init__(self) -> None:
        if self.n_robots < 2:
            raise ValueError(f"robots must be >= 2, got {self.n_robots}")
        for name in ("dt", "arena", "obs_rate", "max_range"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.drop_prob < 1.0:
            raise ValueError(f"drop_prob must be in [0, 1), got {self.drop_prob}")
        if not self.diameter >= 0:
            raise ValueError(f"diameter must be >= 0 m, got {self.diameter}")
        adj = complete(self.n_robots) if self.adjacency is None else np.asarray(self.adjacency, dtype=bool)
        if adj.shape != (self.n_robots, self.n_robots):
            raise ValueError(f"graph has {adj.shape[0]} robots but robots = {self.n_robots}")
        check_graph(adj, require_symmetric=self.require_symmetric)
        object.__setattr__(self, "adjacency", adj)
        if self.initial_poses is not None:
            p = np.asarray(self.initial_poses, dtype=np.float64)
            if p.shape != (self.n_robots, 3) or not np.all(np.isfinite(p)):
                raise ValueError(f"initial_poses must be {self.n_robots} finite [x, y, theta] rows, got shape {p.shape}")
            object.__setattr__(self, "initial_poses", p)

    @property
    def period(self) -> float:
        return 1.0 / self.obs_rate


class World:
    """B independent worlds of the same configuration, stepped together."""

    def __init__(self, cfg: WorldConfig, n_worlds: int, rng: np.random.Generator) -> None:
        """``rng`` draws the initial poses and the observation phases only (so every controller of a
        Monte Carlo comparison can start from the same worlds)."""
        self.cfg = cfg
        self.n_worlds = int(n_worlds)
        n = cfg.n_robots
        assert cfg.adjacency is not None
        self.slot_neighbor, self.slot_valid = neighbor_table(cfg.adjacency)  # (N, K)
        k = self.slot_valid.shape[1]
        if cfg.initial_poses is not None:
            self.pose = np.broadcast_to(cfg.initial_poses, (self.n_worlds, n, 3)).copy()
        else:
            xy = rng.uniform(0.0, cfg.arena, (self.n_worlds, n, 2))
            th = rng.uniform(-np.pi, np.pi, (self.n_worlds, n, 1))
            self.pose = np.concatenate([xy, th], axis=-1)
        self.next_obs = rng.uniform(0.0, cfg.period, (self.n_worlds, n, k))
        self.next_obs[:, ~self.slot_valid] = np.inf
        self.t = 0.0
        self.step_index = 0

    @property
    def n_slots(self) -> int:
        return int(self.slot_valid.shape[1])

    def sense(self, rng: np.random.Generator) -> Observations:
        """Observations due at the current time, as events for agents numbered ``b * N + i``."""
        due = self.next_obs <= self.t + 1e-9
        if not due.any():
            return Observations.empty()
        self.next_obs[due] += self.cfg.period
        b, i, k = np.nonzero(due)
        j = self.slot_neighbor[i, k]
        e, alpha = range_bearing(self.pose[b, i], self.pose[b, j])
        z = self.cfg.noise.observe(e, alpha, rng)
        keep = e <= self.cfg.max_range
        if self.cfg.drop_prob > 0:
            keep &= rng.random(e.shape) >= self.cfg.drop_prob
        n = self.cfg.n_robots
        return Observations(agent=(b * n + i)[keep], slot=k[keep], z=z[keep])

    def odometry(self) -> NDArray:
        """(B * N, 3): each robot's own pose; estimators use only its changes (perfect encoders)."""
        return self.pose.reshape(-1, 3)

    def step(self, u: NDArray, omega: NDArray) -> None:
        """Apply commanded twists (B * N,) or (B, N) for one ``dt``: saturate, integrate (Eq. 8), separate."""
        shape = self.pose.shape[:2]
        u, omega = self.cfg.saturation.apply(np.reshape(u, shape), np.reshape(omega, shape))
        self.pose = euler_step(self.pose, u, omega, self.cfg.dt)
        if self.cfg.diameter > 0:
            self.pose = separate(self.pose, self.cfg.diameter)
        self.step_index += 1
        self.t = self.step_index * self.cfg.dt


def pairwise_rmse(pose: NDArray) -> NDArray:
    """The paper's metric: root mean square of the distances between every pair of robots [m].

    pose: (..., N, 3) -> (...).
    """
    n = pose.shape[-2]
    # sum over pairs i < j of |p_i - p_j|^2 = N sum_i |p_i - c|^2 (c the centroid): O(N) instead of N(N-1)/2
    # pairs (a 256-robot run's curve took 6 s the pairwise way); no cancellation, the centroid is subtracted first
    xy = pose[..., :2]
    d = xy - xy.mean(axis=-2, keepdims=True)
    spread = np.einsum("...nc,...nc->...", d, d)
    return np.sqrt(2.0 * spread / (n - 1))


CONVERGED_RMSE = 0.2  # [m] the swarm counts as gathered below this pairwise RMSE (the summaries' threshold)


def time_below(rmse: NDArray, times: NDArray, level: float = CONVERGED_RMSE) -> float:
    """The first time [s] an RMSE curve (T,) is below ``level`` [m]; NaN if it never is. times: (T,) [s]."""
    below = np.flatnonzero(rmse < level)
    return float(times[below[0]]) if below.size else float("nan")
