"""``swarm fake-lab``: a lab on one machine for tests and dry runs: fake Khepera IIIs seen by a fake SwisTrack.

Written from the protocol facts (``shared/reference/PROTOCOLS.md``), like the two fakes it joins:
one :class:`~services.real.fake_khepera.FakeKhepera` TCP endpoint per robot (its wheels move it,
its encoders count) and one SwisTrack TCP server (:class:`LiveSwisTrack`) that sends every client
the fake robots' *true* poses as tracking steps at ``rate`` Hz, in the chosen ``$PARTICLE`` layout
and units, with tracker ids or as ``-1`` blobs (to exercise association), blurred by camera noise
drawn from the run's seeded generator.

Camera frame of the fake: image x = x * ``pixels_per_meter``, image y = -y * ``pixels_per_meter``
(image y points down), image heading = the true heading; world coordinates in m or mm. So
``swarm tracker`` with its defaults (heading offset 0, sign 1, origin 0) maps them back exactly.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from contextlib import ExitStack
from typing import Annotated, Literal

import msgspec
import numpy as np

from services.config.settings import Finite, Name, Settings
from services.real.fakes.khepera import FakeKhepera, FakeKheperaSettings
from services.real.fakes.listener import Listener
from services.real.protocols.swistrack import LAYOUTS, encode_line

log = logging.getLogger("swarm.fake-lab")
SEND_TIMEOUT = 1.0  # [s] a client that takes no bytes for this long is dropped, so one slow reader stalls nobody


NonNegative = Annotated[float, msgspec.Meta(ge=0, le=1e3)]
Port = Annotated[int, msgspec.Meta(ge=0, le=65535)]


class FakeOptions(Settings, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The fake camera: noise of each tracked coordinate [m] and heading [rad], tracking steps per second, and
    ``hide``: robot -> (from [s], for [s]) after the first client connected, the camera loses it (an occlusion,
    a bad blob: tests of stop-and-go). The lab file's ``[fake]``."""

    camera_noise: NonNegative = 0.005
    heading_noise: NonNegative = 0.02
    rate: Annotated[float, msgspec.Meta(gt=0, le=1000.0)] = 30.0
    hide: dict[Name, tuple[NonNegative, Annotated[float, msgspec.Meta(gt=0, le=1e6)]]] = msgspec.field(default_factory=dict)


