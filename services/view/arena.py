"""A robot's beliefs in the arena frame: what every view draws (the browser's, Foxglove's, ROS 2's)."""

from __future__ import annotations

import numpy as np

from agents.core.geometry import local_rotation, relative_to_odom
from schemas.messages import NeighborBelief, Pose


def belief_in_arena(pose: Pose, nb: NeighborBelief) -> tuple[np.ndarray, np.ndarray]:
    """A neighbour's belief (observer frame) in the arena frame with the observer's ``pose``: mean (2,) [m],
    covariance (2, 2) [m^2] (rotated by the observer's heading: a rigid change of frame)."""
    odom = np.array([[pose.x, pose.y, pose.theta]])
    mx, my = relative_to_odom(np.array([nb.x]), np.array([nb.y]), odom)
    rot = local_rotation(np.array(-pose.theta))  # R(-(-theta)) = R(theta): observer frame -> arena
    cov = np.array([[nb.cov_xx, nb.cov_xy], [nb.cov_xy, nb.cov_yy]])
    return np.array([mx[0], my[0]]), rot @ cov @ rot.T
