"""``swarm tracker``: SwisTrack's blobs -> each robot's ``pose`` on the bus (``source = "tracker"``).

Two parts, as everywhere here: :class:`PoseMapper` is sans-IO (a parsed :class:`~services.real.nmea.Frame`
in, robot poses out: identities, units, frames, association), and :class:`Tracker` is the thin
adapter (a TCP client of the SwisTrack server with reconnection, the NMEA parser, Zenoh publishers).

Frames and units: world coordinates in metres (``units = "mm"`` divides by 1000), or image
coordinates with ``pixels_per_meter`` (x right, y *up*: the image's downward y is negated); then
``origin`` [m] is subtracted. Heading: ``theta = heading_offset + heading_sign * theta_img``,
wrapped to (-pi, pi] (the EPFL Khepera setup: offset pi/2, sign -1).

Identities: ``ids`` maps tracker ids to robot names; with ``associate``, blobs without a known id
(id -1) are matched to the robots' last known positions (``initial`` at first) by a gated
assignment: pairs closest first, each robot and blob used once, no pair farther apart than
``gate`` [m]. A blob matched to no robot is counted (``unassociated``); a robot without a blob for
``lost_after`` frames is counted lost once (``lost_robots``) and found again by the same gate.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass, field

import zenoh

from agents.core.geometry import wrap_angle
from schemas.codec import CODECS
from schemas.keys import Keys, check_name
from schemas.messages import Pose
from services.real.nmea import Frame, NmeaParser, subscribe_command
from services.real.reconnect import connections

log = logging.getLogger("swarm.tracker")
RECV_TIMEOUT = 0.2  # [s] a blocking read looks at the stop event this often
COUNTERS = ("frames", "poses", "unknown_ids", "unassociated", "lost_robots", "reconnects")


@dataclass
class MapperSettings:
    ids: dict[int, str] = field(default_factory=dict)
    associate: bool = False
    initial: dict[str, tuple[float, float]] = field(default_factory=dict)  # [m], arena frame
    gate: float = 0.2  # [m]
    lost_after: int = 30  # frames
    units: str = "m"  # "m" | "mm": world coordinates
    pixels_per_meter: float | None = None  # use image coordinates instead
    heading_offset: float = 0.0  # [rad]
    heading_sign: int = 1
    origin: tuple[float, float] = (0.0, 0.0)  # [m]

    def __post_init__(self) -> None:
        for name in [*self.ids.values(), *self.initial]:
            check_name(name, "robot")
        if not self.ids and not self.associate:
            raise ValueError("give tracker ids (--ids 8=r1,11=r2) or --associate with --initial ROBOT=X,Y for each robot")
        if self.associate and not self.initial:
            raise ValueError("--associate needs each robot's starting position: --initial ROBOT=X,Y")
        if self.units not in ("m", "mm"):
            raise ValueError(f"units must be m or mm, not {self.units!r}")
        if self.heading_sign not in (1, -1):
            raise ValueError(f"heading sign must be 1 or -1, not {self.heading_sign}")
        if self.pixels_per_meter is not None and not self.pixels_per_meter > 0:
            raise ValueError(f"pixels per meter must be > 0, got {self.pixels_per_meter}")
        if not self.gate > 0 or self.lost_after < 1:
            raise ValueError("gate must be > 0 m and lost_after >= 1 frame")


class PoseMapper:
    """Blobs of one frame -> ``[(robot, x [m], y [m], theta [rad])]`` in the arena frame; counters in ``stats``."""

    def __init__(self, s: MapperSettings) -> None:
        self.s = s
        self.last: dict[str, tuple[float, float]] = dict(s.initial)
        self.missed: dict[str, int] = {r: 0 for r in [*s.ids.values(), *s.initial]}
        self.lost: set[str] = set()
        self.stats = {k: 0 for k in COUNTERS}

    def _arena(self, p) -> tuple[float, float, float]:
        s = self.s
        if s.pixels_per_meter is not None:
            x, y = p.x_img / s.pixels_per_meter, -p.y_img / s.pixels_per_meter
        else:
            scale = 1e-3 if s.units == "mm" else 1.0
            x, y = p.x_world * scale, p.y_world * scale
        theta = float(wrap_angle(s.heading_offset + s.heading_sign * p.theta_img))
        return x - s.origin[0], y - s.origin[1], theta

    def map(self, frame: Frame) -> list[tuple[str, float, float, float]]:
        out: dict[str, tuple[float, float, float]] = {}
        anonymous: list[tuple[float, float, float]] = []
        for p in frame.particles:
            pose = self._arena(p)
            robot = self.s.ids.get(p.id)
            if robot is not None and robot not in out:
                out[robot] = pose
            elif self.s.associate:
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
                if self.missed[robot] >= self.s.lost_after and robot not in self.lost:
                    self.lost.add(robot)
                    self.stats["lost_robots"] += 1
                    log.warning("robot %s not seen for %d frames: lost", robot, self.missed[robot])
        self.stats["frames"] += 1
        self.stats["poses"] += len(out)
        return [(r, *pose) for r, pose in out.items()]

    def _associate(self, blobs: list[tuple[float, float, float]], out: dict[str, tuple[float, float, float]]) -> None:
        free = [r for r in self.last if r not in out]
        pairs = sorted(
            (math.hypot(b[0] - self.last[r][0], b[1] - self.last[r][1]), i, r) for i, b in enumerate(blobs) for r in free
        )
        used: set[int] = set()
        for d, i, r in pairs:
            if d > self.s.gate:
                break
            if i in used or r in out:
                continue
            out[r] = blobs[i]
            used.add(i)
        self.stats["unassociated"] += len(blobs) - len(used)


@dataclass
class TrackerSettings:
    host: str
    port: int
    mapper: MapperSettings
    swarm: str = "demo"
    layout: str = "2011"
    status_every: float = 10.0  # [s]


class Tracker:
    """The ``swarm tracker`` service on an open Zenoh session."""

    def __init__(self, session: zenoh.Session, s: TrackerSettings) -> None:
        self.session = session
        self.s = s
        self.keys = Keys(s.swarm)
        self.parser = NmeaParser(s.layout)
        self.mapper = PoseMapper(s.mapper)
        self.stats = self.mapper.stats
        self.seq: dict[str, int] = {}
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._t = 0.0  # the last frame's stamp [s, Unix time]: stamps only increase

    def counters(self) -> dict[str, int]:
        """Every counter: the mapper's and the parser's (bad checksums, malformed lines, ...)."""
        return {**self.stats, **{f"nmea_{k}": v for k, v in self.parser.stats.items()}}

    def _publish(self, stack: ExitStack, frame: Frame, t: float) -> None:
        for robot, x, y, theta in self.mapper.map(frame):
            pub = self._pubs.get(robot)
            if pub is None:
                pub = self._pubs[robot] = stack.enter_context(
                    self.session.declare_publisher(self.keys.pose(robot), congestion_control=zenoh.CongestionControl.BLOCK)
                )
            seq = self.seq.get(robot, 0)
            self.seq[robot] = seq + 1
            pub.put(CODECS["pose"].encode(Pose(robot=robot, t=t, seq=seq, x=x, y=y, theta=theta, source="tracker")))

    def run(self, stop: threading.Event) -> dict[str, int]:
        """Until ``stop``: connect (and reconnect with backoff), parse, publish; returns the counters."""
        next_status = time.monotonic() + self.s.status_every
        with ExitStack() as stack:
            stack.enter_context(self.session.liveliness().declare_token(self.keys.alive("world", "tracker")))  # for swarm status
            for conn in connections(self.s.host, self.s.port, "swistrack", stop, self.stats):
                conn.settimeout(RECV_TIMEOUT)
                try:
                    conn.sendall(subscribe_command())
                    while not stop.is_set():
                        try:
                            data = conn.recv(65536)
                        except TimeoutError:
                            data = None
                        if data == b"":
                            log.warning("swistrack %s:%d closed the connection", self.s.host, self.s.port)
                            break
                        if data:
                            now = time.time()  # the wall time the frames' STEP_STOP arrived
                            for frame in self.parser.feed(data):
                                # frames that arrived in one read would share a stamp: keep each frame's own
                                self._t = max(now, self._t + 1e-6)
                                self._publish(stack, frame, self._t)
                        if time.monotonic() >= next_status:
                            next_status = time.monotonic() + self.s.status_every
                            log.info("tracker status: %s", self.counters())
                except OSError as exc:
                    log.warning("swistrack %s:%d: %s", self.s.host, self.s.port, exc.strerror or exc)
                self.parser.reset()  # a frame cut off by the disconnect is discarded, never half-published
        counters = self.counters()
        log.info("tracker final: %s", counters)
        return counters
