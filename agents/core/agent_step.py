"""One agent step: the API a robot process calls each control period, and the Monte Carlo engine calls batched.

``AgentCore.step(t, odom, obs, rng)`` runs Algorithm 1 for every neighbour slot (predict over the
time since the last step, fold in the new observations), then the control law, and returns the
twist and, on request, the belief summary. One agent is a batch of 1; the experiment engine
passes all runs x robots of one controller as one batch.

Two ways to give the random numbers:

- one ``numpy.random.Generator`` for the whole batch (the Monte Carlo engine, a robot's own batch of one);
- a sequence of generators, one per agent row (an agent host: several robots' agents in one process).
  Row ``i`` then draws from ``rng[i]`` exactly the numbers, in the same order and shapes, that a
  batch-of-one core of that agent alone would draw, whatever its batch-mates; and every row is computed
  with the same floating-point operations as alone, so each robot's twist is bit for bit the one its
  own process would send. Rows may have different numbers of neighbour slots (``widths``: a row's
  slots past its width are padding, never valid) and may step at different instants (``rows``: which
  agents step now; each row keeps its own time of last step).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from . import plugins
from .belief import BeliefSummary, Moments, Observations
from .control_laws import Gains
from .estimator import Estimator
from .particle_belief import DEFAULT_PARTICLES, DEFAULT_RESAMPLE_THRESHOLD, DEFAULT_WALK_SIGMA
from .range_bearing import RangeBearingNoise, check_finite_observation

CONTROLLERS = ("basic", "motion", "bayesian", "ukf")  # the built-in estimators (the seeding's stream order); plugins: agents.core.plugins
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
    resample_threshold: float = DEFAULT_RESAMPLE_THRESHOLD
    resampling: str = "systematic"
    max_obs_age: float | None | str = "default"
    pursuit_beta: float = 0.5

    def __post_init__(self) -> None:
        # the built-in names and every installed plugin's (agents.core.plugins): one table for both
        plugins.check_name(self.controller, "controller")
        plugins.check_name(self.law, "law")
        if isinstance(self.max_obs_age, str) and self.max_obs_age != "default":
            raise ValueError(f"max_obs_age must be a number of seconds, none or 'default', not {self.max_obs_age!r}")

    @property
    def stop_and_go(self) -> float | None:
        if self.max_obs_age == "default":
            return DEFAULT_MAX_OBS_AGE.get(self.controller)  # a plugin's default: no stop-and-go unless asked for
        return self.max_obs_age  # type: ignore[return-value]


def make_estimator(cfg: AgentConfig) -> Estimator:
    """The estimator named by ``cfg.controller`` (built in, or an installed plugin's), parameterised from the config."""
    return plugins.make_estimator(cfg)


def control(cfg: AgentConfig, m: Moments, formation_distance: NDArray | None = None) -> tuple[NDArray, NDArray]:
    """The configured control law on belief moments (each (A, K)): ``(u [m/s], omega [rad/s])``, each (A,).

    formation_distance: (A, K) [m], needed by the formation law only.
    """
    return plugins.law(cfg.law)(m, plugins.LawContext(cfg.gains, cfg.pursuit_beta, formation_distance, cfg))


@dataclass
class AgentOutput:
    """u: (A,) forward speed [m/s]; omega: (A,) turn rate [rad/s]; belief: summary or None;
    active: (A,) how many neighbour slots the control law used (0: every estimate missing or stale,
    so the robot stands still: stop-and-go)."""

    u: NDArray
    omega: NDArray
    belief: BeliefSummary | None
    active: NDArray


def _per_row(rng: np.random.Generator | Sequence[np.random.Generator]) -> bool:
    return not isinstance(rng, np.random.Generator)


class AgentCore:
    """Estimator state + control law for a batch of A agents with K neighbour slots each.

    slot_valid: (A, K) which slots hold a neighbour (graph); formation_distance: (A, K) desired
    distances [m] for the formation law. widths: (A,) how many leading slots are each agent's own,
    as its own batch-of-one core would have them (default K for every row); what a row draws from its
    own generator depends on its width only. Slots past a row's width must not be valid.
    """

    def __init__(
        self,
        cfg: AgentConfig,
        slot_valid: NDArray[np.bool_],
        formation_distance: NDArray | None = None,
        widths: Sequence[int] | NDArray | None = None,
    ) -> None:
        self.cfg = cfg
        self.slot_valid = np.asarray(slot_valid, dtype=bool)
        if self.slot_valid.ndim != 2:
            raise ValueError(f"slot_valid must be (agents, slots), got shape {self.slot_valid.shape}")
        a, k = self.slot_valid.shape
        if cfg.law == "formation":
            if formation_distance is None:
                raise ValueError("the formation law needs formation_distance (agents, slots) [m]")
            formation_distance = np.broadcast_to(np.asarray(formation_distance, np.float64), self.slot_valid.shape)
        self.formation_distance = formation_distance
        self.widths = np.full(a, k, np.intp) if widths is None else np.array(widths, np.intp)
        if self.widths.shape != (a,) or (self.widths < 0).any() or (self.widths > k).any():
            raise ValueError(f"widths must be {a} slot counts in [0, {k}], got {self.widths.tolist()}")
        if (self.slot_valid & (np.arange(k) >= self.widths[:, None])).any():
            raise ValueError("a slot past its row's width is valid: padding slots hold no neighbour")
        self.estimator = make_estimator(cfg)
        self.state = self.estimator.init_state(a, k)
        self.t_last: float | None = None
        self.t_rows = np.full(a, np.nan)  # each row's time of its last step [s] (NaN: never stepped)

    @property
    def n_agents(self) -> int:
        return int(self.slot_valid.shape[0])

    @property
    def n_slots(self) -> int:
        return int(self.slot_valid.shape[1])

    def belief(self, t: float, odom: NDArray) -> BeliefSummary:
        """The belief summary of every row as it stands (after the last step) at time ``t`` [s] with odometry
        poses ``odom`` (A, 3) [m, m, rad]: what ``step(..., want_belief=True)`` returns, and the same numbers. An agent asks for it
        after publishing its twist, so the summary's cost is not in the tick's answer."""
        belief = self.estimator.summary(self.state, np.asarray(odom, dtype=np.float64), t)
        belief.valid &= self.slot_valid
        return belief

    def _widen(self, extra: int, valid: bool, formation_distance: float = 0.0) -> None:
        """``extra`` more slots for every row, fresh (not yet observed); existing beliefs are kept."""
        a, k = self.slot_valid.shape
        fresh = self.estimator.init_state(a, k + extra)
        for name, old in vars(self.state).items():
            new = getattr(fresh, name)
            if isinstance(old, np.ndarray) and old.ndim >= 2 and old.shape[:2] == (a, k):
                new[:, :k] = old
        self.state = fresh
        self.slot_valid = np.concatenate([self.slot_valid, np.full((a, extra), valid)], axis=1)
        if self.formation_distance is not None:
            pad = np.full((a, extra), formation_distance)
            self.formation_distance = np.concatenate([self.formation_distance, pad], axis=1)

    def add_slots(self, extra: int, formation_distance: float = 0.0) -> None:
        """Grow every agent's neighbour slots by ``extra`` (a robot that meets a new neighbour).

        Existing beliefs are kept; the new slots are valid and not yet observed. For a batch whose rows
        are all full width (one robot's own core, a Monte Carlo block); :meth:`grow_row` grows one row.
        """
        if extra <= 0:
            return
        if (self.widths != self.n_slots).any():
            raise ValueError("add_slots grows full-width rows; use grow_row for a batch with padding")
        self._widen(extra, True, formation_distance)
        self.widths += extra

    def grow_row(self, row: int, formation_distance: float = 0.0) -> int:
        """One more neighbour slot for agent ``row`` (its robot met a new neighbour); returns the slot.

        The row's first padding slot becomes its own (fresh, valid); when the row is already as wide as
        the batch, every row gets one more slot, a padding slot for the others. For a batch of one this
        is :meth:`add_slots` (1).
        """
        w = int(self.widths[row])
        if w == self.n_slots:
            self._widen(1, False, formation_distance)
        else:
            fresh = self.estimator.init_state(1, 1)
            a, k = self.slot_valid.shape
            for name, arr in vars(self.state).items():
                if isinstance(arr, np.ndarray) and arr.ndim >= 2 and arr.shape[:2] == (a, k):
                    arr[row, w] = getattr(fresh, name)[0, 0]
            if self.formation_distance is not None:
                self.formation_distance = np.array(self.formation_distance)  # writable (it may be a broadcast view)
                self.formation_distance[row, w] = formation_distance
        self.slot_valid[row, w] = True
        self.widths[row] = w + 1
        return w

    def step(
        self,
        t: float,
        odom: NDArray,
        obs: Observations,
        rng: np.random.Generator | Sequence[np.random.Generator],
        want_belief: bool = False,
        rows: NDArray[np.bool_] | None = None,
    ) -> AgentOutput:
        """Advance to time ``t`` [s] with odometry poses ``odom`` (A, 3) and this step's observations.

        rng: one generator for the batch, or one per agent row (see the module docstring).
        rows: with one generator per row only: (A,) which agents step now (default all); the others are
        left untouched (no prediction, no update), their ``u``, ``omega`` and ``active`` are 0, and
        their odometry is only checked to be finite. Raises ValueError for non-finite odometry or
        observations (rejected at the boundary, state untouched).
        """
        odom = np.asarray(odom, dtype=np.float64)
        a = self.slot_valid.shape[0]
        if odom.shape != (a, 3):
            raise ValueError(f"odom must have shape ({a}, 3), got {odom.shape}")
        # (x.all() without the method's Python wrapper: a robot's own step is made of small calls like this one)
        if not (np.logical_and.reduce(np.isfinite(odom), axis=None) and math.isfinite(t)):
            raise ValueError(f"non-finite odometry or time: t={t!r}, odom={odom.tolist()!r}")
        per_row = _per_row(rng)
        if per_row:
            rng = list(rng)  # type: ignore[arg-type]
            if len(rng) != self.n_agents:
                raise ValueError(f"one generator per agent row: {self.n_agents} needed, got {len(rng)}")
        elif rows is not None:
            raise ValueError("stepping some rows only needs one generator per row")
        stepping = None if rows is None else np.asarray(rows, dtype=bool)
        if stepping is not None and stepping.shape != (self.n_agents,):
            raise ValueError(f"rows must be ({self.n_agents},) bool, got shape {stepping.shape}")
        if len(obs):
            if not np.logical_and.reduce(self.slot_valid[obs.agent, obs.slot], axis=None):
                raise ValueError("observation for a neighbour slot the graph does not have")
            if stepping is not None and not stepping[obs.agent].all():
                raise ValueError("observation for an agent that does not step now")
            check_finite_observation(obs.z)
        if per_row:
            return self._step_rows(t, odom, obs, rng, want_belief, stepping)  # type: ignore[arg-type]
        t_last = self.t_last
        if t_last is not None and not len(obs):  # no reading: the prediction and the moments in one (a robot's usual step)
            m = self.estimator.predict_moments(self.state, t - t_last, rng, odom, t)  # type: ignore[arg-type]
            self.t_last = t
            self.t_rows[:] = t
        else:
            if t_last is not None:
                self.estimator.predict(self.state, t - t_last, rng)  # type: ignore[arg-type]
            self.t_last = t
            self.t_rows[:] = t
            self.estimator.update(self.state, obs, odom, t, rng)
            m = self.estimator.moments(self.state, odom, t)
        m.valid &= self.slot_valid
        u, omega = control(self.cfg, m, self.formation_distance)
        belief = self.belief(t, odom) if want_belief else None
        return AgentOutput(u=u, omega=omega, belief=belief, active=np.add.reduce(m.valid, axis=1))  # m.valid.sum(axis=1)

    def _step_rows(
        self, t: float, odom: NDArray, obs: Observations, rngs: list[np.random.Generator], want_belief: bool, stepping: NDArray | None
    ) -> AgentOutput:
        """The step with one generator per row: each row predicts over its own time since its last step."""
        mask = np.ones(self.n_agents, bool) if stepping is None else stepping
        with np.errstate(invalid="ignore"):
            dt = np.where(mask, t - self.t_rows, np.nan)  # NaN: no prediction (not stepping, or the first step)
        self.estimator.predict_rows(self.state, dt, rngs, self.widths)
        self.t_rows[mask] = t
        self.t_last = t
        self.estimator.update(self.state, obs, odom, t, rngs)
        m = self.estimator.moments_rows(self.state, odom, t, self.widths)
        m.valid &= self.slot_valid
        u, omega = self._control_by_width(m, mask)
        active = np.where(mask, m.valid.sum(axis=1), 0)
        belief = self.belief(t, odom) if want_belief else None
        return AgentOutput(u=u, omega=omega, belief=belief, active=active)

    def _control_by_width(self, m: Moments, mask: NDArray[np.bool_]) -> tuple[NDArray, NDArray]:
        """The control law per group of rows of one width, on their own slots only: a sum over a row's
        slots then adds the same numbers in the same order as the row's own core would (numpy's pairwise
        sum groups a row of 3 slots padded to 12 differently from a row of 3)."""
        a, k = self.slot_valid.shape
        u, omega = np.zeros(a), np.zeros(a)
        widths = self.widths[mask]
        if widths.size and (widths == k).all():
            if mask.all():
                return control(self.cfg, m, self.formation_distance)
        for w in np.unique(widths):
            sel = np.flatnonzero(mask & (self.widths == w))
            sub = Moments(px=m.px[sel, :w], py=m.py[sel, :w], cos_a=m.cos_a[sel, :w], sin_a=m.sin_a[sel, :w], valid=m.valid[sel, :w])
            dist = None if self.formation_distance is None else np.ascontiguousarray(self.formation_distance[sel, :w])
            u[sel], omega[sel] = control(self.cfg, sub, dist)
        return u, omega
