"""The Bayesian estimator: a particle filter per neighbour (Algorithm 1, Eq. 11 and Eq. 12).

Each neighbour's relative position is a cloud of P particles (512 in the paper) with weights.

- Prediction (Eq. 11): the robot's own motion moves every particle rigidly, and the unknown
  motion of the neighbour adds a Gaussian random walk ``Sigma_m = walk_sigma^2 dt I``.
  The particles are stored in the robot's odometry frame, where the robot's own motion is already
  accounted for by the change of its odometry pose; because ``Sigma_m`` is isotropic it is the same
  in every frame, so prediction is one noise draw per particle and no rotation.
- Update (Eq. 12): weights times ``pdf_z(z - x)`` in (range, bearing), the bearing difference wrapped.
- Initialisation (not stated in the paper): P draws from the first observation's own noise model,
  ``(e, a) ~ N(z, Sigma_z)``, placed at the robot's pose of that moment.
- Resampling (not stated): systematic, when the effective sample size falls below
  ``resample_threshold * P``, with the injected generator (see :mod:`agents.core.resampling`).
- Restart (not stated): when every weight of a cloud underflows to zero where a reading is likely
  (the cloud has lost its neighbour), that neighbour's cloud is initialised again from the reading.
- Own motion: the change of the robot's *measured* odometry, i.e. the executed (speed-limited)
  twist; the paper's Eq. 11 writes the commanded twist. On a real robot the encoders are what is
  known; in simulation the two differ only while the Khepera III limit clips a command.

Particles are float32: at arena scale (metres) that is sub-micrometre resolution, and it halves
the memory traffic of the per-step pass, which dominates the cost of a thousand-run batch.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .belief import BeliefSummary, Moments, Observations
from .estimator import Estimator
from .geometry import local_rotation, odom_to_relative, relative_to_odom, rotate_to_local
from .range_bearing import RangeBearingNoise
from .resampling import SCHEMES, effective_sample_size

DEFAULT_PARTICLES = 512
DEFAULT_WALK_SIGMA = 0.1  # [m / sqrt(s)]: ~0.14 m of unexplained neighbour motion per 2 s observation period


@dataclass
class ParticleState:
    """qx, qy: (A, K, P) float32 particle positions in the odometry frame [m]; w: (A, K, P) float32
    normalised weights; initialized: (A, K) bool; t_obs: (A, K) time of the latest observation [s];
    resamples: (A, K) int count of resampling events."""

    qx: NDArray[np.float32]
    qy: NDArray[np.float32]
    w: NDArray[np.float32]
    initialized: NDArray[np.bool_]
    t_obs: NDArray[np.float64]
    resamples: NDArray[np.int64]
    _scratch: dict[int, NDArray[np.float32]] = field(default_factory=dict, repr=False)

    def scratch(self, key: int, shape: tuple[int, ...], zeroed: bool = False) -> NDArray[np.float32]:
        """A float32 work buffer kept across steps (contents undefined; ``zeroed``: zeros when first made)."""
        buf = self._scratch.get(key)
        if buf is None or buf.shape != shape:
            buf = self._scratch[key] = (np.zeros if zeroed else np.empty)(shape, np.float32)
        return buf


Draws = np.random.Generator | Sequence[np.random.Generator]  # one generator for the batch, or one per agent row


def _by_agent(agents: NDArray) -> Iterator[tuple[int, NDArray[np.intp]]]:
    """(agent, positions of its events in order) for every agent in ``agents`` (M,), agents ascending."""
    if agents.size == 0:
        return
    first = int(agents[0])
    if (agents == first).all():
        yield first, np.arange(agents.size)
        return
    for agent in np.unique(agents):
        yield int(agent), np.flatnonzero(agents == agent)


def isotropic_gaussian_2d(
    rng: np.random.Generator, shape: tuple[int, ...], sigma: float, out: NDArray[np.float32] | None = None
) -> tuple[NDArray, NDArray]:
    """Two independent N(0, sigma^2) float32 arrays of ``shape`` by the Box-Muller transform.

    Box-Muller yields an exact 2-D isotropic Gaussian from two uniforms and, vectorised in float32,
    is about 3x faster here than the generator's own ziggurat ``standard_normal``. ``out``, a
    (2, *shape) float32 buffer, is filled and returned as its two halves (no allocation: fresh
    multi-megabyte arrays each step cost page faults that double the step time).
    """
    if out is None:
        out = np.empty((2, *shape), np.float32)
    rng.random(dtype=np.float32, out=out)
    return box_muller(out, np.float32(-2.0 * sigma * sigma))


def box_muller(out: NDArray[np.float32], scale: np.float32 | NDArray[np.float32]) -> tuple[NDArray, NDArray]:
    """Uniforms ``out`` (2, ...) in [0, 1) -> two N(0, sigma^2) halves, in place; ``scale = -2 sigma^2`` as float32,
    a scalar or broadcast against ``out[0]`` (a sigma per row). Elementwise: zeros stay zeros."""
    r, phi = out[0], out[1]
    np.negative(r, out=r)
    np.log1p(r, out=r)  # log(1 - u), 1 - u in (0, 1]: never log(0)
    r *= scale
    np.sqrt(r, out=r)
    phi *= np.float32(2.0 * np.pi)
    s = np.sin(phi)
    np.cos(phi, out=phi)
    phi *= r
    s *= r
    r[...] = s
    return phi, r


class ParticleBelief(Estimator):
    """Particle filter per neighbour; see the module docstring for the model choices."""

    name = "bayesian"

    def __init__(
        self,
        noise: RangeBearingNoise,
        n_particles: int = DEFAULT_PARTICLES,
        walk_sigma: float = DEFAULT_WALK_SIGMA,
        resample_threshold: float = 0.5,
        resampling: str = "systematic",
        max_obs_age: float | None = None,
    ) -> None:
        super().__init__(max_obs_age)
        if int(n_particles) < 1:
            raise ValueError(f"particles must be >= 1, got {n_particles}")
        if not walk_sigma >= 0:
            raise ValueError(f"walk_sigma must be >= 0 m/sqrt(s), got {walk_sigma}")
        if not 0.0 <= resample_threshold <= 1.0:
            raise ValueError(f"resample_threshold must be in [0, 1], got {resample_threshold}")
        if resampling not in SCHEMES:
            raise ValueError(f"resampling must be one of {sorted(SCHEMES)}, got {resampling!r}")
        self.noise = noise
        self.n_particles = int(n_particles)
        self.walk_sigma = float(walk_sigma)
        self.resample_threshold = float(resample_threshold)
        self.resampling = resampling
        self._resample = SCHEMES[resampling]

    def init_state(self, n_agents: int, n_slots: int) -> ParticleState:
        shape = (n_agents, n_slots, self.n_particles)
        return ParticleState(
            qx=np.zeros(shape, np.float32),
            qy=np.zeros(shape, np.float32),
            w=np.full(shape, 1.0 / self.n_particles, np.float32),
            initialized=np.zeros((n_agents, n_slots), bool),
            t_obs=np.full((n_agents, n_slots), -np.inf),
            resamples=np.zeros((n_agents, n_slots), np.int64),
        )

    def predict(self, state: ParticleState, dt: float, rng: np.random.Generator) -> None:
        if dt <= 0 or self.walk_sigma == 0:
            return
        buf = state.scratch(0, (2, *state.qx.shape))
        nx, ny = isotropic_gaussian_2d(rng, state.qx.shape, self.walk_sigma * np.sqrt(dt), out=buf)
        state.qx += nx
        state.qy += ny

    def predict_rows(self, state: ParticleState, dt: NDArray, rngs: Sequence[np.random.Generator], widths: NDArray) -> None:
        """Row ``i``'s noise: its own generator fills the uniforms of its ``widths[i]`` slots exactly as
        :meth:`predict` on its own (1, widths[i], P) state would (x half, then y half), and one Box-Muller
        pass over the batch turns them into steps (elementwise: the same numbers as alone; the padding
        and the rows not stepping hold zeros, which stay zeros)."""
        with np.errstate(invalid="ignore"):
            step = dt > 0
        if self.walk_sigma == 0 or not step.any():
            return
        buf = state.scratch(2, (2, *state.qx.shape), zeroed=True)
        if not step.all():
            buf[:, ~step] = 0.0
        for i in np.flatnonzero(step):
            w = int(widths[i])
            if w:
                rngs[i].random(dtype=np.float32, out=buf[0, i, :w])
                rngs[i].random(dtype=np.float32, out=buf[1, i, :w])
        sigma = self.walk_sigma * np.sqrt(np.where(step, dt, 0.0))
        scale = (-2.0 * sigma * sigma).astype(np.float32)[:, None, None]
        nx, ny = box_muller(buf, scale)
        if step.all():
            state.qx += nx
            state.qy += ny
        else:
            state.qx[step] += nx[step]
            state.qy[step] += ny[step]

    def _update(self, state: ParticleState, obs: Observations, odom: NDArray, t: float, rng: Draws) -> None:
        first = ~state.initialized[obs.agent, obs.slot]
        if not first.any():
            self._reweight(state, obs.agent, obs.slot, obs.z, odom, rng)
            return
        self._initialise(state, obs.agent[first], obs.slot[first], obs.z[first], odom, rng)
        seen = ~first
        if seen.any():
            self._reweight(state, obs.agent[seen], obs.slot[seen], obs.z[seen], odom, rng)

    def _initialise(self, state: ParticleState, a: NDArray, k: NDArray, z: NDArray, odom: NDArray, rng: Draws) -> None:
        if isinstance(rng, np.random.Generator):
            self._initialise_from(state, a, k, z, odom, rng)
            return
        for agent, pos in _by_agent(a):  # each agent's clouds from its own generator, in its own order
            self._initialise_from(state, a[pos], k[pos], z[pos], odom, rng[agent])

    def _initialise_from(self, state: ParticleState, a: NDArray, k: NDArray, z: NDArray, odom: NDArray, rng: np.random.Generator) -> None:
        m, p = len(a), self.n_particles
        draws = z[:, None, :] + self.noise.sample(rng, (m, p))
        e = np.abs(draws[..., 0])
        qx, qy = relative_to_odom(e * np.cos(draws[..., 1]), e * np.sin(draws[..., 1]), odom[a])
        state.qx[a, k] = qx
        state.qy[a, k] = qy
        state.w[a, k] = 1.0 / p
        state.initialized[a, k] = True

    def _reweight(self, state: ParticleState, a: NDArray, k: NDArray, z: NDArray, odom: NDArray, rng: Draws) -> None:
        qx, qy = state.qx[a, k], state.qy[a, k]  # (M, P) float32 copies
        px, py = odom_to_relative(qx, qy, odom[a].astype(np.float32))
        e = np.sqrt(px * px + py * py)
        w = state.w[a, k] * self.noise.relative_likelihood(z[:, None, :], e, np.arctan2(py, px))
        total = w.sum(axis=1, keepdims=True)
        # the likelihood is scaled so the best particle scores at least 1, so the total vanishes only when the weights
        # themselves have underflowed to zero where the reading is likely: restart this neighbour's cloud from
        # the reading rather than divide by zero. (A reading far outside a healthy cloud does not land here:
        # as in any bootstrap particle filter, the weight collapses onto the nearest particles.)
        lost = total[:, 0] <= 1e-300
        if lost.any():
            self._initialise(state, a[lost], k[lost], z[lost], odom, rng)
            w[lost] = 1.0 / self.n_particles
            qx[lost], qy[lost] = state.qx[a[lost], k[lost]], state.qy[a[lost], k[lost]]
            total[lost] = 1.0
        w /= total
        low = effective_sample_size(w) < self.resample_threshold * self.n_particles
        if low.any():
            idx = self._resample_rows(w[low], a[low], rng)
            rows = np.arange(idx.shape[0])[:, None]
            qx[low] = qx[low][rows, idx]
            qy[low] = qy[low][rows, idx]
            w[low] = 1.0 / self.n_particles
            state.resamples[a[low], k[low]] += 1
            state.qx[a, k] = qx
            state.qy[a, k] = qy
        state.w[a, k] = w

    def _resample_rows(self, w: NDArray, agents: NDArray, rng: Draws) -> NDArray[np.intp]:
        """Resampling indices for the rows of ``w`` (M, P); with one generator per agent, each agent's rows are
        resampled on their own (the row-wise search offsets rows by their index: alone, as in its own core)."""
        if isinstance(rng, np.random.Generator):
            return self._resample(w, rng)
        idx = np.empty(w.shape, np.intp)
        for agent, pos in _by_agent(agents):
            idx[pos] = self._resample(w[pos], rng[agent])
        return idx

    def _local_unit(self, state: ParticleState, odom: NDArray) -> NDArray:
        """Weighted E[q - o] and E[(q - o)/|q - o|] in the odometry frame, stacked (4, A, K):
        mean dx, mean dy, mean unit x, mean unit y."""
        o = odom.astype(np.float32)
        buf = state.scratch(1, (5, *state.qx.shape))
        dx, dy, ux, uy, inv = buf[0], buf[1], buf[2], buf[3], buf[4]
        np.subtract(state.qx, o[:, 0, None, None], out=dx)
        np.subtract(state.qy, o[:, 1, None, None], out=dy)
        np.multiply(dx, dx, out=inv)
        np.multiply(dy, dy, out=ux)
        inv += ux  # np.hypot is exact but not vectorised for float32: 3x slower than this
        np.maximum(inv, np.float32(1e-18), out=inv)
        np.sqrt(inv, out=inv)
        np.divide(np.float32(1.0), inv, out=inv)
        np.multiply(dx, inv, out=ux)
        np.multiply(dy, inv, out=uy)
        # one weighted reduction for all four quantities
        return np.einsum("akp,cakp->cak", state.w, buf[:4])

    def moments(self, state: ParticleState, odom: NDArray, t: float) -> Moments:
        m = self._local_unit(state, odom).astype(np.float64)
        c, s = np.cos(odom[:, 2, None]), np.sin(odom[:, 2, None])
        # rotate the odometry-frame means into the robot frame, R(-theta)
        px, py = rotate_to_local(m[0], m[1], c, s)
        cos_a, sin_a = rotate_to_local(m[2], m[3], c, s)
        return Moments(
            px=px,
            py=py,
            cos_a=cos_a,
            sin_a=sin_a,
            valid=self.fresh(state, t) & state.initialized,
        )

    def summary(self, state: ParticleState, odom: NDArray, t: float) -> BeliefSummary:
        """Weighted mean and covariance (float64) taken in the odometry frame, then moved into the robot frame:
        the change of frame is rigid, so it commutes with both and no particle is rotated (8x cheaper than
        rotating every particle and a three-operand einsum; the same numbers to about 1e-13)."""
        f64 = np.float64
        w, qx, qy = state.w, state.qx, state.qy
        sw = np.einsum("akp->ak", w, dtype=f64)
        mx = np.einsum("akp,akp->ak", w, qx, dtype=f64)
        my = np.einsum("akp,akp->ak", w, qy, dtype=f64)
        dx = qx - mx[..., None]
        dy = qy - my[..., None]
        wdx = w * dx
        cxx = np.einsum("akp,akp->ak", wdx, dx)
        cxy = np.einsum("akp,akp->ak", wdx, dy)
        np.multiply(w, dy, out=dx)  # w dy, in dx's memory
        cyy = np.einsum("akp,akp->ak", dx, dy)
        c, s = np.cos(odom[:, 2, None]), np.sin(odom[:, 2, None])
        # sum_p w (q - o) (the weights sum to 1 only to float32 precision: as the particles' own mean would be)
        rx, ry = rotate_to_local(mx - odom[:, 0, None] * sw, my - odom[:, 1, None] * sw, c, s)
        cov_q = np.stack([np.stack([cxx, cxy], -1), np.stack([cxy, cyy], -1)], -2)
        rot = local_rotation(odom[:, 2])[:, None]  # R(-theta), (A, 1, 2, 2)
        cov = rot @ cov_q @ np.swapaxes(rot, -1, -2)
        return BeliefSummary(
            mean=np.stack([rx, ry], axis=-1), cov=cov, ess=effective_sample_size(w), valid=self.fresh(state, t) & state.initialized
        )
