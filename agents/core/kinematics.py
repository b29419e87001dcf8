"""Unicycle kinematics (Eq. 1), its Euler step (Eq. 8) and actuator saturation.

Poses are arrays ``(..., 3)`` of ``[x [m], y [m], theta [rad]]``; twists are
``u`` forward speed [m/s] and ``omega`` turn rate [rad/s], shape ``(...)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .geometry import wrap_angle

DEFAULT_DT = 0.064  # [s] the paper's simulation step (Sec. V-B)

# Khepera III, firmware < 3.0: 43 000 motor units with speed regulation / 144.01 -> ~0.30 m/s per wheel,
# axle length 88.4 mm (PROTOCOLS.md).
KHEPERA3_MAX_WHEEL_SPEED = 0.30
KHEPERA3_AXLE = 0.0884
KHEPERA3_DIAMETER = 0.12
# [s] a robot whose latest twist is older than this stops (the simulator's real-time world and every gateway)
DEADMAN_TIMEOUT = 0.5


def euler_step(pose: NDArray, u: NDArray, omega: NDArray, dt: float) -> NDArray:
    """One Euler step of Eq. 8: move forward ``u*dt`` along the current heading, then turn ``omega*dt``.

    pose: (..., 3); u, omega: (...) -> new pose (..., 3), heading wrapped to (-pi, pi].
    """
    x, y, th = pose[..., 0], pose[..., 1], pose[..., 2]
    out = np.empty_like(pose)
    out[..., 0] = x + u * np.cos(th) * dt
    out[..., 1] = y + u * np.sin(th) * dt
    out[..., 2] = wrap_angle(th + omega * dt)
    return out


def odometry_step(pose: NDArray | tuple[float, float, float], distance: NDArray | float, dtheta: NDArray | float) -> NDArray:
    """Dead reckoning of one odometry interval: travel ``distance`` [m] along the midpoint heading
    ``theta + dtheta / 2`` (second order in ``dtheta``), then turn ``dtheta`` [rad].

    pose: (..., 3); distance, dtheta: (...) -> new pose (..., 3), heading wrapped to (-pi, pi].
    """
    p = np.asarray(pose, dtype=float)
    mid = p[..., 2] + 0.5 * np.asarray(dtheta)
    out = np.empty(np.broadcast_shapes(p.shape, np.shape(mid) + (3,)))
    out[..., 0] = p[..., 0] + distance * np.cos(mid)
    out[..., 1] = p[..., 1] + distance * np.sin(mid)
    out[..., 2] = wrap_angle(p[..., 2] + dtheta)
    return out


SATURATION_MODES = ("none", "forward", "wheels")


@dataclass(frozen=True)
class Saturation:
    """Actuator limits applied to a commanded twist.

    mode ``"none"``: the paper's kinematic point simulator, no limit.
    mode ``"forward"``: clip ``|u| <= max_speed`` [m/s] and ``|omega| <= max_turn_rate`` [rad/s] independently.
    mode ``"wheels"``: differential drive with axle ``axle`` [m]; if a wheel would exceed ``max_speed``,
    both wheel speeds are scaled by the same factor, which keeps the path's curvature (what a
    speed-regulated Khepera III does when its controller asks too much).
    """

    mode: str = "none"
    max_speed: float = KHEPERA3_MAX_WHEEL_SPEED
    max_turn_rate: float = np.inf
    axle: float = KHEPERA3_AXLE

    def __post_init__(self) -> None:
        if self.mode not in SATURATION_MODES:
            raise ValueError(f"saturation mode must be one of {', '.join(SATURATION_MODES)}, not {self.mode!r}")
        if not self.max_speed > 0:
            raise ValueError(f"saturation max_speed must be > 0 m/s, got {self.max_speed}")
        if not self.axle > 0:
            raise ValueError(f"saturation axle must be > 0 m, got {self.axle}")

    def apply(self, u: NDArray, omega: NDArray) -> tuple[NDArray, NDArray]:
        """Return the saturated (u, omega), same shapes as the inputs."""
        if self.mode == "none":
            return u, omega
        if self.mode == "forward":
            return np.clip(u, -self.max_speed, self.max_speed), np.clip(omega, -self.max_turn_rate, self.max_turn_rate)
        half = 0.5 * self.axle * omega
        peak = np.maximum(np.abs(u - half), np.abs(u + half))
        scale = np.where(peak > self.max_speed, self.max_speed / np.maximum(peak, 1e-300), 1.0)
        return u * scale, np.clip(omega * scale, -self.max_turn_rate, self.max_turn_rate)


KHEPERA3 = Saturation(mode="wheels", max_speed=KHEPERA3_MAX_WHEEL_SPEED, axle=KHEPERA3_AXLE)


def wheel_speeds(u: float, omega: float, axle: float = KHEPERA3_AXLE, max_speed: float = KHEPERA3_MAX_WHEEL_SPEED) -> tuple[float, float]:
    """(u [m/s], omega [rad/s]) -> a differential drive's (left, right) wheel speeds [m/s] u -/+ omega * axle / 2,
    both scaled by one factor when a wheel would exceed ``max_speed`` [m/s] (the "wheels" :class:`Saturation`: the
    curvature is kept)."""
    su, sw = Saturation(mode="wheels", max_speed=max_speed, axle=axle).apply(u, omega)
    half = 0.5 * axle * float(sw)
    return float(su) - half, float(su) + half


def separate(pose: NDArray, diameter: float) -> NDArray:
    """Push apart robots closer than ``diameter`` [m] (robots of finite size cannot overlap).

    pose: (B, N, 3). Each overlapping pair is moved apart symmetrically along the line joining
    their centres; one pass (pairs processed together), enough at 64 ms steps and <= 0.3 m/s.
    """
    if diameter <= 0:
        return pose
    dx = pose[:, None, :, 0] - pose[:, :, None, 0]  # (B, i, j): x_j - x_i
    dy = pose[:, None, :, 1] - pose[:, :, None, 1]
    d = np.hypot(dx, dy)
    n = pose.shape[1]
    eye = np.eye(n, dtype=bool)[None]
    overlap = (d < diameter) & ~eye
    if not overlap.any():
        return pose
    safe = np.where(d > 1e-12, d, 1.0)
    # coincident robots: separate along x, deterministically
    ux = np.where(d > 1e-12, dx / safe, np.sign(np.arange(n)[None, None, :] - np.arange(n)[None, :, None]))
    uy = np.where(d > 1e-12, dy / safe, 0.0)
    push = np.where(overlap, 0.5 * (diameter - d), 0.0)
    out = pose.copy()
    out[..., 0] -= (push * ux).sum(axis=2)
    out[..., 1] -= (push * uy).sum(axis=2)
    return out
