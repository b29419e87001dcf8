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


def mod_two_pi(x: NDArray[np.floating]) -> NDArray[np.floating]:
    """``np.mod(x, 2 pi)`` of a float array, the same numbers, about twice as fast: numpy's float remainder is C
    ``fmod`` plus a correction, element by element in scalar code; here ``fmod`` and the correction are separate
    passes, the correction vectorised (add the divisor where the remainder is negative; -0 becomes +0)."""
    two_pi = x.dtype.type(TWO_PI)
    m = np.fmod(x, two_pi)
    m += two_pi * (m < 0)
    return m


def wrap_angle(a: ArrayLike) -> NDArray[np.floating]:
    """Wrap angles [rad] to (-pi, pi], elementwise; keeps the input's float dtype.

    ``pi`` maps to ``pi`` and ``-pi`` maps to ``pi`` (the interval is open at -pi).
    """
    a = np.asarray(a)
    if not np.issubdtype(a.dtype, np.floating):
        a = a.astype(np.float64)
    return np.pi - mod_two_pi(np.pi - a)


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


def rotate_pairs_to_local(v: NDArray, c: NDArray, s: NDArray, x_out: NDArray, y_out: NDArray) -> None:
    """:func:`rotate_to_local` of the vectors ``(v[0], v[1])``, ``(v[2], v[3])``, ... at once, in four numpy calls.

    v: (2n, ...) stacked x, y, x, y, ...; c, s broadcast against ``v[0]``; x_out, y_out: (n, ...) arrays (views
    of one array welcome) that receive ``x'[i] = c v[2i] + s v[2i+1]``, ``y'[i] = c v[2i+1] - s v[2i]``: the same
    products and sums as :func:`rotate_to_local`, so the same numbers.
    """
    cv, sv = c * v, s * v
    np.add(cv[0::2], sv[1::2], x_out)
    np.subtract(cv[1::2], sv[0::2], y_out)


def odom_to_relative_stacked(q: NDArray, odom: NDArray) -> tuple[NDArray, NDArray]:
    """:func:`odom_to_relative` of odometry-frame points stacked ``q = [qx, qy]`` (2, M, P) [m] with odometry poses
    ``odom`` (M, 3) [m, m, rad]: robot-frame (px, py), each (M, P) [m], the same numbers in fewer numpy calls (both
    coordinates shifted, then scaled by cos and by sin, in one call each)."""
    d = q - odom[:, :2].T[:, :, None]
    c = np.cos(odom[:, 2])[:, None]
    s = np.sin(odom[:, 2])[:, None]
    cd, sd = c * d, s * d
    return cd[0] + sd[1], cd[1] - sd[0]


def relative_to_odom(px: NDArray, py: NDArray, odom: NDArray) -> tuple[NDArray, NDArray]:
    """Robot-frame relative positions (M, ...) -> odometry-frame points ``o + R(theta) p``; odom (M, 3) per row."""
    shape = (-1,) + (1,) * (px.ndim - 1)
    c = np.cos(odom[:, 2]).reshape(shape)
    s = np.sin(odom[:, 2]).reshape(shape)
    return odom[:, 0].reshape(shape) + c * px - s * py, odom[:, 1].reshape(shape) + s * px + c * py
