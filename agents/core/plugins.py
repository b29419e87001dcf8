"""Estimators and control laws by name: the paper's, and the ones other packages install.

Two interfaces, in the paper's terms, each in two forms:

- an **estimator** keeps a belief per neighbour: predict it with the robot's own motion, update it with a
  range-and-bearing reading, summarise it (mean relative position, covariance, weight of evidence).
  *Batched form*: an :class:`agents.core.estimator.Estimator` over (A agents, K neighbour slots), what the
  Monte Carlo engine and agent hosts step as one call (the built-in four are this). *Per-robot form*: a
  :class:`NeighbourEstimator`, one object per (robot, neighbour) that sees one reading at a time; enough
  to write one, and :class:`PerNeighbour` runs it inside the same core.
- a **control law** turns every neighbour's summary into the robot's twist (u [m/s], omega [rad/s]).
  *Batched form*: ``law(m: Moments, ctx: LawContext) -> (u (A,), omega (A,))``. *Per-robot form*: a
  :class:`NeighbourLaw`, whose :meth:`NeighbourLaw.twist` sees one robot's fresh neighbours.

The built-in controllers (``basic``, ``motion``, ``bayesian``, ``ukf``) and laws (``rendezvous``,
``formation``, ``pursuit``) are registered through the same tables a plugin's entry points fill: a package
that declares, in its ``pyproject.toml``::

    [project.entry-points."bayesian_rendezvous.estimators"]
    "mylab:last-k" = "mylab.estimators:LastK"          # an Estimator factory or a NeighbourEstimator subclass
    [project.entry-points."bayesian_rendezvous.laws"]
    "mylab:coverage" = "mylab.laws:Coverage"           # a batched law function or a NeighbourLaw subclass

makes ``--controller mylab:last-k`` and ``law = "mylab:coverage"`` work wherever a controller or a law is
named. A per-robot class may also carry its batched form as a ``batched`` attribute (a static method: the law's
``(m, ctx) -> (u, omega)``, the estimator's ``(cfg) -> Estimator``), which is then used. Names are looked up when first asked for (``importlib.metadata``); a plugin's module is imported
only when it is used.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .belief import BeliefSummary, Moments, Observations
from .estimator import Estimator

if TYPE_CHECKING:
    from .agent_step import AgentConfig
    from .control_laws import Gains

ESTIMATORS_GROUP = "bayesian_rendezvous.estimators"
LAWS_GROUP = "bayesian_rendezvous.laws"
BUILTIN = "built-in"


# ------------------------------------------------------------------ the per-robot forms


@dataclass(frozen=True)
class Neighbour:
    """One neighbour's summary as a per-robot law sees it, in the robot's frame (x forward, y left): mean
    position ``x, y`` [m], the expectations ``cos_a``, ``sin_a`` of its bearing, ``weight`` of evidence
    (effective sample size: 1 for a single hypothesis)."""

    x: float
    y: float
    cos_a: float
    sin_a: float
    weight: float = 1.0


class NeighbourEstimator(ABC):
    """The belief one robot holds about one neighbour (per-robot form of an estimator).

    Created at the neighbour's first reading ``z = (range [m], bearing [rad])``; ``cfg`` is the agent's
    configuration (its noise model ``cfg.noise``, ``cfg.walk_sigma``, ...); every random draw goes through
    the generator handed in (the robot's own stream, from the run's seed). Positions are relative to the
    robot in its own frame (x forward, y left) [m]."""

    def __init__(self, cfg: "AgentConfig", z: tuple[float, float], rng: np.random.Generator) -> None:
        self.cfg = cfg

    def predict(self, motion: tuple[float, float, float], dt: float, rng: np.random.Generator) -> None:
        """The robot moved ``motion = (dx [m], dy [m], dtheta [rad])``, in its frame at the previous call, over
        ``dt`` [s]; the neighbour may have moved too. Default: the neighbour's position carried into the new frame."""

    @abstractmethod
    def update(self, z: tuple[float, float], rng: np.random.Generator) -> None:
        """A new reading ``z = (range [m], bearing [rad])`` of the neighbour."""

    @abstractmethod
    def summary(self) -> tuple[tuple[float, float], tuple[tuple[float, float], tuple[float, float]], float]:
        """(mean (x, y) [m], covariance ((xx, xy), (xy, yy)) [m^2], weight of evidence) of the neighbour's position."""


