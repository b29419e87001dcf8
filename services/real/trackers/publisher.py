"""One ``Pose`` publisher for every tracker: each robot's pose key, its own sequence, stamps that only increase."""

from __future__ import annotations

import logging
from contextlib import ExitStack
from typing import Literal

import zenoh

from schemas.codec import Publication
from schemas.keys import Keys

log = logging.getLogger("swarm.tracker")


class PosePublisher:
    """Publishes ``(robot, x, y, theta)`` poses as ``Pose`` messages with ``source``; a publisher per robot
    is declared on the robot's first pose and undeclared with ``stack``. A pose the wire contract refuses
    (a non-finite value the mapper let through would be a bug) is counted in ``refused``, never sent."""

    def __init__(self, session: zenoh.Session, keys: Keys, stack: ExitStack, source: Literal["tracker", "sim", "replay"] = "tracker") -> None:
        self.session = session
        self.keys = keys
        self.stack = stack
        self.source = source
        self.refused = 0
        self._pubs: dict[str, Publication] = {}
        self._t = 0.0

    def stamp(self, now: float) -> float:
        """A frame's stamp [s, Unix time]: ``now``, or a microsecond after the last one (frames read in one
        ``recv`` would otherwise share a stamp, and a receiver must be able to order them)."""
        self._t = max(now, self._t + 1e-6)
        return self._t

    def publish(self, poses: list[tuple[str, float, float, float]], t: float) -> int:
        """Every pose of one frame, stamped ``t``; how many were sent."""
        sent = 0
        for robot, x, y, theta in poses:
            pub = self._pubs.get(robot)
            if pub is None:
                z = self.stack.enter_context(self.session.declare_publisher(self.keys.pose(robot), congestion_control=zenoh.CongestionControl.BLOCK))
                pub = self._pubs[robot] = Publication("pose", z.put)
            try:
                pub.send(robot=robot, t=t, x=x, y=y, theta=theta, source=self.source)
            except ValueError as exc:
                self.refused += 1
                log.warning("pose of %s not sent: %s", robot, exc)
                continue
            sent += 1
        return sent
