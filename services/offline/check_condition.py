"""Numerical check of condition (ii) of Theorems 2 and 3: ``E_eps[u~_i] * u_i >= 0``.

The paper notes the expectation of the control under the noise is usually intractable "but it is
possible to use numerical approximation": this module does it. Over G random geometries (robot i
at the origin heading along x, K neighbours placed uniformly in a square of side ``arena`` around it),
it draws D independent noise histories, runs the same :class:`agents.core.agent_step.AgentCore`
as a robot (``observations`` readings per neighbour of the static geometry, then one control
step), and compares the Monte Carlo mean of the forward command with the noise-free one: the same
control law on the true relative positions (Eq. 6 for rendezvous).

A geometry *violates* the condition when ``E[u~] * u < 0`` by more than three standard errors.
Geometries with ``|u| < u_min`` (the noise-free robot barely moves: sign undefined) are not judged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agents.core.agent_step import AgentConfig, AgentCore, control
from agents.core.belief import Moments, Observations
from agents.core.range_bearing import RangeBearingNoise


@dataclass
class ConditionReport:
    """Per geometry: noise-free u (G,), E[u~] (G,), its standard error (G,), neighbours (G, K, 2) as (e, alpha);
    omega and E[omega~] likewise (reported, not part of the condition)."""

    controller: str
    u: NDArray
    mean_u: NDArray
    se_u: NDArray
    omega: NDArray
    mean_omega: NDArray
    neighbors: NDArray
    judged: NDArray[np.bool_]
    violated: NDArray[np.bool_]
    draws: int

    @property
    def fraction_violated(self) -> float:
        return float(self.violated.sum() / max(1, self.judged.sum()))

    def worst(self) -> int:
        """Index of the geometry with the smallest ``E[u~] u / u^2`` among judged ones."""
        ratio = np.where(self.judged, self.mean_u * self.u / np.maximum(self.u**2, 1e-300), np.inf)
        return int(np.argmin(ratio))

    def ratio(self, g: int) -> float:
        return float(self.mean_u[g] * self.u[g] / self.u[g] ** 2)

    def omega_sign_agreement(self) -> float:
        ok = np.sign(self.mean_omega) == np.sign(self.omega)
        big = np.abs(self.omega) > 1e-3
        return float(ok[big & self.judged].mean()) if (big & self.judged).any() else float("nan")


def check_condition(
    cfg: AgentConfig,
    rng: np.random.Generator,
    n_neighbors: int = 3,
    geometries: int = 1000,
    draws: int = 500,
    observations: int = 1,
    arena: float = 3.0,
    u_min: float = 1e-3,
    obs_period: float = 2.0,
    formation_distance: float | None = None,
) -> ConditionReport:
    """Run the check; ``cfg.noise`` is both the true noise and the agents' model of it.

    The control is the configured law (``cfg.law``), through the same function the agent calls;
    the formation law needs ``formation_distance`` [m], the desired distance to every neighbour.
    """
    if geometries < 1 or draws < 2 or observations < 1 or n_neighbors < 1:
        raise ValueError("need geometries >= 1, draws >= 2, observations >= 1 and neighbours >= 1")
    noise: RangeBearingNoise = cfg.noise
    k = n_neighbors
    xy = rng.uniform(-arena / 2, arena / 2, (geometries, k, 2))
    e = np.hypot(xy[..., 0], xy[..., 1])
    alpha = np.arctan2(xy[..., 1], xy[..., 0])
    distance = None if formation_distance is None else np.full((geometries, k), formation_distance)
    # the noise-free control: the configured law on the true relative positions (a belief that is a point)
    exact = Moments(px=xy[..., 0], py=xy[..., 1], cos_a=np.cos(alpha), sin_a=np.sin(alpha), valid=np.ones((geometries, k), bool))
    u, omega = control(cfg, exact, distance)
    # batch: geometry-major, D agents per geometry, all static at the origin
    a = geometries * draws
    core = AgentCore(_without_stop_and_go(cfg), np.ones((a, k), bool), None if distance is None else np.repeat(distance, draws, axis=0))
    odom = np.zeros((a, 3))
    e_b = np.repeat(e, draws, axis=0)
    alpha_b = np.repeat(alpha, draws, axis=0)
    agent_idx = np.repeat(np.arange(a), k)
    slot_idx = np.tile(np.arange(k), a)
    out = None
    for n in range(observations):
        z = noise.observe(e_b, alpha_b, rng)  # (a, k, 2)
        out = core.step(n * obs_period, odom, Observations(agent_idx, slot_idx, z.reshape(-1, 2)), rng)
    assert out is not None
    ut = out.u.reshape(geometries, draws)
    wt = out.omega.reshape(geometries, draws)
    mean_u = ut.mean(axis=1)
    se_u = ut.std(axis=1, ddof=1) / np.sqrt(draws)
    judged = np.abs(u) >= u_min
    violated = judged & (mean_u * np.sign(u) < -3.0 * se_u)
    return ConditionReport(
        controller=cfg.controller,
        u=u,
        mean_u=mean_u,
        se_u=se_u,
        omega=omega,
        mean_omega=wt.mean(axis=1),
        neighbors=np.stack([e, alpha], axis=-1),
        judged=judged,
        violated=violated,
        draws=draws,
    )


def _without_stop_and_go(cfg: AgentConfig) -> AgentConfig:
    from dataclasses import replace

    return replace(cfg, max_obs_age=None)


def format_report(rep: ConditionReport) -> str:
    n_j = int(rep.judged.sum())
    lines = [
        f"controller {rep.controller}: {rep.u.size} geometries x {rep.draws} noise draws",
        f"condition (ii), E[u~]*u >= 0: violated in {100 * rep.fraction_violated:.2f}% of geometries "
        f"({int(rep.violated.sum())} of {n_j} judged; {rep.u.size - n_j} with |u| below threshold)",
    ]
    if n_j:
        g = rep.worst()
        nb = ", ".join(f"({e:.2f} m, {a:+.2f} rad)" for e, a in rep.neighbors[g])
        lines.append(
            f"worst case: E[u~]*u/u^2 = {rep.ratio(g):+.3f} (u = {rep.u[g]:+.4f} m/s, "
            f"E[u~] = {rep.mean_u[g]:+.4f} +/- {rep.se_u[g]:.4f} m/s) with neighbours (e, alpha) = {nb}"
        )
        ratios = rep.mean_u[rep.judged] * rep.u[rep.judged] / rep.u[rep.judged] ** 2
        lines.append(
            f"E[u~]/u over judged geometries: median {np.median(ratios):.3f}, 5th percentile {np.percentile(ratios, 5):.3f}"
        )
    lines.append(f"omega: E[omega~] has the sign of the noise-free omega in {100 * rep.omega_sign_agreement():.1f}% of geometries")
    return "\n".join(lines)