class NeighbourLaw(ABC):
    """A control law for one robot (per-robot form): its fresh neighbours' summaries -> its twist.

    ``cfg``: the agent's configuration (``cfg.gains``: K_u, K_omega; ``cfg.pursuit_beta``). A twist it returns
    must be finite, and within 10 m/s and 100 rad/s (:mod:`agents.slot`): otherwise, or if it raises, the agent
    counts a fault and sends a zero twist for that step."""

    def __init__(self, cfg: "AgentConfig") -> None:
        self.cfg = cfg

    @abstractmethod
    def twist(self, neighbours: Sequence[Neighbour]) -> tuple[float, float]:
        """(u [m/s], omega [rad/s]) from the neighbours with a usable estimate (none: the robot is expected to stop)."""


@dataclass(frozen=True)
class LawContext:
    """What a batched law gets beside the moments: the gains, the pursuit offset [rad], the desired distance per
    slot (A, K) [m] (the formation law's; None otherwise), and the agent's configuration."""

    gains: "Gains"
    pursuit_beta: float
    formation_distance: NDArray | None
    cfg: "AgentConfig"


# ------------------------------------------------------------------ PerNeighbour: a per-robot estimator inside the core


@dataclass
class PerNeighbourState:
    """objs: (A, K) the slots' NeighbourEstimator (None before a slot's first reading); t_obs: (A, K) [s];
    odom: (A, 1, 3) each row's odometry pose when its beliefs were last carried forward; t_adv: (A, 1) when [s]
    (a middle axis of 1: the core carries only arrays shaped (A, K, ...) when it widens a row, and these must stay
    whole)."""

    objs: NDArray
    t_obs: NDArray
    odom: NDArray
    t_adv: NDArray
    rng: Any = None


class PerNeighbour(Estimator):
    """Runs a :class:`NeighbourEstimator` class as a batched estimator: one object per (agent, slot), the robot's
    own motion since the last step handed to each, each reading to its slot's object, the summaries gathered
    into the core's moments. A loop in Python: what a per-robot plugin costs."""

    def __init__(self, cls: type[NeighbourEstimator], cfg: "AgentConfig", max_obs_age: float | None) -> None:
        super().__init__(max_obs_age)
        self.cls = cls
        self.cfg = cfg
        self.name = getattr(cls, "name", cls.__name__)

    def init_state(self, n_agents: int, n_slots: int) -> PerNeighbourState:
        return PerNeighbourState(
            objs=np.full((n_agents, n_slots), None, dtype=object),
            t_obs=np.full((n_agents, n_slots), -np.inf),
            odom=np.full((n_agents, 1, 3), np.nan),
            t_adv=np.full((n_agents, 1), np.nan),
        )

    def predict(self, state: PerNeighbourState, dt: float, rng: np.random.Generator) -> None:
        state.rng = rng  # the motion is known once the step's odometry is: carried forward in update/moments

    def predict_rows(self, state: PerNeighbourState, dt: NDArray, rngs: Sequence[np.random.Generator], widths: NDArray) -> None:
        state.rng = list(rngs)

    def _rng(self, state: PerNeighbourState, i: int, rng: Any = None) -> np.random.Generator:
        r = rng if rng is not None else state.rng
        if r is None:
            raise RuntimeError("a per-neighbour estimator needs the step's generator")
        return r if isinstance(r, np.random.Generator) else r[i]

    def _advance(self, state: PerNeighbourState, odom: NDArray, t: float, rng: Any = None) -> None:
        """Carry every row's beliefs to the robot's present pose ``odom`` (A, 3) and time ``t`` [s]."""
        for i in range(odom.shape[0]):
            last, t_last = state.odom[i, 0], float(state.t_adv[i, 0])
            if np.isfinite(last).all() and t != t_last:
                dxw, dyw = odom[i, 0] - last[0], odom[i, 1] - last[1]
                c, s = math.cos(last[2]), math.sin(last[2])
                motion = (c * dxw + s * dyw, -s * dxw + c * dyw, math.remainder(odom[i, 2] - last[2], 2 * math.pi))
                for obj in state.objs[i]:
                    if obj is not None:
                        obj.predict(motion, t - t_last, self._rng(state, i, rng))
            state.odom[i, 0] = odom[i]
            state.t_adv[i, 0] = t

    def _update(self, state: PerNeighbourState, obs: Observations, odom: NDArray, t: float, rng: Any) -> None:
        self._advance(state, odom, t, rng)
        for a, k, z in zip(obs.agent, obs.slot, obs.z):
            z_ = (float(z[0]), float(z[1]))
            obj = state.objs[a, k]
            if obj is None:
                state.objs[a, k] = self.cls(self.cfg, z_, self._rng(state, int(a), rng))
            else:
                obj.update(z_, self._rng(state, int(a), rng))

    def _gather(self, state: PerNeighbourState) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        a, k = state.objs.shape
        mean, cov, weight, ok = np.zeros((a, k, 2)), np.tile(np.eye(2), (a, k, 1, 1)), np.ones((a, k)), np.zeros((a, k), bool)
        for i in range(a):
            for j in range(k):
                obj = state.objs[i, j]
                if obj is not None:
                    m, c, w = obj.summary()
                    mean[i, j], cov[i, j], weight[i, j], ok[i, j] = m, c, w, True
        return mean, cov, weight, ok

    def moments(self, state: PerNeighbourState, odom: NDArray, t: float) -> Moments:
        self._advance(state, odom, t)
        mean, _, _, ok = self._gather(state)
        px, py = mean[..., 0], mean[..., 1]
        inv = 1.0 / np.maximum(np.hypot(px, py), 1e-12)
        return Moments(px=px, py=py, cos_a=px * inv, sin_a=py * inv, valid=ok & self.fresh(state, t))

    def summary(self, state: PerNeighbourState, odom: NDArray, t: float) -> BeliefSummary:
        mean, cov, weight, ok = self._gather(state)
        return BeliefSummary(mean=mean, cov=cov, ess=weight, valid=ok & self.fresh(state, t))


