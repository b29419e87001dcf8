"""Angles and planar frames."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

TWO_PI = 2.0 * np.pi


def wrap_angle(a: ArrayLike) -> NDArray[np.floating]:
    """Wrap angles [rad] to (-pi, pi], elementwise; keeps the input's float dtype.

    ``pi`` maps to ``pi`` and ``-pi`` maps to ``pi`` (the interval is open at -pi).
    """
    a = np.asarray(a)
    if not np.issubdtype(a.dtype, np.floating):
        a = a.astype(np.float64)
    w = np.pi - np.mod(np.pi - a, TWO_PI)
    return w


def to_local(dx: NDArray, dy: NDArray, theta: NDArray) -> tuple[NDArray, NDArray]:
    """Rotate world-frame offsets (dx, dy) [m] into a robot frame of heading ``theta`` [rad].

    Shapes broadcast; returns (forward, left) components, i.e. ``R(-theta) @ [dx, dy]``.
    """
    c, s = np.cos(theta), np.sin(theta)
    return c * dx + s * dy, -s * dx + c * dy
