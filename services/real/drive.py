"""The drive model: every path from a twist to a wheeled robot's wheels, and the robot's dead reckoning. Sans-IO.

Every wheeled-robot gateway (the Khepera III today) drives through one :class:`DriveModel`, as
ros2_control's controllers hold the safety rules once and a robot's driver only reads and writes:

- the **latest twist** (u [m/s], omega [rad/s]) is the command; a non-finite one is refused and counted;
- **deadman**: once no twist came for ``cmd_timeout`` seconds the wheels go to zero at once (not along
  the acceleration ramp), counted once per stop;
- **velocity limit**: wheel speeds u -/+ omega * axle / 2, both scaled by one factor when a wheel would
  exceed ``max_speed`` (the curvature is kept: the simulator's own limit,
  :class:`agents.core.kinematics.Saturation`);
- **acceleration limit on the command's own clock**: each wheel command differs from the *previous
  command* by at most ``max_accel * dt`` per wheel, where ``dt`` is the time since that previous command
  was issued, capped at ``period`` (the nominal command period). Nothing else moves that clock: a
  failed or slow encoder read, a late reply or a stalled loop can never widen a step;
- **zero on every exit**: :meth:`DriveModel.stop` is the command a gateway sends when it ends, loses its
  link, or reconnects (a robot that kept its last speeds while the link was down is stopped before
  anything else), and the ramp starts again from zero.

:class:`CommandClock` says when a gateway's next command goes out (on a twist's arrival, at most one per
``min_period``, and every period), the same rule for every gateway.

:class:`Odometer` turns wheel travel into the robot's ``Odometry`` fields (measured u and omega over the
period, the dead-reckoned pose) through :func:`agents.core.kinematics.odometry_step`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Annotated

import msgspec

from agents.core.kinematics import DEADMAN_TIMEOUT, KHEPERA3_AXLE, KHEPERA3_MAX_WHEEL_SPEED, odometry_step, wheel_speeds
from services.config.settings import Settings

MAX_DEADMAN = 5.0  # [s] a longer deadman is refused: a robot left driving for seconds without a command is not safe
COUNTERS = ("twists", "rejected_twists", "deadman_stops", "limited_commands", "stops")


class DriveSettings(Settings, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The drive's limits, the same for the simulator's world and every gateway. Units: m, s, m/s, m/s^2."""

    axle: Annotated[float, msgspec.Meta(gt=0.01, le=2.0)] = KHEPERA3_AXLE  # [m] wheel base
    max_speed: Annotated[float, msgspec.Meta(gt=0, le=5.0)] = KHEPERA3_MAX_WHEEL_SPEED  # [m/s] per wheel
    max_accel: Annotated[float, msgspec.Meta(gt=0, le=50.0)] = 1.0  # [m/s^2] per wheel
    cmd_timeout: Annotated[float, msgspec.Meta(ge=0.05, le=MAX_DEADMAN)] = DEADMAN_TIMEOUT  # [s] deadman