def per_robot_law(cls: type[NeighbourLaw]) -> Callable[[Moments, LawContext], tuple[NDArray, NDArray]]:
    """A :class:`NeighbourLaw` class as a batched law: each row's valid slots handed to one instance."""

    def law(m: Moments, ctx: LawContext) -> tuple[NDArray, NDArray]:
        inst = cls(ctx.cfg)
        a = m.px.shape[0]
        u, omega = np.zeros(a), np.zeros(a)
        for i in range(a):
            nbs = [Neighbour(float(m.px[i, j]), float(m.py[i, j]), float(m.cos_a[i, j]), float(m.sin_a[i, j]))
                   for j in np.flatnonzero(m.valid[i])]  # fmt: skip
            u[i], omega[i] = inst.twist(nbs)
        return u, omega

    return law


# ------------------------------------------------------------------ the tables


@dataclass(frozen=True)
class Entry:
    """One installed estimator or law: its ``name``, where it comes from (``built-in``, or the distribution and
    version that declared it), whether it has the batched form, and how to load it."""

    name: str
    kind: str  # "estimator" | "law"
    source: str
    batched: bool | None  # None: not known until loaded (a plugin's entry point, not imported yet)
    load: Callable[[], Any] = field(repr=False, compare=False)


def _builtin_estimators() -> dict[str, Entry]:
    from .latest_observation import BasicEstimator, MotionEstimator
    from .particle_belief import ParticleBelief
    from .ukf_belief import UnscentedBelief

    def basic(cfg: "AgentConfig") -> Estimator:
        return BasicEstimator(cfg.noise, max_obs_age=cfg.stop_and_go)

    def motion(cfg: "AgentConfig") -> Estimator:
        return MotionEstimator(cfg.noise, max_obs_age=cfg.stop_and_go)

    def bayesian(cfg: "AgentConfig") -> Estimator:
        return ParticleBelief(cfg.noise, n_particles=cfg.particles, walk_sigma=cfg.walk_sigma, resample_threshold=cfg.resample_threshold,
                              resampling=cfg.resampling, max_obs_age=cfg.stop_and_go)  # fmt: skip

    def ukf(cfg: "AgentConfig") -> Estimator:
        return UnscentedBelief(cfg.noise, walk_sigma=cfg.walk_sigma, max_obs_age=cfg.stop_and_go)

    return {n: Entry(n, "estimator", BUILTIN, True, (lambda f=f: f)) for n, f in (("basic", basic), ("motion", motion), ("bayesian", bayesian), ("ukf", ukf))}


def _builtin_laws() -> dict[str, Entry]:
    from .control_laws import cyclic_pursuit, formation, rendezvous

    def rendezvous_law(m: Moments, ctx: LawContext) -> tuple[NDArray, NDArray]:
        return rendezvous(m, ctx.gains)

    def formation_law(m: Moments, ctx: LawContext) -> tuple[NDArray, NDArray]:
        if ctx.formation_distance is None:
            raise ValueError("the formation law needs formation_distance (agents, slots) [m]")
        return formation(m, ctx.formation_distance, ctx.gains)

    def pursuit_law(m: Moments, ctx: LawContext) -> tuple[NDArray, NDArray]:
        return cyclic_pursuit(m, ctx.gains, ctx.pursuit_beta)

    table = (("rendezvous", rendezvous_law), ("formation", formation_law), ("pursuit", pursuit_law))
    return {n: Entry(n, "law", BUILTIN, True, (lambda f=f: f)) for n, f in table}


