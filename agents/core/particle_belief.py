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

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from types import ModuleType

import numpy as np
from numpy.typing import NDArray

from .belief import BeliefSummary, Moments, Observations
from .estimator import Estimator
from . import kernel as _kernels
from .geometry import local_rotation, odom_to_relative_stacked, relative_to_odom, rotate_pairs_to_local, rotate_to_local
from .range_bearing import RangeBearingNoise
from .resampling import SCHEMES, effective_sample_size

DEFAULT_PARTICLES = 512
DEFAULT_WALK_SIGMA = 0.1  # [m / sqrt(s)]: ~0.14 m of unexplained neighbour motion per 2 s observation period
DEFAULT_RESAMPLE_THRESHOLD = 0.5  # resample when the effective sample size falls below this fraction of the particles


@dataclass
class ParticleState:
    """qx, qy: (A, K, P) float32 particle positions in the odometry frame [m]; w: (A, K, P) float32
    normalised weights; initialized: (A, K) bool; t_obs: (A, K) time of the latest observation [s];
    resamples: (A, K) int count of resampling events.

    qx and qy are the two halves of one (2, A, K, P) array, :attr:`q`, so that one numpy call moves,
    shifts or gathers both coordinates (a batch of one is dominated by the count of numpy calls)."""

    qx: NDArray[np.float32]
    qy: NDArray[np.float32]
    w: NDArray[np.float32]
    initialized: NDArray[np.bool_]
    t_obs: NDArray[np.float64]
    resamples: NDArray[np.int64]
    _scratch: dict[int, NDArray[np.float32]] = field(default_factory=dict, repr=False)
    # (q, qx, qy) while qx and qy are q's halves; a tuple, so code walking the state's arrays sees qx and qy only
    _joint: tuple[NDArray[np.float32], ...] = field(default=(), repr=False, compare=False)
    _blocks: "_Blocks | None" = field(default=None, repr=False, compare=False)

    @property
    def q(self) -> NDArray[np.float32]:
        """(2, A, K, P) float32: ``q[0] is qx``, ``q[1] is qy`` (joined into one array on first use when the
        state was built from two separate ones, or either was rebound)."""
        j = self._joint
        if j and j[1] is self.qx and j[2] is self.qy:
            return j[0]
        q = np.stack([self.qx, self.qy])
        self.qx, self.qy = q[0], q[1]
        self._joint = (q, self.qx, self.qy)
        return q

    def blocks(self) -> "_Blocks":
        """The views the per-particle passes work on, block by block of rows, made once for this state's arrays."""
        b = self._blocks
        if b is None or b.q is not self.q or b.w is not self.w or b.block != BLOCK_PARTICLES:
            b = self._blocks = _Blocks.make(self.q, self.w)
        return b

    def scratch(self, key: int, shape: tuple[int, ...], zeroed: bool = False) -> NDArray[np.float32]:
        """A float32 work buffer kept across steps (contents undefined; ``zeroed``: zeros when first made)."""
        buf = self._scratch.get(key)
        if buf is None or buf.shape != shape:
            buf = self._scratch[key] = (np.zeros if zeroed else np.empty)(shape, np.float32)
        return buf


# Rows of the batch processed together by the per-particle passes (Box-Muller and the moments): about this many
# particles per block, so that a block's arrays stay in the core's cache between the passes instead of streaming
# the whole batch through memory once per pass. Elementwise passes and per-slot reductions: any blocking gives
# the same numbers.
BLOCK_PARTICLES = 32768


