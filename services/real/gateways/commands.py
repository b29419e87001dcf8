"""A gateway's twists in: from its ``cmd_vel`` subscriber's thread to the drive model and the drive loop's wake-up.

Every gateway (the Khepera III's, a ROS 2 robot's) takes its commands through one :class:`Commands`: a
payload the wire contract refuses is counted in :attr:`Commands.rejections` (rate-limited warnings), a
non-finite twist in the drive model's ``rejected_twists``; a twist the drive model took sets
:attr:`Commands.arrived`, which the loop waits on. The drive model is touched under one lock only: the
subscriber's thread writes its twist, the loop takes its commands.
"""

from __future__ import annotations

import threading
import time

import zenoh

from schemas.codec import CODECS, Rejections
from services.real.drive import CommandClock, DriveModel

WAKE_SLICE = 0.05  # [s] the longest a drive loop waits for a twist before it looks at its stop event again


class Commands:
    """The drive model of robot ``robot`` and the twists that reach it; times on ``time.monotonic``."""

    def __init__(self, drive: DriveModel, robot: str) -> None:
        self.drive = drive
        self.robot = robot
        self.rejections = Rejections()
        self.arrived = threading.Event()  # a twist the drive model took since the last command
        self._lock = threading.Lock()

    def on_sample(self, sample: zenoh.Sample) -> None:
        """The ``cmd_vel`` subscriber's callback."""
        twist = CODECS["cmd_vel"].decode(sample.payload.to_bytes(), str(sample.key_expr), self.rejections, robot=self.robot)
        if twist is not None:
            with self._lock:
                taken = self.drive.twist(twist.u, twist.omega, time.monotonic())
            if taken:
                self.arrived.set()

    def due(self, clock: CommandClock, stop: threading.Event) -> tuple[str, float] | None:
        """The drive loop's turn: ``(action, now)`` when ``clock`` says a command is due now (``"arrival"`` or
        ``"period"``, ``now`` on ``time.monotonic``); else None after waiting (a twist held by ``min_period``, or until
        a twist arrives, the next command is due or :data:`WAKE_SLICE` passes: the loop looks at ``stop`` again)."""
        now = time.monotonic()
        action, wait = clock.action(now, self.arrived.is_set())
        if action == "hold":
            stop.wait(wait)
            return None
        if action == "idle":
            self.arrived.wait(min(wait, WAKE_SLICE))
            return None
        return action, now

    def command(self) -> tuple[float, float]:
        """The drive model's wheel speeds (left, right) [m/s] to send now; the latest twist goes with them (the arrival is cleared)."""
        self.arrived.clear()
        with self._lock:
            return self.drive.command(time.monotonic())

    def stop(self) -> tuple[float, float]:
        """Zero wheel speeds, now (the drive model's :meth:`~services.real.drive.DriveModel.stop`)."""
        with self._lock:
            return self.drive.stop(time.monotonic())

    def counters(self) -> dict[str, int]:
        """The drive model's counters, ``rejected_twists`` counting both the refused payloads and the non-finite twists."""
        with self._lock:
            drive = dict(self.drive.stats)
        return drive | {"rejected_twists": self.rejections.total + drive["rejected_twists"]}