def _installed(group: str, kind: str) -> dict[str, Entry]:
    from importlib.metadata import entry_points

    out: dict[str, Entry] = {}
    for ep in entry_points(group=group):
        dist = getattr(ep, "dist", None)
        source = f"{dist.name} {dist.version} ({ep.value})" if dist is not None else ep.value
        out[ep.name] = Entry(ep.name, kind, source, None, ep.load)
    return out


@lru_cache(maxsize=None)
def estimators() -> dict[str, Entry]:
    """Every estimator by name: the built-in ones, then the installed plugins' (a plugin cannot replace a built-in)."""
    builtin = _builtin_estimators()
    return {**builtin, **{k: v for k, v in _installed(ESTIMATORS_GROUP, "estimator").items() if k not in builtin}}


@lru_cache(maxsize=None)
def laws() -> dict[str, Entry]:
    """Every control law by name: the built-in ones, then the installed plugins' (a plugin cannot replace a built-in)."""
    builtin = _builtin_laws()
    return {**builtin, **{k: v for k, v in _installed(LAWS_GROUP, "law").items() if k not in builtin}}


def rediscover() -> None:
    """Look at the installed packages again (after a ``pip install`` in this process, e.g. a test)."""
    estimators.cache_clear()
    laws.cache_clear()
    _loaded_estimator.cache_clear()
    _loaded_law.cache_clear()


class UnknownName(ValueError):
    """A controller or law that no installed package provides."""


def _entry(table: dict[str, Entry], name: str, what: str) -> Entry:
    entry = table.get(name)
    if entry is None:
        raise UnknownName(f"unknown {what} {name!r}; installed: {', '.join(table)}")
    return entry


@lru_cache(maxsize=None)
def _loaded_estimator(name: str) -> tuple[Any, bool]:
    obj = _entry(estimators(), name, "controller").load()
    if isinstance(obj, type) and issubclass(obj, NeighbourEstimator):
        batched = getattr(obj, "batched", None)  # a per-robot class may carry its batched form too
        return (batched, True) if callable(batched) else (obj, False)
    if callable(obj):
        return obj, True
    raise UnknownName(f"controller {name!r}: its entry point is neither an Estimator factory nor a NeighbourEstimator class ({obj!r})")


@lru_cache(maxsize=None)
def _loaded_law(name: str) -> tuple[Any, bool]:
    obj = _entry(laws(), name, "law").load()
    if isinstance(obj, type) and issubclass(obj, NeighbourLaw):
        batched = getattr(obj, "batched", None)  # a per-robot class may carry its batched form too
        return (batched, True) if callable(batched) else (per_robot_law(obj), False)
    if callable(obj):
        return obj, True
    raise UnknownName(f"law {name!r}: its entry point is neither a law function nor a NeighbourLaw class ({obj!r})")


def make_estimator(cfg: "AgentConfig") -> Estimator:
    """The estimator ``cfg.controller`` names, built for ``cfg``."""
    obj, batched = _loaded_estimator(cfg.controller)
    if batched:
        return obj(cfg)
    return PerNeighbour(obj, cfg, cfg.stop_and_go)


def law(name: str) -> Callable[[Moments, LawContext], tuple[NDArray, NDArray]]:
    """The batched form of law ``name`` (a per-robot law wrapped)."""
    return _loaded_law(name)[0]


def has_batched_form(entry: Entry) -> bool:
    """Does ``entry`` have the batched form (loads a plugin to tell)?"""
    return (_loaded_estimator if entry.kind == "estimator" else _loaded_law)(entry.name)[1]


def is_builtin(controller: str, law: str) -> bool:
    """Are controller ``controller`` and law ``law`` both the project's own (not a plugin's code)?"""
    return estimators()[controller].source == BUILTIN and laws()[law].source == BUILTIN


def check_name(name: str, kind: str) -> str:
    """``name`` if an installed estimator (``kind = "controller"``) or law has it; UnknownName otherwise."""
    _entry(estimators() if kind == "controller" else laws(), name, kind)
    return name
