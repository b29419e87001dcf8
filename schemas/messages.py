"""Message types on the bus: msgspec Structs encoded as msgpack maps with named fields.

Units: SI (m, s, rad, m/s, rad/s). Angles wrapped to (-pi, pi]. ``t`` is the message's own time
stamp [s] (simulation time in a simulated run, Unix time on real robots); ``seq`` counts up by one
per publisher and key, so a receiver can count gaps. Positions in the arena frame unless a field
says otherwise.

Decoding validates beyond the types: every float finite, ranges non-negative, angles in
[-pi, pi] (a small tolerance for rounding), robot ids of the key-safe alphabet. A payload that
fails is rejected by :mod:`schemas.codec`, counted, and dropped. Evolution: new fields get
defaults; field types never change.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import msgspec

from .keys import NAME_PATTERN

RobotId = Annotated[str, msgspec.Meta(pattern=NAME_PATTERN, description="robot name: letters, digits, _ and -")]
Seq = Annotated[int, msgspec.Meta(ge=0, description="per-publisher sequence number")]
Step = Annotated[int, msgspec.Meta(ge=0, description="lockstep step")]
ANGLE_TOL = 1e-6
ANGLE_MAX = math.pi + ANGLE_TOL
# The checks' fast path: a sum of the fields is finite only if every field is (NaN and infinities spread through
# a sum; a sum that overflows only sends a message down the slow path, which names the field at fault or passes):
# one addition chain and one test per message instead of a lookup and a test per field (3 -> ~1 us a message).
_isfinite = math.isfinite


def _finite(msg: msgspec.Struct, *names: str) -> None:
    for n in names:
        v = getattr(msg, n)
        if v is not None and not math.isfinite(v):
            raise ValueError(f"field `{n}` must be finite, got {v!r}")


def _angle(msg: msgspec.Struct, *names: str) -> None:
    for n in names:
        v = getattr(msg, n)
        if abs(v) > ANGLE_MAX:
            raise ValueError(f"field `{n}` must be an angle in (-pi, pi], got {v!r}")


class _Msg(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=False):
    """Unknown fields are ignored (a newer publisher may add some): forward compatibility."""


class Pose(_Msg):
    """Ground-truth pose in the arena frame: ``x, y`` [m], ``theta`` [rad] (0 = +x, counter-clockwise).

    Key ``swarm/<swarm>/<robot>/pose``. Never read by agents.
    """

    robot: RobotId
    t: float
    seq: Seq
    x: float
    y: float
    theta: float
    source: Literal["sim", "tracker", "replay"] = "sim"

    def __post_init__(self) -> None:
        if not _isfinite(self.t + self.x + self.y + self.theta) or abs(self.theta) > ANGLE_MAX:  # the fast path: one test
            _finite(self, "t", "x", "y", "theta")
            _angle(self, "theta")


class Reading(_Msg):
    """One range-and-bearing reading of ``neighbor``: ``range`` [m] >= 0, ``bearing`` [rad] in the observer's
    frame (0 = straight ahead, counter-clockwise positive), taken at time ``t`` [s]."""

    neighbor: RobotId
    t: float
    range: float
    bearing: float

    def __post_init__(self) -> None:
        if not _isfinite(self.t + self.range + self.bearing):
            _finite(self, "t", "range", "bearing")
        if self.range < 0:
            raise ValueError(f"field `range` must be >= 0 m, got {self.range!r}")
        if abs(self.bearing) > ANGLE_MAX:
            _angle(self, "bearing")


class RangeBearing(_Msg):
    """Readings of one or more neighbours by ``robot``. Key ``swarm/<swarm>/<robot>/obs``.

    In lockstep the simulator sends exactly one per robot and tick (``t`` = the tick's time, ``tick`` =
    its step), possibly with no readings, so an agent knows the tick's readings are complete.
    ``tick`` is null in real time (and from publishers that predate the field).
    """

    robot: RobotId
    t: float
    seq: Seq
    readings: list[Reading] = []
    tick: Step | None = None

    def __post_init__(self) -> None:
        _finite(self, "t")


class Odometry(_Msg):
    """The robot's own motion: measured body velocity ``u`` [m/s], ``omega`` [rad/s], and its dead-reckoned pose
    ``x, y`` [m], ``theta`` [rad] in its own odometry frame (origin arbitrary; only changes matter).

    Key ``swarm/<swarm>/<robot>/odom``. ``tick``: the lockstep step it belongs to, or null in real time.
    """

    robot: RobotId
    t: float
    seq: Seq
    u: float
    omega: float
    x: float
    y: float
    theta: float
    tick: Step | None = None

    def __post_init__(self) -> None:
        if not _isfinite(self.t + self.u + self.omega + self.x + self.y + self.theta) or abs(self.theta) > ANGLE_MAX:
            _finite(self, "t", "u", "omega", "x", "y", "theta")
            _angle(self, "theta")


class Twist(_Msg):
    """Velocity command: forward ``u`` [m/s], turn rate ``omega`` [rad/s]. Key ``swarm/<swarm>/<robot>/cmd_vel``.

    ``tick``: the lockstep step this answers, or null in real time.
    """

    robot: RobotId
    t: float
    seq: Seq
    u: float
    omega: float
    tick: Step | None = None

    def __post_init__(self) -> None:
        if not _isfinite(self.t + self.u + self.omega):
            _finite(self, "t", "u", "omega")


class NeighborBelief(_Msg):
    """Estimate of one neighbour's position relative to the robot, in the robot's frame (x forward, y left):
    mean ``x, y`` [m], covariance ``cov_xx, cov_xy, cov_yy`` [m^2], effective sample size ``ess``
    (particles; 1 for single-hypothesis estimators)."""

    neighbor: RobotId
    x: float
    y: float
    cov_xx: float
    cov_xy: float
    cov_yy: float
    ess: float

    def __post_init__(self) -> None:
        if not _isfinite(self.x + self.y + self.cov_xx + self.cov_xy + self.cov_yy + self.ess):
            _finite(self, "x", "y", "cov_xx", "cov_xy", "cov_yy", "ess")


class Belief(_Msg):
    """The agent's per-neighbour estimates. Key ``swarm/<swarm>/<robot>/belief``."""

    robot: RobotId
    t: float
    seq: Seq
    neighbors: list[NeighborBelief] = []
    controller: str = ""

    def __post_init__(self) -> None:
        _finite(self, "t")


class Tick(_Msg):
    """Lockstep clock: step ``step`` starts at time ``t`` [s] and lasts ``dt`` [s]. Key ``swarm/<swarm>/clock``.

    ``seq`` equals ``step``. ``stop`` true: the run is over, agents may exit.
    """

    t: float
    seq: Seq
    step: Step
    dt: float
    stop: bool = False

    def __post_init__(self) -> None:
        _finite(self, "t", "dt")
        if self.dt <= 0:
            raise ValueError(f"field `dt` must be > 0 s, got {self.dt!r}")


MESSAGE_TYPES: dict[str, type[msgspec.Struct]] = {
    "pose": Pose,
    "obs": RangeBearing,
    "odom": Odometry,
    "cmd_vel": Twist,
    "belief": Belief,
    "clock": Tick,
}
