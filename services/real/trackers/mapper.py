"""Tracked blobs -> robot poses in the arena frame: identities, the tracker's frame, association. Sans-IO.

Any overhead tracker (SwisTrack today, motion capture later) hands this mapper one frame at a time:
its :class:`Blob` s in the tracker's own frame, already in metres. The mapper turns them into the
arena frame (``origin`` [m] subtracted, heading ``theta = heading_offset + heading_sign * theta``,
wrapped to (-pi, pi]) and names them: by the tracker's ``ids`` (tracker id -> robot), or, with
``associate``, by a gated assignment to the robots' last known positions (``initial`` at first): pairs
closest first, each robot and blob used once, no pair farther apart than ``gate`` [m].

What it drops, it counts (``stats``): ``unknown_ids`` (an id not in ``ids``), ``duplicate_ids`` (a
second blob of one id, or of one robot, in a frame: the first is kept), ``unassociated`` (a blob
beyond the gate), ``non_finite`` (a coordinate that overflowed: a blob at 1e308 px), ``repeated_frames``
(a frame number equal to the last one: the same step again); ``backwards_frames`` counts frame numbers
that went back (a restarted tracking run): those frames are used, the stamps are the receiver's clock.
``lost_robots`` counts a robot without a blob for ``lost_after`` frames, once per loss.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Annotated, Literal

import msgspec

from agents.core.geometry import wrap_angle
from schemas.keys import check_name
from services.config.settings import Angle, Finite, Settings

log = logging.getLogger("swarm.tracker")
COUNTERS = ("frames", "poses", "unknown_ids", "duplicate_ids", "unassociated", "non_finite", "repeated_frames", "backwards_frames", "lost_robots")
Gate = Annotated[float, msgspec.Meta(gt=0, le=10.0, description="[m]")]
LostAfter = Annotated[int, msgspec.Meta(ge=1, le=1_000_000, description="frames")]
Point = tuple[Finite, Finite]


class FrameSettings(Settings, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The tracker's frame -> the arena's: heading offset [rad] and sign, origin [m] in the tracker's frame."""

    heading_offset: Angle = 0.0
    heading_sign: Literal[1, -1] = 1
    origin: Point = (0.0, 0.0)


class IdentitySettings(Settings, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Which blob is which robot: ``ids`` (tracker id -> robot), or ``associate`` with each robot's ``initial`` [m]."""

    ids: dict[int, str] = msgspec.field(default_factory=dict)
    associate: bool = False
    initial: dict[str, Point] = msgspec.field(default_factory=dict)
    gate: Gate = 0.2
    lost_after: LostAfter = 30

    def __post_init__(self) -> None:
        robots = list(self.ids.values())
        for name in [*robots, *self.initial]:
            check_name(name, "robot")
        twice = sorted({r for r in robots if robots.count(r) > 1})
        if twice:
            ids = [str(i) for i, r in self.ids.items() if r == twice[0]]
            raise ValueError(f"robot {twice[0]} has two tracker ids ({', '.join(ids)}): give each robot one")
        if not self.ids and not self.associate:
            raise ValueError("give tracker ids (--ids 8=r1,11=r2) or --associate with --initial ROBOT=X,Y for each robot")
        if self.associate and not self.initial:
            raise ValueError("--associate needs each robot's starting position: --initial ROBOT=X,Y")


def to_arena(f: FrameSettings, x: float, y: float, theta: float) -> tuple[float, float, float] | None:
    """A pose [m, m, rad] in the tracker's frame -> the arena's; None for a non-finite one (overflowed)."""
    x, y = x - f.origin[0], y - f.origin[1]
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(theta)):
        return None
    return x, y, float(wrap_angle(f.heading_offset + f.heading_sign * theta))


@dataclass(frozen=True)
class Blob:
    """One tracked blob: the tracker's ``id`` for it (None: it has none), position ``x, y`` [m] and heading
    ``theta`` [rad] in the tracker's frame."""

    id: int | None
    x: float
    y: float
    theta: float


class PoseMapper:
    """Blobs of one frame -> ``[(robot, x [m], y [m], theta [rad])]`` in the arena frame; counters in ``stats``."""

    def __init__(self, identities: IdentitySettings, frame: FrameSettings) -> None:
        self.ident = identities
        self.frame = frame
        self.last: dict[str, tuple[float, float]] = dict(identities.initial)
        self.missed: dict[str, int] = {r: 0 for r in [*identities.ids.values(), *identities.initial]}
        self.lost: set[str] = set()
        self.stats = {k: 0 for k in COUNTERS}
        self._number: int | None = None

    def new_connection(self) -> None:
        """The tracker's link was (re)connected: its frame numbers start again."""
        self._number = None

    def _arena(self, b: Blob) -> tuple[float, float, float] | None:
        return to_arena(self.frame, b.x, b.y, b.theta)

    def _numbered(self, number: int | None) -> bool:
        """Frame-number accounting; False for a frame to drop (the same number again)."""
        last = self._number
        if number is None:
            return True
        if last is not None and number == last:
            self.stats["repeated_frames"] += 1
            return False
        if last is not None and number < last:
            self.stats["backwards_frames"] += 1
            if self.stats["backwards_frames"] == 1 or self.stats["backwards_frames"] % 100 == 0:
                log.warning("tracker frame numbers went back from %d to %d (a restarted tracking run?): counted (%d so far)",
                            last, number, self.stats["backwards_frames"])  # fmt: skip
        self._number = number
        return True

    def map(self, blobs: list[Blob] | tuple[Blob, ...], number: int | None = None) -> list[tuple[str, float, float, float]]:
        if not self._numbered(number):
            return []
        out: dict[str, tuple[float, float, float]] = {}
        anonymous: list[tuple[float, float, float]] = []
        ids_seen: set[int] = set()
        for b in blobs:
            pose = self._arena(b)
            if pose is None:
                self.stats["non_finite"] += 1
                continue
            if b.id is not None and b.id in ids_seen:
                self.stats["duplicate_ids"] += 1
                continue
            robot = self.ident.ids.get(b.id) if b.id is not None else None
            if robot is not None:  # one id per robot (IdentitySettings): a robot is in ``out`` once
                ids_seen.add(b.id)  # type: ignore[arg-type]
                out[robot] = pose
            elif self.ident.associate:
                anonymous.append(pose)
            else:
                self.stats["unknown_ids"] += 1
        if anonymous:
            self._associate(anonymous, out)
        for robot in self.missed:
            if robot in out:
                self.missed[robot] = 0
                self.last[robot] = out[robot][:2]
                self.lost.discard(robot)
            else:
                self.missed[robot] += 1
                if self.missed[robot] >= self.ident.lost_after and robot not in self.lost:
                    self.lost.add(robot)
                    self.stats["lost_robots"] += 1
                    log.warning("robot %s not seen for %d frames: lost", robot, self.missed[robot])
        self.stats["frames"] += 1
        self.stats["poses"] += len(out)
        return [(r, *pose) for r, pose in out.items()]

    def _associate(self, blobs: list[tuple[float, float, float]], out: dict[str, tuple[float, float, float]]) -> None:
        free = [r for r in self.last if r not in out]
        pairs = sorted((math.hypot(b[0] - self.last[r][0], b[1] - self.last[r][1]), i, r) for i, b in enumerate(blobs) for r in free)
        used: set[int] = set()
        for d, i, r in pairs:
            if d > self.ident.gate:
                break
            if i in used or r in out:
                continue
            out[r] = blobs[i]
            used.add(i)
        self.stats["unassociated"] += len(blobs) - len(used)
