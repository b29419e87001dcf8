"""The range-and-bearing observation model (Eq. 2) and its Gaussian noise ``pdf_z`` (Eq. 12).

An observation of neighbour j by robot i is ``z_ij = [range e_ij [m], bearing alpha_ij [rad]]``,
the bearing measured in robot i's frame (0 = straight ahead, counter-clockwise positive),
wrapped to (-pi, pi].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .geometry import to_local, wrap_angle

# The covariance the paper measured on the EPFL range-and-bearing board (Fig. 5), [m^2, m rad; m rad, rad^2].
PAPER_MEASURED_COVARIANCE = ((0.0221, -0.0011), (-0.0011, 0.0196))


def range_bearing(pose_i: NDArray, pose_j: NDArray) -> tuple[NDArray, NDArray]:
    """Noise-free range [m] and bearing [rad] of robot j seen from robot i (Eq. 2 without eps_z).

    pose_i, pose_j: (..., 3) broadcastable -> (e, alpha), each (...).
    """
    dx = pose_j[..., 0] - pose_i[..., 0]
    dy = pose_j[..., 1] - pose_i[..., 1]
    e = np.hypot(dx, dy)
    alpha = wrap_angle(np.arctan2(dy, dx) - pose_i[..., 2])
    return e, alpha


def relative_position(pose_i: NDArray, pose_j: NDArray) -> tuple[NDArray, NDArray]:
    """Position of robot j in robot i's frame, ``p = e [cos a, sin a]`` [m]; shapes as :func:`range_bearing`."""
    return to_local(pose_j[..., 0] - pose_i[..., 0], pose_j[..., 1] - pose_i[..., 1], pose_i[..., 2])


def check_finite_observation(z: NDArray, what: str = "observation") -> None:
    """Reject NaN/inf or negative ranges at the core's boundary with a clear error.

    z: (..., 2) of [range [m], bearing [rad]].
    """
    z = np.asarray(z)
    if z.shape[-1:] != (2,):
        raise ValueError(f"{what}: expected [..., 2] = [range, bearing], got shape {z.shape}")
    if np.logical_and.reduce(np.isfinite(z), axis=None) and np.logical_and.reduce(z[..., 0] >= 0, axis=None):
        return  # (x.all() without the method's Python wrapper: this runs on every reading)
    if not np.all(np.isfinite(z)):
        bad = np.argwhere(~np.isfinite(z))[0]
        raise ValueError(f"{what}: non-finite value {z[tuple(bad)]!r} at index {tuple(int(b) for b in bad)}")
    bad = np.argwhere(z[..., 0] < 0)[0]
    raise ValueError(f"{what}: negative range {z[(*bad, 0)]!r} m at index {tuple(int(b) for b in bad)}")


