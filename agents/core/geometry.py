"""Angles and planar frames: the one home of every rotation in the core.

Frames: the *arena* (world) frame; a robot's own frame (x forward, y left); a robot's *odometry*
frame, where its dead-reckoned pose ``odom = [x, y, theta]`` lives and where estimators keep their
state. ``R(theta)`` rotates a robot-frame vector into the frame the pose lives in; ``R(-theta)``
the other way. The formulas are written once here, so every caller rounds the same way.
"""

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


def rotate_to_local(x: NDArray, y: NDArray, c: NDArray, s: NDArray) -> tuple[NDArray, NDArray]:
    """``R(-theta) @ [x, y]`` given ``c = cos(theta)``, ``s = sin(theta)``; shapes broadcast."""
    return c * x + s * y, c * y - s * x


def to_local(dx: NDArray, dy: NDArray, theta: NDArray) -> tuple[NDArray, NDArray]:
    """Rotate offsets (dx, dy) [m] of the pose's frame into a robot frame of heading ``theta`` [rad].

    Shapes broadcast; returns (forward, left) components, i.e. ``R(-theta) @ [dx, dy]``.
    """
    return rotate_to_local(dx, dy, np.cos(theta), np.sin(theta))


def local_rotation(theta: NDArray) -> NDArray:
    """The matrices ``R(-theta)`` (..., 2, 2) for headings (...) [rad]: a covariance Σ turns into R Σ Rᵀ."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], -2)


def odom_to_relative(qx: NDArray, qy: NDArray, odom: NDArray) -> tuple[NDArray, NDArray]:
    """Odometry-frame points (A, ...) -> robot-frame relative positions [m]; odom (A, 3) per row."""
    shape = (-1,) + (1,) * (qx.ndim - 1)
    o = odom.reshape(-1, 3)
    dx = qx - o[:, 0].reshape(shape)
    dy = qy - o[:, 1].reshape(shape)
    return rotate_to_local(dx, dy, np.cos(o[:, 2]).reshape(shape), np.sin(o[:, 2]).reshape(shape))


def relative_to_odom(px: NDArray, py: NDArray, odom: NDArray) -> tuple[NDArray, NDArray]:
    """Robot-frame relative positions (M, ...) -> odometry-frame points ``o + R(theta) p``; odom (M, 3) per row."""
    shape = (-1,) + (1,) * (px.ndim - 1)
    c = np.cos(odom[:, 2]).reshape(shape)
    s = np.sin(odom[:, 2]).reshape(shape)
    return odom[:, 0].reshape(shape) + c * px - s * py, odom[:, 1].reshape(shape) + s * px + c * py