class FakeLabSettings(FakeOptions, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``swarm fake-lab``: the robots (poses [m, m, rad]; missing: random in ``arena`` [m] from ``seed``), where each
    part listens (port 0: a free one), the tracker ids the camera reports (a robot without one is a -1 blob), and
    the camera's ``$PARTICLE`` layout, world units and image scale [px/m]."""

    robots: list[Name]
    poses: dict[Name, tuple[Finite, Finite, Finite]] = msgspec.field(default_factory=dict)
    host: str = "127.0.0.1"
    swistrack_port: Port = 3000
    khepera_ports: dict[Name, Port] = msgspec.field(default_factory=dict)
    ids: dict[Name, Annotated[int, msgspec.Meta(ge=0)]] = msgspec.field(default_factory=dict)
    layout: Literal[LAYOUTS] = "2011"  # type: ignore[valid-type]
    units: Literal["m", "mm"] = "m"
    pixels_per_meter: Annotated[float, msgspec.Meta(gt=0, le=1e6)] = 200.0
    arena: Annotated[float, msgspec.Meta(gt=0, le=1e4)] = 3.0
    seed: Annotated[int, msgspec.Meta(ge=0)] = 0

    def __post_init__(self) -> None:
        if len(set(self.robots)) != len(self.robots) or not self.robots:
            raise ValueError(f"give one or more distinct robots, not {self.robots}")
        for r in [*self.poses, *self.khepera_ports, *self.ids, *self.hide]:
            if r not in self.robots:
                raise ValueError(f"{r!r} is not one of the fake lab's robots {', '.join(self.robots)}")
        ids = list(self.ids.values())
        if len(set(ids)) != len(ids):
            raise ValueError(f"tracker ids must be distinct, got {self.ids}")


def particle_line(layout: str, pid: int, x: float, y: float, theta: float, units: str, ppm: float) -> bytes:
    """One ``$PARTICLE`` line for a blob at (x, y) [m] heading ``theta`` [rad] in the fake camera's frame."""
    k = 1000.0 if units == "mm" else 1.0
    xi, yi, xw, yw = round(x * ppm, 2), round(-y * ppm, 2), round(x * k, 4), round(y * k, 4)
    th = round(theta, 5)
    if layout == "2011":
        return encode_line("PARTICLE", pid, xi, yi, th, xw, yw)
    return encode_line("PARTICLE", pid, xi, yi, xw, yw, 300.0, th, 0.8)  # area [px^2] and compactness: plausible


class LiveSwisTrack(Listener):
    """A SwisTrack server streaming the given robots' poses; ``with`` binds it, ``serve(stop)`` streams."""

    def __init__(self, s: FakeLabSettings, kheperas: dict[str, FakeKhepera], rng: np.random.Generator) -> None:
        self.s = s
        self.kheperas = kheperas
        self.rng = rng
        self.frame = 0
        self.clients: list[socket.socket] = []
        self.connections = 0
        self.first_client: float | None = None  # monotonic time the first client connected
        self._lock = threading.Lock()

    def __enter__(self) -> "LiveSwisTrack":
        self._listen(self.s.host, self.s.swistrack_port)
        return self

    def __exit__(self, *exc: object) -> None:
        with self._lock:
            for c in self.clients:
                c.close()
            self.clients.clear()
        self.close()

    def step_bytes(self) -> bytes:
        """The next tracking step: every robot's true pose, blurred by the camera."""
        s = self.s
        lines = [encode_line("STEP_START"), encode_line("FRAMENUMBER", self.frame)]
        self.frame += 1
        since = None if self.first_client is None else time.monotonic() - self.first_client
        for robot, k in self.kheperas.items():
            x, y, th = k.pose()
            hide = s.hide.get(robot)
            if hide is not None and since is not None and hide[0] <= since < hide[0] + hide[1]:
                continue
            dx, dy, dth = self.rng.normal(0.0, 1.0, 3) * (s.camera_noise, s.camera_noise, s.heading_noise)
            theta = math.atan2(math.sin(th + dth), math.cos(th + dth))
            lines.append(particle_line(s.layout, s.ids.get(robot, -1), x + dx, y + dy, theta, s.units, s.pixels_per_meter))
        lines.append(encode_line("STEP_STOP"))
        return b"".join(lines)

    def _accept(self, stop: threading.Event) -> None:
        while (client := self.accept(stop)) is not None:
            conn, addr = client
            conn.settimeout(SEND_TIMEOUT)
            with self._lock:
                self.clients.append(conn)
                self.connections += 1
                if self.first_client is None:
                    self.first_client = time.monotonic()
            log.info("swistrack client %s:%d connected", *addr[:2])

    def serve(self, stop: threading.Event) -> None:
        accept = threading.Thread(target=self._accept, args=(stop,), name="fake-swistrack-accept", daemon=True)
        accept.start()
        period = 1.0 / self.s.rate
        at = time.monotonic()
        while not stop.is_set():
            at += period
            delay = at - time.monotonic()
            if delay > 0 and stop.wait(delay):
                break
            if delay < -1.0:  # far behind (a stalled machine): do not send a burst of old poses
                at = time.monotonic()
            data = self.step_bytes()
            with self._lock:
                clients = list(self.clients)
            for c in clients:
                try:
                    c.sendall(data)
                except OSError:  # gone, or not reading: dropped (it may connect again)
                    log.info("swistrack client dropped")
                    with self._lock:
                        self.clients.remove(c)
                    c.close()
        accept.join(timeout=2.0)


class FakeLab:
    """The fake robots and camera; ``with`` binds every socket (ports known), ``serve(stop)`` runs them."""

    def __init__(self, s: FakeLabSettings, rng: np.random.Generator) -> None:
        self.s = s
        self.rng = rng
        self.kheperas: dict[str, FakeKhepera] = {}
        for r in s.robots:
            pose = s.poses.get(r)
            if pose is None:
                x, y = rng.uniform(-s.arena / 2, s.arena / 2, 2)
                pose = (float(x), float(y), float(rng.uniform(-math.pi, math.pi)))
            self.kheperas[r] = FakeKhepera(FakeKheperaSettings(host=s.host, port=s.khepera_ports.get(r, 0), pose=pose))
        self.camera = LiveSwisTrack(s, self.kheperas, rng)

    def __enter__(self) -> "FakeLab":
        with ExitStack() as stack:
            for k in self.kheperas.values():
                stack.enter_context(k)
            stack.enter_context(self.camera)
            self._stack = stack.pop_all()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    def endpoints(self) -> dict[str, str]:
        """Where each part listens: ``swistrack`` and each robot, as HOST:PORT."""
        out = {"swistrack": f"{self.s.host}:{self.camera.port}"}
        out.update({r: f"{self.s.host}:{k.port}" for r, k in self.kheperas.items()})
        return out

    def serve(self, stop: threading.Event) -> None:
        threads = [threading.Thread(target=k.serve, args=(stop,), name=f"fake-khepera-{r}", daemon=True) for r, k in self.kheperas.items()]
        for t in threads:
            t.start()
        try:
            self.camera.serve(stop)
        finally:
            stop.set()
            for t in threads:
                t.join(timeout=2.0)