@dataclass(frozen=True)
class RangeBearingNoise:
    """Zero-mean Gaussian noise on [range, bearing] with a full 2x2 covariance ``Sigma`` [m^2, m rad; m rad, rad^2].

    Build it with :meth:`diagonal` (``sigma_range`` [m], ``sigma_bearing`` [rad]) or :meth:`full`.
    """

    covariance: tuple[tuple[float, float], tuple[float, float]]
    _chol: NDArray = field(init=False, repr=False, compare=False)
    _inv: NDArray = field(init=False, repr=False, compare=False)
    _inv_scalars: dict = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        cov = np.asarray(self.covariance, dtype=np.float64)
        if cov.shape != (2, 2) or not np.all(np.isfinite(cov)):
            raise ValueError(f"noise covariance must be a finite 2x2 matrix, got {self.covariance!r}")
        if not np.allclose(cov, cov.T):
            raise ValueError(f"noise covariance must be symmetric, got {self.covariance!r}")
        if np.any(np.linalg.eigvalsh(cov) <= 0):
            raise ValueError(f"noise covariance must be positive definite, got {self.covariance!r}")
        object.__setattr__(self, "_chol", np.linalg.cholesky(cov))
        object.__setattr__(self, "_inv", np.linalg.inv(cov))
        # Sigma^-1 entries as scalars of each float type, for the per-particle likelihood
        inv = np.linalg.inv(cov)
        consts = {t: tuple(t(v) for v in (inv[0, 0], inv[0, 1], inv[1, 1])) for t in (np.float32, np.float64)}
        object.__setattr__(self, "_inv_scalars", consts)

    @classmethod
    def diagonal(cls, sigma_range: float, sigma_bearing: float) -> "RangeBearingNoise":
        if not (sigma_range > 0 and sigma_bearing > 0):
            raise ValueError(f"sigma_range and sigma_bearing must be > 0, got {sigma_range}, {sigma_bearing}")
        try:
            variances = (sigma_range**2, sigma_bearing**2)
        except OverflowError:  # a float's ** raises rather than giving inf (sigma above ~1.3e154)
            raise ValueError(f"sigma_range and sigma_bearing must be finite when squared, got {sigma_range}, {sigma_bearing}") from None
        return cls(((variances[0], 0.0), (0.0, variances[1])))

    @classmethod
    def full(cls, covariance: ArrayLike) -> "RangeBearingNoise":
        c = np.asarray(covariance, dtype=np.float64)
        return cls(((float(c[0, 0]), float(c[0, 1])), (float(c[1, 0]), float(c[1, 1]))))

    @property
    def sigma_range(self) -> float:
        return float(np.sqrt(self.covariance[0][0]))

    @property
    def sigma_bearing(self) -> float:
        return float(np.sqrt(self.covariance[1][1]))

    @property
    def chol(self) -> NDArray:
        """Lower Cholesky factor L, ``L @ L.T == covariance``; (2, 2)."""
        return self._chol

    def sample(self, rng: np.random.Generator, shape: tuple[int, ...]) -> NDArray:
        """Draw noise ``eps_z``: (*shape, 2) of [range [m], bearing [rad]]."""
        n = rng.standard_normal((*shape, 2))
        return n @ self._chol.T

    def observe(self, e: NDArray, alpha: NDArray, rng: np.random.Generator) -> NDArray:
        """Noisy observation (Eq. 2) of true range ``e`` and bearing ``alpha`` (same shape S) -> (*S, 2).

        The bearing is wrapped to (-pi, pi]. The range is kept as measured, except that a negative
        draw is reflected to its absolute value: a range sensor never reports a negative distance.
        """
        eps = self.sample(rng, np.shape(e))
        z = np.empty_like(eps)
        z[..., 0] = np.abs(e + eps[..., 0])
        z[..., 1] = wrap_angle(alpha + eps[..., 1])
        return z

    def log_likelihood(self, z: NDArray, e: NDArray, alpha: NDArray) -> NDArray:
        """``log pdf_z(z - x)`` up to a constant (Eq. 12), the bearing difference wrapped.

        The sensor reports ``|e + eps_e|`` (see :meth:`observe`), so the range likelihood is the folded
        normal: the reading ``z_e`` came either from ``e + eps_e = z_e`` or from ``e + eps_e = -z_e``.
        Far from the robot the second branch vanishes; near it (after a rendezvous, with the paper's
        0.5 m range noise) it removes the outward bias a plain Gaussian likelihood would have.

        z: (..., 2) broadcast against particle ranges/bearings ``e``, ``alpha`` (...) -> (...).
        """
        da = wrap_angle(z[..., 1] - alpha)
        direct = self._quadratic(z[..., 0] - e, da)
        folded = self._quadratic(-z[..., 0] - e, da)
        return np.logaddexp(direct, folded)

    def relative_likelihood(self, z: NDArray, e: NDArray, alpha: NDArray) -> NDArray:
        """``pdf_z`` of :meth:`log_likelihood` up to a factor per row: (M, P) -> (M, P).

        Each row is scaled so that the larger of its two branches (direct and folded) peaks at 1 over
        the particles; their sum, the folded likelihood, is therefore in (0, 2] at the best particle
        (2 where both branches are equally likely, a neighbour at the robot's position). What a weight
        update needs, without a log/exp round trip and safe from underflow. Keeps the
        dtype of ``e`` (float32 particles stay float32). The folded branch differs from the direct one
        by ``t = -2 z_e (a e - b d_alpha)`` (``[[a, b], [b, d]] = Sigma^-1``); where ``t < -40`` for every
        particle its contribution is below 1e-17 of the direct one and it is skipped.
        """
        dt = e.dtype
        ze = z[..., 0].astype(dt)
        da = z[..., 1].astype(dt) - alpha
        da = wrap_angle(da)
        de = ze - e
        a, b, d = self._inv_scalars[dt.type]
        both = np.empty((2, *de.shape), dt)  # the direct branch, then the folded one
        q = np.multiply(de, de, both[0])
        q *= a * -0.5
        if b != 0:
            q -= b * de * da
        q -= (d * 0.5) * da * da
        t = a * e
        if b != 0:
            t -= b * da
        t *= ze * -2.0
        if np.maximum.reduce(t, axis=None) <= -40.0:
            q -= np.maximum.reduce(q, axis=-1, keepdims=True)
            return np.exp(q, out=q)
        np.add(q, t, both[1])  # side by side: one call shifts both branches, one exponentiates both
        top = np.maximum.reduce(both, axis=(0, -1))[..., None]  # the larger branch's peak, per row (max is exact)
        both -= top
        np.exp(both, out=both)
        out = both[0]
        out += both[1]
        return out

    def _quadratic(self, de: NDArray, da: NDArray) -> NDArray:
        a, b, d = self._inv[0, 0], self._inv[0, 1], self._inv[1, 1]
        return -0.5 * (a * de * de + 2.0 * b * de * da + d * da * da)
