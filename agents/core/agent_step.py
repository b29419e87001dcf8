"""One agent step: the API a robot process calls each control period, and the Monte Carlo engine calls batched.

``AgentCore.step(t, odom, obs, rng)`` runs Algorithm 1 for every neighbour slot (predict over the
time since the last step, fold in the new observations), then the control law, and returns the
twist and, on request, the belief summary. One agent is a batch of 1; the experiment engine
passes all runs x robots of one controller as one batch.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .belief import BeliefSummary, Moments, Observations
from .control_laws import LAWS, Gains, cyclic_pursuit, formation, rendezvous
from .estimator import Estimator
from .latest_observation import BasicEstimator, MotionEstimator
from .particle_belief import DEFAULT_PARTICLES, DEFAULT_WALK_SIGMA, ParticleBelief
from .range_bearing import RangeBearingNoise, check_finite_observation
from .ukf_belief import UnscentedBelief

CONTROLLERS = ("basic", "motion", "bayesian", "ukf")
DEFAULT_MAX_OBS_AGE = {"basic": 2.0, "motion": None, "bayesian": None, "ukf": None}


@dataclass(frozen=True)
class AgentConfig:
    """Everything an agent needs to know; units: metres, radians, seconds.

    controller: "basic" | "motion" | "bayesian" | "ukf". law: "rendezvous" | "formation" | "pursuit".
    noise: the robot's model of its board's noise ``Sigma_z`` (Eq. 12).
    max_obs_age: stop-and-go threshold [s] (Remark 2); "default" picks 2 s for basic, none otherwise.
    walk_sigma: random-walk intensity [m/sqrt(s)], ``Sigma_m = walk_sigma^2 dt I`` (Eq. 11).
    pursuit_beta: bearing offset [rad] of cyclic pursuit.
    """

    noise: RangeBearingNoise
    controller: str = "bayesian"
    law: str = "rendezvous"
    gains: Gains = field(default_factory=Gains)
    particles: int = DEFAULT_PARTICLES
    walk_sigma: float = DEFAULT_WALK_SIGMA
    resample_threshold: float = 0.5
    resampling: str = "systematic"
    max_obs_age: float | None | str = "default"
    pursuit_beta: float = 0.5

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)}, not {self.controller!r}")
        if self.law not in LAWS:
            raise ValueError(f"law must be one of {', '.join(LAWS)}, not {self.law!r}")
        if isinstance(self.max_obs_age, str) and self.max_obs_age != "default":
            raise ValueError(f"max_obs_age must be a number of seconds, none or 'default', not {self.max_obs_age!r}")

    @property
    def stop_and_go(self) -> float | None:
        if self.max_obs_age == "default":
            return DEFAULT_MAX_OBS_AGE[self.controller]
        return self.max_obs_age  # type: ignore[return-value]


def make_estimator(cfg: AgentConfig) -> Estimator:
    """The estimator named by ``cfg.controller``, parameterised from the config."""
    age = cfg.stop_and_go
    if cfg.controller == "basic":
        return BasicEstimator(cfg.noise, max_obs_age=age)
    if cfg.controller == "motion":
        return MotionEstimator(cfg.noise, max_obs_age=age)
    if cfg.controller == "bayesian":
        return ParticleBelief(
            cfg.noise,
            n_particles=cfg.particles,
            walk_sigma=cfg.walk_sigma,
            resample_threshold=cfg.resample_threshold,
            resampling=cfg.resampling,
            max_obs_age=age,
        )
    return UnscentedBelief(cfg.noise, walk_sigma=cfg.walk_sigma, max_obs_age=age)


def control(cfg: AgentConfig, m: Moments, formation_distance: NDArray | None = None) -> tuple[NDArray, NDArray]:
    """The configured control law on belief moments (each (A, K)): ``(u [m/s], omega [rad/s])``, each (A,).

    formation_distance: (A, K) [m], needed by the formation law only.
    """
    if cfg.law == "rendezvous":
        return rendezvous(m, cfg.gains)
    if cfg.law == "formation":
        if formation_distance is None:
            raise ValueError("the formation law needs formation_distance (agents, slots) [m]")
        return formation(m, formation_distance, cfg.gains)
    return cyclic_pursuit(m, cfg.gains, cfg.pursuit_beta)


@dataclass
class AgentOutput:
    """u: (A,) forward speed [m/s]; omega: (A,) turn rate [rad/s]; belief: summary or None;
    active: (A,) how many neighbour slots the control law used (0: every estimate missing or stale,
    so the robot stands still: stop-and-go)."""

    u: NDArray
    omega: NDArray
    belief: BeliefSummary | None
    active: NDArray


class AgentCore:
    """Estimator state + control law for a batch of A agents with K neighbour slots each.

    slot_valid: (A, K) which slots hold a neighbour (graph); formation_distance: (A, K) desired
    distances [m] for the formation law.
    """

    def __init__(
        self,
        cfg: AgentConfig,
        slot_valid: NDArray[np.bool_],
        formation_distance: NDArray | None = None,
    ) -> None:
        self.cfg = cfg
        self.slot_valid = np.asarray(slot_valid, dtype=bool)
        if self.slot_valid.ndim != 2:
            raise ValueError(f"slot_valid must be (agents, slots), got shape {self.slot_valid.shape}")
        if cfg.law == "formation":
            if formation_distance is None:
                raise ValueError("the formation law needs formation_distance (agents, slots) [m]")
            formation_distance = np.broadcast_to(np.asarray(formation_distance, np.float64), self.slot_valid.shape)
        self.formation_distance = formation_distance
        self.estimator = make_estimator(cfg)
        self.state = self.estimator.init_state(*self.slot_valid.shape)
        self.t_last: float | None = None

    @property
    def n_agents(self) -> int:
        return int(self.slot_valid.shape[0])

    @property
    def n_slots(self) -> int:
        return int(self.slot_valid.shape[1])

    def add_slots(self, extra: int, formation_distance: float = 0.0) -> None:
        """Grow every agent's neighbour slots by ``extra`` (a robot that meets a new neighbour).

        Existing beliefs are kept; the new slots are valid and not yet observed.
        """
        if extra <= 0:
            return
        a, k = self.slot_valid.shape
        fresh = self.estimator.init_state(a, k + extra)
        for name, old in vars(self.state).items():
            new = getattr(fresh, name)
            if isinstance(old, np.ndarray) and old.ndim >= 2 and old.shape[:2] == (a, k):
                new[:, :k] = old
        self.state = fresh
        self.slot_valid = np.concatenate([self.slot_valid, np.ones((a, extra), bool)], axis=1)
        if self.formation_distance is not None:
            pad = np.full((a, extra), formation_distance)
            self.formation_distance = np.concatenate([self.formation_distance, pad], axis=1)

    def step(
        self,
        t: float,
        odom: NDArray,
        obs: Observations,
        rng: np.random.Generator,
        want_belief: bool = False,
    ) -> AgentOutput:
        """Advance to time ``t`` [s] with odometry poses ``odom`` (A, 3) and this step's observations.

        Raises ValueError for non-finite odometry or observations (rejected at the boundary, state untouched).
        """
        odom = np.asarray(odom, dtype=np.float64)
        if odom.shape != (self.n_agents, 3):
            raise ValueError(f"odom must have shape ({self.n_agents}, 3), got {odom.shape}")
        if not (np.isfinite(odom).all() and np.isfinite(t)):
            raise ValueError(f"non-finite odometry or time: t={t!r}, odom={odom.tolist()!r}")
        if len(obs):
            if not self.slot_valid[obs.agent, obs.slot].all():
                raise ValueError("observation for a neighbour slot the graph does not have")
            check_finite_observation(obs.z)
        if self.t_last is not None:
            self.estimator.predict(self.state, t - self.t_last, rng)
        self.t_last = t
        self.estimator.update(self.state, obs, odom, t, rng)
        m = self.estimator.moments(self.state, odom, t)
        m.valid &= self.slot_valid
        u, omega = control(self.cfg, m, self.formation_distance)
        belief = None
        if want_belief:
            belief = self.estimator.summary(self.state, odom, t)
            belief.valid &= self.slot_valid
        return AgentOutput(u=u, omega=omega, belief=belief, active=m.valid.sum(axis=1))