def block_rows(row_particles: int, n_rows: int) -> int:
    """How many rows of ``row_particles`` (K x P) particles make one block: the fewest blocks of at most
    :data:`BLOCK_PARTICLES` particles (at least one row each), of equal size but for the last."""
    per_block = max(1, BLOCK_PARTICLES // max(1, row_particles))
    blocks = -(-n_rows // per_block)
    return max(1, -(-n_rows // max(1, blocks)))


@dataclass
class _Blocks:
    """A state's per-particle passes cut into blocks of rows, with every view they use made once (slicing an array
    costs about what a small numpy call does, and a robot's own batch of one is made of small calls).

    q, w: the state's (2, A, K, P) positions and (A, K, P) weights these are views of; block: the
    :data:`BLOCK_PARTICLES` they were cut for; rows: rows per block. local: per block (rows, q, w, work), work the
    views :func:`_local_block` computes in. :meth:`walk`: the uniforms of :meth:`ParticleBelief.predict` and
    their views per block (made on first use: a batch stepped with one generator per row never needs them).
    """

    q: NDArray[np.float32]
    w: NDArray[np.float32]
    block: int
    rows: int
    local: list[tuple[slice, NDArray, NDArray, tuple[NDArray, ...]]]
    _walk: tuple[NDArray[np.float32], list[tuple[NDArray, ...]]] | None = None

    @classmethod
    def make(cls, q: NDArray[np.float32], w: NDArray[np.float32]) -> "_Blocks":
        _, a, k, p = q.shape
        g = block_rows(k * p, a)
        work = np.empty((5, g, k, p), np.float32)  # dx, dy, unit x, unit y, 1/|d|
        local = []
        for a0 in range(0, max(a, 1), g):
            a1 = min(a, a0 + g)
            lb = work[:, : a1 - a0]
            local.append((slice(a0, a1), q[:, a0:a1], w[a0:a1], (lb[0:2], lb[2:4], lb[2], lb[3], lb[4], lb[:4])))
        return cls(q, w, BLOCK_PARTICLES, g, local)

    def walk(self) -> tuple[NDArray[np.float32], list[tuple[NDArray, ...]]]:
        """(2, A, K, P) float32 buffer for the uniforms, and per block (out (2, n, K, P), its halves u and phi,
        rho (n, K, P), q (2, n, K, P)) for Box-Muller and the move."""
        if self._walk is None:
            _, a, k, p = self.q.shape
            g = self.rows
            walk = np.empty(self.q.shape, np.float32)
            rho = np.empty((g, k, p), np.float32)
            blocks = []
            for a0 in range(0, max(a, 1), g):
                a1 = min(a, a0 + g)
                out = walk[:, a0:a1]
                blocks.append((out, out[0], out[1], rho[: a1 - a0], self.q[:, a0:a1]))
            self._walk = (walk, blocks)
        return self._walk


Draws = np.random.Generator | Sequence[np.random.Generator]  # one generator for the batch, or one per agent row

# x.any() and x.all() of a 1-D array, without the methods' Python wrappers (the same reductions; a small batch
# makes many of these calls per step)
_any = np.logical_or.reduce
_all = np.logical_and.reduce


def _by_agent(agents: NDArray) -> Iterator[tuple[int, NDArray[np.intp]]]:
    """(agent, positions of its events in order) for every agent in ``agents`` (M,), agents ascending."""
    if agents.size == 0:
        return
    first = int(agents[0])
    if _all(agents == first):
        yield first, np.arange(agents.size)
        return
    # a stable sort groups each agent's events, in their order (np.unique and a comparison per agent cost more)
    order = np.argsort(agents, kind="stable")
    ranked = agents[order]
    cuts = (np.flatnonzero(ranked[1:] != ranked[:-1]) + 1).tolist()
    for start, end in zip([0, *cuts], [*cuts, agents.size]):
        yield int(ranked[start]), order[start:end]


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


def box_muller(
    out: NDArray[np.float32], scale: np.float32 | NDArray[np.float32], r: NDArray[np.float32] | None = None
) -> tuple[NDArray, NDArray]:
    """Uniforms ``out`` (2, ...) in [0, 1) -> two N(0, sigma^2) halves, in place; ``scale = -2 sigma^2`` as float32,
    a scalar or broadcast against ``out[0]`` (a sigma per row). Elementwise: zeros stay zeros.

    ``out[0]`` becomes ``cos(2 pi u1) rho`` and ``out[1]`` ``sin(2 pi u1) rho``, ``rho = sqrt(scale log(1 - u0))``,
    returned as (x, y). r: an optional float32 work buffer shaped like ``out[0]`` (for rho).
    """
    u, phi = out[0], out[1]
    if r is None:
        r = np.empty(u.shape, np.float32)
    _box_muller(out, u, phi, r, scale)
    return u, phi


_TWO_PI = np.float32(2.0 * np.pi)


def _box_muller(out: NDArray, u: NDArray, phi: NDArray, r: NDArray, scale: np.float32 | NDArray) -> None:
    """:func:`box_muller` on views made by the caller: out (2, ...), u = out[0], phi = out[1], r like u."""
    _box_muller_into(u, phi, out, u, phi, r, scale)


def _box_muller_into(
    u: NDArray, phi: NDArray, out: NDArray, x: NDArray, y: NDArray, r: NDArray, scale: np.float32 | NDArray
) -> None:
    """Box-Muller of the uniforms ``u``, ``phi`` (...) into ``out`` (2, ...) with halves ``x = out[0]``, ``y = out[1]``
    (``u`` and ``phi`` may be those halves: in place); r: float32 work space like ``u`` (for rho)."""
    np.negative(u, r)
    np.log1p(r, r)  # log(1 - u), 1 - u in (0, 1]: never log(0)
    np.multiply(r, scale, r)
    np.sqrt(r, r)
    np.multiply(phi, _TWO_PI, y)
    np.cos(y, x)
    np.sin(y, y)
    np.multiply(out, r, out)  # both halves in one pass


def _contiguous(a: NDArray[np.float32]) -> NDArray[np.float32]:
    """``a`` as the kernel reads it (each cloud's particles side by side): itself when C-contiguous (the state's own
    arrays are), else a copy (a state whose weights were replaced by a strided array)."""
    return a if a.flags.c_contiguous else np.ascontiguousarray(a)


_EPS = np.float32(1e-18)
_ONE = np.float32(1.0)


def _local_block(q: NDArray, w: NDArray, o: NDArray, work: tuple[NDArray, ...]) -> NDArray:
    """:meth:`ParticleBelief._local_unit` on one block of n rows: q (2, n, K, P), w (n, K, P), o (2, n, 1, 1) float32;
    work: views of one (5, n, K, P) float32 buffer -- d = [dx, dy], u = [unit x, unit y], u[0], u[1], 1/|d|, and
    d and u as one (4, n, K, P) -> (4, n, K)."""
    d, u, u0, u1, inv, du = work
    np.subtract(q, o, d)  # dx, dy
    np.multiply(d, d, u)
    np.add(u0, u1, inv)  # np.hypot is exact but not vectorised for float32: 3x slower than this
    np.maximum(inv, _EPS, out=inv)  # (np.maximum takes its output by keyword only)
    np.sqrt(inv, inv)
    np.divide(_ONE, inv, inv)
    np.multiply(d, inv, u)  # unit x, unit y
    # one weighted reduction for all four quantities
    return np.einsum("akp,cakp->cak", w, du)


class ParticleBelief(Estimator):
    """Particle filter per neighbour; see the module docstring for the model choices."""

    name = "bayesian"

    def __init__(
        self,
        noise: RangeBearingNoise,
        n_particles: int = DEFAULT_PARTICLES,
        walk_sigma: float = DEFAULT_WALK_SIGMA,
        resample_threshold: float = DEFAULT_RESAMPLE_THRESHOLD,
        resampling: str = "systematic",
        max_obs_age: float | None = None,
        kernel: str | None = None,
    ) -> None:
        """kernel: ``auto``, ``numpy`` or ``compiled`` (see :mod:`agents.core.kernel`); None: ``$SWARM_KERNEL``, else auto."""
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
        # by name, so that the estimator pickles (an experiment's workers, a Dask sweep); the module is looked up per use
        self.kernel = _kernels.active(kernel)

    @property
    def _kernel(self) -> ModuleType | None:
        """The compiled kernel's module when this estimator runs on it, else None (the numpy reference)."""
        # the import is cached; selected() only when it failed, for its error (unpickled where it was not built)
        return None if self.kernel == "numpy" else _kernels.compiled_module() or _kernels.selected("compiled")

    def init_state(self, n_agents: int, n_slots: int) -> ParticleState:
        shape = (n_agents, n_slots, self.n_particles)
        q = np.zeros((2, *shape), np.float32)
        qx, qy = q[0], q[1]
        return ParticleState(
            qx=qx,
            qy=qy,
            w=np.full(shape, 1.0 / self.n_particles, np.float32),
            initialized=np.zeros((n_agents, n_slots), bool),
            t_obs=np.full((n_agents, n_slots), -np.inf),
            resamples=np.zeros((n_agents, n_slots), np.int64),
            _joint=(q, qx, qy),
        )

    def _walk_draws(self, state: ParticleState, dt: float, rng: np.random.Generator) -> tuple[np.float32, NDArray, list] | None:
        """The prediction's uniforms for a step of ``dt`` [s], drawn into the state's buffer: (scale = -2 sigma^2 as
        float32 [m^2], the (2, A, K, P) uniforms, their blocks), or None when the step does not move the particles."""
        if dt <= 0 or self.walk_sigma == 0:
            return None
        sigma = self.walk_sigma * math.sqrt(dt)
        walk, blocks = state.blocks().walk()
        rng.random(dtype=np.float32, out=walk)  # the x half, then the y half (as isotropic_gaussian_2d)
        return np.float32(-2.0 * sigma * sigma), walk, blocks

    def predict(self, state: ParticleState, dt: float, rng: np.random.Generator) -> None:
        draws = self._walk_draws(state, dt, rng)
        if draws is None:
            return
        scale, walk, blocks = draws
        kern = self._kernel
        if kern is not None:
            kern.walk(state.q, walk, scale)  # (2, A, K, P): each row's K x P particles are contiguous
            return
        for out, u, phi, rho, q in blocks:  # Box-Muller and the move, block by block while it is in cache
            _box_muller(out, u, phi, rho, scale)
            q += out

    def predict_moments(self, state: ParticleState, dt: float, rng: np.random.Generator, odom: NDArray, t: float) -> Moments:
        """With the compiled kernel, the walk and the moments pass in one call (the same numbers as the two; the
        kernel checks every argument before it moves a particle)."""
        kern = self._kernel
        if kern is None or not state.w.size:
            return super().predict_moments(state, dt, rng, odom, t)
        odom = np.asarray(odom, np.float64)
        draws = self._walk_draws(state, dt, rng)
        w = _contiguous(state.w)
        if draws is None:
            r = kern.moments(state.q, w, odom)
        else:
            r = kern.walk_moments(state.q, draws[1], draws[0], w, odom)
        return Moments.laid_out(r, self.fresh(state, t) & state.initialized)

    def predict_rows(self, state: ParticleState, dt: NDArray, rngs: Sequence[np.random.Generator], widths: NDArray) -> None:
        """Row ``i``'s noise: its own generator fills the uniforms of its ``widths[i]`` slots exactly as
        :meth:`predict` on its own (1, widths[i], P) state would (x half, then y half: one call for a full-width
        row), and Box-Muller turns them into steps block by block of rows (elementwise: the same numbers as
        alone; the padding holds zeros, which stay zeros; the rows not stepping are not moved)."""
        with np.errstate(invalid="ignore"):
            step = dt > 0
        if self.walk_sigma == 0 or not step.any():
            return
        q = state.q
        _, a, k, p = q.shape
        sigma = self.walk_sigma * np.sqrt(np.where(step, dt, 0.0))
        scale = (-2.0 * sigma * sigma).astype(np.float32)[:, None, None]
        g = block_rows(k * p, a)
        # a row's two halves side by side, so a full-width row draws them in one call; Box-Muller reads them from
        # there once and works on contiguous halves (2, rows, K, P) (on the side-by-side layout every pass would
        # run one inner loop per row: dearer than the draw call saved)
        draws = state.scratch(2, (g, 2, k, p))
        noise = state.scratch(5, (2, g, k, p))
        r = state.scratch(4, (g, k, p))
        moving, ws = step.tolist(), widths.tolist()  # Python lists: the loop below reads one entry per row
        kern = self._kernel
        for a0 in range(0, a, g):
            a1 = min(a, a0 + g)
            sub = moving[a0:a1]
            if not any(sub):
                continue
            n = a1 - a0
            d = draws[:n]
            for j, i in enumerate(range(a0, a1)):
                w = ws[i]
                if not sub[j]:
                    d[j] = 0.0  # not moved; zeros keep Box-Muller quiet
                elif w == k:
                    rngs[i].random(dtype=np.float32, out=d[j])
                else:
                    d[j, :, w:] = 0.0  # padding
                    if w:
                        rngs[i].random(dtype=np.float32, out=d[j, 0, :w])
                        rngs[i].random(dtype=np.float32, out=d[j, 1, :w])
            if kern is not None:
                # d's halves as (2, n, K, P) views (no copy; each row's K x P contiguous); a row with scale 0 is not moved
                kern.walk(q[:, a0:a1], d.transpose(1, 0, 2, 3), scale[a0:a1, 0, 0])
                continue
            out = noise[:, :n]
            _box_muller_into(d[:, 0], d[:, 1], out, out[0], out[1], r[:n], scale[a0:a1])
            if all(sub):
                q[:, a0:a1] += out
            else:
                sel = step[a0:a1]
                q[:, a0 + np.flatnonzero(sel)] += out[:, sel]

    def _update(self, state: ParticleState, obs: Observations, odom: NDArray, t: float, rng: Draws) -> None:
        seen = state.initialized[obs.agent, obs.slot]
        if _all(seen):  # the usual case: every cloud already initialised
            self._reweight(state, obs.agent, obs.slot, obs.z, odom, rng)
            return
        first = ~seen
        self._initialise(state, obs.agent[first], obs.slot[first], obs.z[first], odom, rng)
        if _any(seen):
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
        q = state.q[:, a, k]  # (2, M, P) float32 copy
        px, py = odom_to_relative_stacked(q, odom[a].astype(np.float32))
        e = np.sqrt(px * px + py * py)
        w = state.w[a, k] * self.noise.relative_likelihood(z[:, None, :], e, np.arctan2(py, px))
        total = np.add.reduce(w, axis=1, keepdims=True)  # w.sum(axis=1), without the method's Python wrapper
        # the likelihood is scaled so the best particle scores at least 1, so the total vanishes only when the weights
        # themselves have underflowed to zero where the reading is likely: restart this neighbour's cloud from
        # the reading rather than divide by zero. (A reading far outside a healthy cloud does not land here:
        # as in any bootstrap particle filter, the weight collapses onto the nearest particles.)
        lost = total[:, 0] <= 1e-300
        if _any(lost):
            self._initialise(state, a[lost], k[lost], z[lost], odom, rng)
            w[lost] = 1.0 / self.n_particles
            q[:, lost] = state.q[:, a[lost], k[lost]]
            total[lost] = 1.0
        w /= total
        low = effective_sample_size(w) < self.resample_threshold * self.n_particles
        if _any(low):
            idx = self._resample_rows(w[low], a[low], rng)
            rows = np.arange(idx.shape[0])[:, None]
            if _all(low):
                q = q[:, rows, idx]
                w[...] = 1.0 / self.n_particles
            else:
                q[:, low] = q[:, low][:, rows, idx]
                w[low] = 1.0 / self.n_particles
            state.resamples[a[low], k[low]] += 1
            state.q[:, a, k] = q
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
        """The numpy reference's weighted E[q - o] and E[(q - o)/|q - o|] in the odometry frame, stacked (4, A, K)
        float32: mean dx, mean dy, mean unit x, mean unit y, computed block by block of rows (see
        :data:`BLOCK_PARTICLES`)."""
        b = state.blocks()
        o = odom.astype(np.float32)[:, :2].T[:, :, None, None]  # (2, A, 1, 1): the robot's position
        if len(b.local) == 1:
            _, q, w, work = b.local[0]
            return _local_block(q, w, o, work)
        _, a, k, _ = b.q.shape
        out = np.empty((4, a, k), np.float32)
        for rows, q, w, work in b.local:
            out[:, rows] = _local_block(q, w, o[:, rows], work)
        return out

    def _rotated(self, state: ParticleState, odom: NDArray) -> NDArray:
        """(4, A, K) float64 [E px, E sin a, E cos a, E py] in the robot frame: the compiled kernel's one call, or the
        numpy reference's moments pass and rotation (the same rotation, in the same order: see ``_kernel.moments``)."""
        kern = self._kernel
        if kern is not None and state.w.size:
            return kern.moments(state.q, _contiguous(state.w), odom)
        m = self._local_unit(state, odom).astype(np.float64)
        th = odom[:, 2, None]
        c, s = np.cos(th), np.sin(th)
        # rotate the odometry-frame means into the robot frame, R(-theta), both vectors (mean offset, mean unit) at
        # once (the products and sums of geometry.rotate_to_local), into one array laid out [px, sin_a, cos_a, py]
        # so that the rendezvous law finds px and sin_a side by side
        r = np.empty(m.shape)
        rotate_pairs_to_local(m, c, s, r[0::2], r[3::-2])  # (px, cos_a) into r[0], r[2]; (py, sin_a) into r[3], r[1]
        return r

    def moments(self, state: ParticleState, odom: NDArray, t: float) -> Moments:
        r = self._rotated(state, np.asarray(odom, np.float64))
        return Moments.laid_out(r, self.fresh(state, t) & state.initialized)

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
