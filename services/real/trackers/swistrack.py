"""``swarm tracker``: SwisTrack's blobs -> each robot's ``pose`` on the bus (``source = "tracker"``).

A tracker is a protocol, a link and a mapper: :class:`~services.real.protocols.swistrack.NmeaParser`
(sans-IO: bytes in, frames out) on a :class:`~services.real.links.tcp.Link` to the SwisTrack server
(reconnection, the read loop, the status timer), :func:`blobs` (SwisTrack's particles in metres in the
tracker's frame: world coordinates, ``units = "mm"`` divided by 1000, or image coordinates with
``pixels_per_meter``, the image's downward y negated), then the generic
:class:`~services.real.trackers.mapper.PoseMapper` (identities, the arena frame, association) and the
one :class:`~services.real.trackers.publisher.PosePublisher`. A frame's stamp is the wall time its
``$STEP_STOP`` arrived.
"""

from __future__ import annotations

import logging
import threading
from contextlib import ExitStack
from typing import Annotated, Literal

import msgspec
import zenoh

from schemas.keys import Keys
from services.config.settings import Endpoint, Name, Seconds, default
from services.real.links.tcp import Link
from services.real.protocols.swistrack import LAYOUTS, Frame, NmeaParser, subscribe_command
from services.real.trackers.mapper import Blob, FrameSettings, Gate, IdentitySettings, LostAfter, Point, PoseMapper
from services.real.trackers.publisher import PosePublisher

log = logging.getLogger("swarm.tracker")
Layout = Literal[LAYOUTS]  # type: ignore[valid-type]


class TrackerOptions(FrameSettings, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Everything about a SwisTrack tracker but which robots it sees: the lab file's ``[tracker]``. The
    frame's fields (heading offset and sign, origin) are :class:`FrameSettings`'; units: m, rad;
    ``pixels_per_meter`` [px/m] selects image coordinates."""

    swistrack: Endpoint = "127.0.0.1:3000"
    layout: Layout = "2011"
    units: Literal["m", "mm"] = "m"
    pixels_per_meter: Annotated[float, msgspec.Meta(gt=0, le=1e6)] | None = None
    associate: bool = False
    gate: Gate = default(IdentitySettings, "gate")
    lost_after: LostAfter = default(IdentitySettings, "lost_after")
    status_every: Seconds = 10.0

    def frame(self) -> FrameSettings:
        return FrameSettings(heading_offset=self.heading_offset, heading_sign=self.heading_sign, origin=self.origin)


class TrackerSettings(TrackerOptions, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``swarm tracker``'s settings: the options, the swarm, and the robots' identities."""

    swarm: Name = "demo"
    ids: dict[int, Name] = msgspec.field(default_factory=dict)
    initial: dict[Name, Point] = msgspec.field(default_factory=dict)

    def __post_init__(self) -> None:
        self.identities()  # refuses a robot with two ids, a missing --initial, ...

    def identities(self) -> IdentitySettings:
        return IdentitySettings(ids=dict(self.ids), associate=self.associate, initial=dict(self.initial), gate=self.gate, lost_after=self.lost_after)


def blobs(frame: Frame, s: TrackerOptions) -> list[Blob]:
    """A SwisTrack frame's particles as blobs [m, rad] in the tracker's frame (x right, y up)."""
    out = []
    for p in frame.particles:
        if s.pixels_per_meter is not None:
            x, y = p.x_img / s.pixels_per_meter, -p.y_img / s.pixels_per_meter
        else:
            scale = 1e-3 if s.units == "mm" else 1.0
            x, y = p.x_world * scale, p.y_world * scale
        out.append(Blob(None if p.id == -1 else p.id, x, y, p.theta_img))
    return out


class SwisTrackMapper(PoseMapper):
    """SwisTrack frames -> robot poses (sans-IO): :func:`blobs`, then the generic mapper."""

    def __init__(self, s: TrackerSettings) -> None:
        super().__init__(s.identities(), s.frame())
        self.options = s

    def map_frame(self, frame: Frame) -> list[tuple[str, float, float, float]]:
        return self.map(blobs(frame, self.options), frame.number)


class Tracker:
    """The ``swarm tracker`` service on an open Zenoh session."""

    def __init__(self, session: zenoh.Session, s: TrackerSettings) -> None:
        self.session = session
        self.s = s
        self.keys = Keys(s.swarm)
        self.parser = NmeaParser(s.layout)
        self.mapper = SwisTrackMapper(s)
        self.link: Link | None = None

    @property
    def stats(self) -> dict[str, int]:
        return self.mapper.stats

    def counters(self) -> dict[str, int]:
        """Every counter: the mapper's, the link's and the parser's (bad checksums, malformed lines, ...)."""
        link = self.link.stats if self.link is not None else {}
        return {**self.mapper.stats, **link, **{f"nmea_{k}": v for k, v in self.parser.stats.items()}}

    def run(self, stop: threading.Event) -> dict[str, int]:
        """Until ``stop``: connect (and reconnect with backoff), parse, publish; returns the counters."""
        host, _, port = self.s.swistrack.rpartition(":")
        self.link = Link(host, int(port), "swistrack", stop, lambda: log.info("tracker status: %s", self.counters()), self.s.status_every)
        with ExitStack() as stack:
            stack.enter_context(self.session.liveliness().declare_token(self.keys.world("tracker")))  # for swarm status
            poses = PosePublisher(self.session, self.keys, stack)

            def on_data(data: bytes, now: float) -> None:
                for frame in self.parser.feed(data):
                    poses.publish(self.mapper.map_frame(frame), poses.stamp(now))

            def use(conn) -> None:  # type: ignore[no-untyped-def]
                self.mapper.new_connection()
                conn.send(subscribe_command())
                conn.stream(on_data)

            # a frame cut off by the disconnect is discarded, never half-published
            self.link.run(use, lost=self.parser.reset)
            self.mapper.stats["refused_poses"] = poses.refused
        counters = self.counters()
        log.info("tracker final: %s", counters)
        return counters