@dataclass
class DriveModel:
    """Twists in (:meth:`twist`), wheel commands out (:meth:`command`), for one robot.

    limits: the drive settings; period [s]: the nominal time between two wheel commands, the cap on
    the acceleration step. Times are one monotonic clock [s] chosen by the caller.
    """

    limits: DriveSettings
    period: float
    stats: dict[str, int] = field(default_factory=lambda: {k: 0 for k in COUNTERS})
    wheels: tuple[float, float] = (0.0, 0.0)  # [m/s] the last command issued
    _twist: tuple[float, float, float] | None = None  # u, omega, arrival
    _issued: float | None = None  # when the last command was issued

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period) and self.period > 0):
            raise ValueError(f"the command period must be > 0 s, got {self.period!r}")

    def twist(self, u: float, omega: float, now: float) -> bool:
        """A twist arrived at ``now``; False (counted) for a non-finite one, which changes nothing."""
        if not (math.isfinite(u) and math.isfinite(omega)):
            self.stats["rejected_twists"] += 1
            return False
        self._twist = (u, omega, now)
        self.stats["twists"] += 1
        return True

    def wanted(self, now: float) -> tuple[float, float] | None:
        """Wheel speeds [m/s] for the latest twist within the velocity limit; None when there is none or the deadman fired."""
        tw = self._twist
        if tw is None or now - tw[2] > self.limits.cmd_timeout:
            return None
        return wheel_speeds(tw[0], tw[1], self.limits.axle, self.limits.max_speed)

    def command(self, now: float) -> tuple[float, float]:
        """The wheel speeds [m/s] to send now (left, right): the deadman, the velocity limit and the
        acceleration limit relative to the previous command, on the command's own clock."""
        want = self.wanted(now)
        if want is None:
            if self._twist is not None and self.wheels != (0.0, 0.0):
                self.stats["deadman_stops"] += 1  # once per stop: the wheels are zero from now on
            return self._issue((0.0, 0.0), now)
        dt = self.period if self._issued is None else min(max(now - self._issued, 0.0), self.period)
        step = self.limits.max_accel * dt
        out = tuple(cur + max(-step, min(step, w - cur)) for cur, w in zip(self.wheels, want))
        if out != want:
            self.stats["limited_commands"] += 1
        return self._issue(out, now)  # type: ignore[arg-type]

    def stop(self, now: float) -> tuple[float, float]:
        """Zero speeds, now (exit, a lost link, a reconnection): the ramp starts again from zero."""
        self.stats["stops"] += 1
        return self._issue((0.0, 0.0), now)

    def _issue(self, wheels: tuple[float, float], now: float) -> tuple[float, float]:
        self.wheels = (float(wheels[0]), float(wheels[1]))
        self._issued = now
        return self.wheels


@dataclass
class CommandClock:
    """When a gateway sends its next command: as soon as a twist arrives, and every ``period`` [s] whether one did or
    not (the deadman is looked at then); never two commands closer than ``min_period`` [s] (a twist that arrives
    sooner waits for it, and so does the period's command: a burst is thinned to its latest twist, never queued).

    next_at: the next period's instant; times on the caller's monotonic clock [s]. :meth:`action` is the decision,
    :meth:`sent` and :meth:`period_begins` what the caller reports back."""

    period: float
    min_period: float
    next_at: float
    last: float = -math.inf  # when the last command went out

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period) and self.period > 0 and 0 <= self.min_period <= self.period):
            raise ValueError(f"the command period must be > 0 s and min_period in [0, period], got {self.period!r}, {self.min_period!r}")

    def action(self, now: float, arrived: bool) -> tuple[str, float]:
        """("period", 0): the period's command is due; ("arrival", 0): send the twist that arrived; ("hold", s): a twist
        waits s seconds for ``min_period``; ("idle", s): nothing to send for s seconds (wake on a twist's arrival)."""
        free = self.last + self.min_period
        due = max(self.next_at, free)
        if now >= due:
            return "period", 0.0
        if arrived:
            return ("arrival", 0.0) if now >= free else ("hold", free - now)
        return "idle", due - now

    def sent(self, at: float) -> None:
        """A command went out at ``at``."""
        self.last = at

    def period_begins(self, now: float) -> bool:
        """The period's command is being sent: the next period is set; True when this one came more than a period late
        (then the periods start again from now: no burst of commands to catch up)."""
        late = now - self.next_at > self.period
        if late:
            self.next_at = now
        self.next_at += self.period
        return late


@dataclass
class Odometer:
    """Dead reckoning from wheel travel: pose in the odometry frame (origin where it started), and the
    measured body velocity over each update. axle [m]."""

    axle: float
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def update(self, d_left: float, d_right: float, dt: float) -> tuple[float, float]:
        """Wheels moved ``d_left``, ``d_right`` [m] over ``dt`` [s] -> the measured (u [m/s], omega [rad/s]); the pose advances."""
        d, dth = 0.5 * (d_left + d_right), (d_right - d_left) / self.axle
        x, y, th = odometry_step(self.pose, d, dth)
        self.pose = (float(x), float(y), float(th))
        return d / dt, dth / dt
