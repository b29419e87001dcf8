"""Resampling schemes for particle filters, vectorised over rows and driven by an injected generator.

Why not ``filterpy.monte_carlo``: its resamplers draw from numpy's *global* RNG (no generator
argument, so runs could not be reproduced from the run's seed), ``systematic_resample`` and
``stratified_resample`` raise IndexError when the weights sum to slightly less than 1 in floating
point, ``residual_resample`` is wrong (filterpy issue 290), and all work on one filter at a time.
Here each row of ``weights`` is one filter; the cumulative sum is renormalised and its last entry
pinned to exactly 1, so a draw can never fall past the end.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def effective_sample_size(weights: NDArray) -> NDArray:
    """``1 / sum w^2`` of normalised weights (..., P) -> (...)."""
    return 1.0 / np.einsum("...p,...p->...", weights, weights, dtype=np.float64)


_RAMPS: dict[int, NDArray[np.float64]] = {}


def _ramp(p: int) -> NDArray[np.float64]:
    """``0, 1, ..., p - 1`` as float64, kept (the same numbers ``np.arange(p)`` turns into when added to floats)."""
    r = _RAMPS.get(p)
    if r is None:
        r = _RAMPS[p] = np.arange(p, dtype=np.float64)
        r.flags.writeable = False
    return r


def _search(weights: NDArray, positions: NDArray) -> NDArray[np.intp]:
    """Row-wise inverse CDF: for each row, the particle index of each position in [0, 1)."""
    m, p = weights.shape
    # np.cumsum(weights, axis=1, dtype=np.float64), the same sequential float64 sums: casting first is cheaper
    cdf = np.add.accumulate(weights.astype(np.float64), axis=1)
    cdf /= cdf[:, -1:]
    cdf[:, -1] = 1.0
    if m == 1:  # one row: its offset is 0, and adding 0.0 changes no value a search compares
        return np.minimum(np.searchsorted(cdf[0], positions[0], side="right"), p - 1)[None]
    # One flat search for all rows: row r's CDF lives in [r, r + 1].
    offset = np.arange(m, dtype=np.float64)[:, None]
    idx = np.searchsorted((cdf + offset).ravel(), (positions + offset).ravel(), side="right")
    idx = idx.reshape(m, -1) - (np.arange(m) * p)[:, None]
    return np.minimum(idx, p - 1)


def systematic(weights: NDArray, rng: np.random.Generator) -> NDArray[np.intp]:
    """Systematic resampling: one uniform offset per row, P evenly spaced positions. (M, P) -> (M, P) indices."""
    m, p = weights.shape
    positions = (rng.random((m, 1)) + _ramp(p)) / p
    return _search(weights, positions)


def stratified(weights: NDArray, rng: np.random.Generator) -> NDArray[np.intp]:
    """Stratified resampling: one uniform draw in each of P equal strata per row."""
    m, p = weights.shape
    positions = (rng.random((m, p)) + _ramp(p)) / p
    return _search(weights, positions)


def multinomial(weights: NDArray, rng: np.random.Generator) -> NDArray[np.intp]:
    """Multinomial resampling: P independent draws per row (sorted positions)."""
    m, p = weights.shape
    positions = np.sort(rng.random((m, p)), axis=1)
    return _search(weights, positions)


SCHEMES = {"systematic": systematic, "stratified": stratified, "multinomial": multinomial}
