"""What every estimator hands the control law, and what it publishes.

Shapes: A agents (the batch axis), K neighbour slots per agent, P particles.
Relative positions are in the observing robot's own frame: x forward, y left [m].
Estimators keep their state in the robot's *odometry frame* (the frame its dead-reckoned
pose ``odom = [x, y, theta]`` lives in), so the robot's own motion (Eq. 11's ``mu_m``) is the
change of ``odom`` and needs no per-particle rotation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass
class Observations:
    """Range-and-bearing readings arriving in one step, as a flat list of M events.

    agent: (M,) int agent index in the batch; slot: (M,) int neighbour slot;
    z: (M, 2) [range [m], bearing [rad]].
    """

    agent: NDArray[np.intp]
    slot: NDArray[np.intp]
    z: NDArray[np.float64]

    @classmethod
    def empty(cls) -> "Observations":
        return cls(np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros((0, 2)))

    def __len__(self) -> int:
        return int(self.agent.shape[0])


def same_elements(a: NDArray, b: NDArray) -> bool:
    """Are ``a`` and ``b`` the same elements (same memory, shape, strides and type)?"""
    return a.shape == b.shape and a.strides == b.strides and a.dtype == b.dtype and a.ctypes.data == b.ctypes.data


@dataclass
class Moments:
    """Expectations over the belief the control laws need, each (A, K).

    px, py: E[p] [m] (``px = E[e cos a]``, Eq. 14); cos_a, sin_a: E[cos a], E[sin a];
    valid: slot holds a usable estimate (initialised, and fresh enough under stop-and-go).

    px_sin_a: optionally a (2, A, K) array whose halves are ``px`` and ``sin_a`` (the rendezvous law then masks and
    sums both in one numpy call each: the same numbers); checked once here, and dropped if its halves are not
    exactly those elements. :meth:`joint` gives it only while ``px``, ``sin_a`` and it are still the arrays that
    were checked (rebinding any of them, e.g. to a re-sliced or replaced array, turns it off; a copy or a pickle
    of the moments drops it).
    """

    px: NDArray
    py: NDArray
    cos_a: NDArray
    sin_a: NDArray
    valid: NDArray[np.bool_]
    px_sin_a: NDArray | None = field(default=None, repr=False, compare=False)
    # (px, sin_a, px_sin_a) as they were checked: an identity test per use instead of comparing the elements'
    # addresses again (ndarray.ctypes costs about 2 us, as much as the law's sums for one robot)
    _checked: tuple[NDArray, NDArray, NDArray] | tuple[()] = field(default=(), init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        both = self.px_sin_a
        if both is not None:
            if same_elements(both[0], self.px) and same_elements(both[1], self.sin_a):
                self._checked = (self.px, self.sin_a, both)
            else:
                self.px_sin_a = None

    @classmethod
    def laid_out(cls, r: NDArray, valid: NDArray[np.bool_]) -> "Moments":
        """Moments from one (4, A, K) array laid out [px, sin_a, cos_a, py] (px and sin_a side by side, by
        construction: no check needed)."""
        m = cls(px=r[0], py=r[3], cos_a=r[2], sin_a=r[1], valid=valid)
        both = r[0:2]
        m.px_sin_a, m._checked = both, (m.px, m.sin_a, both)
        return m

    def joint(self) -> NDArray | None:
        """``px_sin_a`` while it, ``px`` and ``sin_a`` are still the arrays that were checked, else None."""
        c = self._checked
        return self.px_sin_a if c and c[0] is self.px and c[1] is self.sin_a and c[2] is self.px_sin_a else None

    def __getstate__(self) -> dict:
        # copies (copy, deepcopy, pickle) make px and px_sin_a separate arrays that identity would still pair
        return {**self.__dict__, "px_sin_a": None, "_checked": ()}


@dataclass
class BeliefSummary:
    """Per-neighbour estimate published by an agent.

    mean: (A, K, 2) relative position [m]; cov: (A, K, 2, 2) [m^2]; ess: (A, K) effective
    sample size (particles; 1 for single-hypothesis estimators); valid: (A, K).
    """

    mean: NDArray
    cov: NDArray
    ess: NDArray
    valid: NDArray[np.bool_]


def polar_jacobian_cov(z: NDArray, cov_z: NDArray) -> NDArray:
    """Covariance of ``p = e [cos a, sin a]`` linearised at z (..., 2) from cov_z (2, 2) -> (..., 2, 2)."""
    e, a = z[..., 0], z[..., 1]
    c, s = np.cos(a), np.sin(a)
    jac = np.empty(z.shape[:-1] + (2, 2))
    jac[..., 0, 0], jac[..., 0, 1] = c, -e * s
    jac[..., 1, 0], jac[..., 1, 1] = s, e * c
    return jac @ cov_z @ np.swapaxes(jac, -1, -2)
