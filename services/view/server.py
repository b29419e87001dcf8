"""``swarm view``: the swarm live in a browser. One page (``static/``) and a WebSocket of compact state.

Two halves:

- :class:`ViewState`, sans-IO: bus samples and liveliness changes in (key, payload, receive time),
  compact frames out. It keeps every robot's latest pose and a trail (the last ``TRAIL_SECONDS`` of
  the robot's own time stamps, a point every ``TRAIL_STEP`` s), each agent's beliefs turned into the
  arena frame, the pairwise RMSE over time (the paper's metric, from the latest poses), and the
  swarm's health: processes alive by role (liveliness tokens; a token's DELETE is a death), the
  message rate per key kind, payloads rejected by the validating codecs, sequence gaps per key, and
  robots whose commands are stale (no ``cmd_vel`` for ``STALE_COMMAND`` s of wall time, the
  simulator's and the gateway's deadman).
- :class:`ViewServer`: the adapter. Zenoh ring channels (stored without Python, as the agent does)
  drained every ``FRAME_PERIOD`` s by one asyncio loop in a thread of its own, which also serves the
  page over HTTP and the WebSocket ``/ws`` (the ``websockets`` package: plain HTTP through
  ``process_request``). At most one frame per ``FRAME_PERIOD`` (20 per second) goes to each client,
  whatever the swarm's size: a slow client gets the latest frame, never a backlog.

Frames (JSON): ``robots`` whole every time (name, source, t, x, y, theta, agent state, stale);
``beliefs`` and ``rmse`` as what changed since the client's last frame (a new client, or a new run,
gets everything with ``reset``). A belief is in its observer's frame (x forward, y left,
:class:`schemas.messages.NeighborBelief`): it is drawn with the observer's pose at the belief's
time stamp when that pose is known (lockstep: the same tick), else its latest pose (real time: an
agent stamps beliefs with its own clock): mean ``p + R(theta) m``, covariance ``R(theta) S R(theta)^T``,
sent as the 2-sigma ellipse (centre, semi-axes, angle in the arena frame).

Swarm time: the clock's tick when there is a clock (lockstep), else the latest time stamp of the
simulated (or replayed) poses, else of the tracked ones; the real-time factor is its rate against the
wall clock over the last ``RTF_WINDOW`` s. Nothing here publishes on the bus or declares a token: a
viewer only listens, so it works unchanged on ``swarm replay`` (whose recording has no liveliness:
the health panel then shows no process, and says so).
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import math
import re
import socket
import sys
import threading
import time
from collections import Counter, deque
from itertools import islice
from contextlib import suppress
from dataclasses import dataclass, field
from http import HTTPStatus
from importlib import resources
from typing import IO, Any
from urllib.parse import urlsplit

import msgspec
import numpy as np

from agents.core.geometry import relative_to_odom
from schemas.codec import CODECS, Rejections
from schemas.keys import ROBOT_KINDS, Keys

log = logging.getLogger("swarm.view")

DEFAULT_HTTP = "127.0.0.1:8080"
FRAME_PERIOD = 0.05  # [s] the loop drains the bus and sends at most one frame per client this often: 20 per second
TRAIL_SECONDS = 10.0  # [s] of a robot's own time stamps
TRAIL_STEP = 0.1  # [s] between two trail points
RECENT_POSES = 64  # per robot, to find the pose a belief's time stamp belongs to
STALE_COMMAND = 0.5  # [s] wall time without a cmd_vel: the simulator's and the gateway's deadman
SILENT_POSE = 5.0  # [s] wall time without a pose: the robot is left out of the RMSE and shown as silent
RATE_WINDOW = 2.0  # [s] message rates are counted over this window
RATE_BUCKET = 0.25  # [s]
RATE_BUCKETS = round(RATE_WINDOW / RATE_BUCKET)
RTF_WINDOW = 2.0  # [s]
CLOCK_FRESH = 2.0  # [s] a clock heard this recently gives the swarm time
RMSE_STEP = 0.1  # [s] of swarm time between two RMSE points
RMSE_KEEP = 6000  # points (10 min of swarm time at RMSE_STEP)
NEW_RUN = 1.0  # [s] a time stamp this far behind the last one starts a new run (trail and RMSE cleared)
MAX_SEQ_JUMP = 100_000  # a sequence number this far ahead is a restarted or foreign publisher, not lost messages
RING_CAPACITY = 65_536  # samples waiting between two drains (3 s of a 64-robot swarm)
MAX_CLIENTS = 32
# processes shown dead (their token gone): the most recent this many; older ones are forgotten and counted, so
# a client that declares and undeclares tokens under new names cannot grow the view and every frame without end
DEAD_PROCS_KEPT = 256
ELLIPSE_SIGMA = 2.0
KINDS = (*ROBOT_KINDS, "clock")
STATIC_FILES = {"/": ("index.html", "text/html; charset=utf-8"), "/index.html": ("index.html", "text/html; charset=utf-8"),
                "/view.js": ("view.js", "text/javascript; charset=utf-8"), "/view.css": ("view.css", "text/css; charset=utf-8")}  # fmt: skip

_json = msgspec.json.Encoder()


class ViewError(RuntimeError):
    """The viewer cannot start (a bad or busy --http address), in one line."""


# ---------------------------------------------------------------------------------------------- state


class _Robot:
    __slots__ = ("name", "source", "t", "x", "y", "theta", "recv", "recent", "trail", "trail_n", "trail_epoch", "cmd_recv", "first_recv")

    def __init__(self, name: str) -> None:
        self.name = name
        self.source = ""
        self.t: float | None = None
        self.x = self.y = self.theta = 0.0
        self.recv: float | None = None  # [s, monotonic] the latest pose
        self.first_recv: float | None = None
        self.recent: deque[tuple[float, float, float, float]] = deque(maxlen=RECENT_POSES)
        self.trail: deque[tuple[float, float, float]] = deque()
        self.trail_n = 0  # points appended since the trail last started again
        self.trail_epoch = 0  # bumped when it starts again (a new run)
        self.cmd_recv: float | None = None


def belief_ellipses(pose: tuple[float, float, float], rows: np.ndarray, sigma: float = ELLIPSE_SIGMA) -> np.ndarray:
    """Beliefs of one observer at ``pose`` (x, y, theta) in the arena frame: rows (K, 5) of the observer-frame
    mean x, y and cov_xx, cov_xy, cov_yy -> (K, 5) centre x, y [m], semi-axes (major, minor) [m] of the
    ``sigma`` ellipse, and the major axis's angle [rad] in the arena frame."""
    cx, cy = relative_to_odom(rows[None, :, 0], rows[None, :, 1], np.array([pose], dtype=np.float64))
    cx, cy = cx[0], cy[0]
    a, b, d = rows[:, 2], rows[:, 3], rows[:, 4]
    half = 0.5 * (a + d)
    root = np.sqrt(np.maximum(0.25 * (a - d) ** 2 + b * b, 0.0))
    major = sigma * np.sqrt(np.maximum(half + root, 0.0))
    minor = sigma * np.sqrt(np.maximum(half - root, 0.0))
    # the eigenvector's angle in the observer's frame, turned by its heading: R S R^T has the eigenvectors R v
    angle = 0.5 * np.arctan2(2.0 * b, a - d) + pose[2]
    angle = np.mod(angle + 0.5 * np.pi, np.pi) - 0.5 * np.pi
    return np.stack([cx, cy, major, minor, angle], axis=-1)


def _r(v: float, digits: int = 4) -> float:
    return round(float(v), digits)


class ViewState:
    """What the page shows, from the bus. Not thread-safe: one thread feeds it and reads frames (the server's loop)."""

    def __init__(self, swarm: str) -> None:
        self.keys = Keys(swarm)
        self.swarm = swarm
        self.rejections = Rejections(logger=log)
        self.robots: dict[str, _Robot] = {}
        self.tokens: dict[tuple[str, str], list[Any]] = {}  # (robot, role) -> [alive, changed at (monotonic)]
        self._dead: deque[tuple[str, str]] = deque()  # (robot, role) in the order their tokens went
        self.procs_forgotten = 0  # dead processes dropped from the view past DEAD_PROCS_KEPT
        self.beliefs: dict[str, tuple[int, bytes, int]] = {}  # observer -> (version, JSON list of ellipses, count)
        self.belief_version = 0
        self.messages: Counter[str] = Counter()
        self.gaps: Counter[str] = Counter()
        self.foreign = 0
        self._seq: dict[str, int] = {}
        self._buckets: dict[str, deque[list[float]]] = {k: deque() for k in KINDS}
        self.version = 0  # bumped by everything a frame shows
        self._t_clock: float | None = None
        self._clock_recv = -math.inf
        self._t_sim: float | None = None
        self._t_track: float | None = None
        self._rtf: deque[tuple[float, float]] = deque()
        self.rmse: deque[tuple[float, float]] = deque(maxlen=RMSE_KEEP)
        self.rmse_count = 0  # points appended in this epoch (the deque keeps the last RMSE_KEEP)
        self.epoch = 0  # a new run (time going back) clears the RMSE curve
        self._last_rmse_t: float | None = None
        self._instant: float | None = None  # the time stamp of the poses arriving now (of the swarm time's base)
        self._instant_recv = -math.inf
        self._instant_done = True
        self._frame_cache: tuple[int, bytes] | None = None

    # ---- input

    def sample(self, key: str, payload: bytes, now: float) -> None:
        """One bus sample received at ``now`` [s, monotonic]."""
        try:
            robot, kind = self.keys.parse(key)
        except ValueError:
            self.foreign += 1
            return
        if kind == "alive":
            return
        self.messages[kind] += 1
        self._count_rate(kind, now)
        msg = CODECS[kind].decode(payload, key, self.rejections, robot=robot)
        self.version += 1
        if msg is None:
            return
        last = self._seq.get(key)
        if last is not None and last + 1 < msg.seq <= last + MAX_SEQ_JUMP:
            self.gaps[kind] += msg.seq - last - 1
        self._seq[key] = msg.seq
        if kind == "pose":
            self._pose(msg, now)
        elif kind == "belief":
            self._belief(msg)
        elif kind == "cmd_vel":
            self._robot(msg.robot).cmd_recv = now
        elif kind == "clock":
            if self._t_clock is not None and msg.t < self._t_clock - NEW_RUN:
                self._new_epoch()
            self._t_clock, self._clock_recv = msg.t, now

    def token(self, key: str, alive: bool, now: float) -> None:
        """A liveliness token appeared (``alive``) or its DELETE arrived."""
        try:
            robot, kind = self.keys.parse(key)
        except ValueError:
            return
        if kind != "alive" or robot is None:
            return
        role = str(key).rsplit("/", 1)[-1]
        entry = self.tokens.get((robot, role))
        if entry is not None and entry[0] == alive:
            return
        self.tokens[(robot, role)] = [alive, now]
        if not alive:
            self._dead.append((robot, role))
            while len(self._dead) > DEAD_PROCS_KEPT:
                old = self._dead.popleft()
                entry = self.tokens.get(old)
                if entry is not None and not entry[0]:  # still dead (not back since): forgotten
                    del self.tokens[old]
                    self.procs_forgotten += 1
        if role == "agent" and not alive and robot in self.beliefs:
            self._set_beliefs(robot, b"[]", 0)  # a dead agent believes nothing any more
        self.version += 1

    def _robot(self, name: str) -> _Robot:
        r = self.robots.get(name)
        if r is None:
            r = self.robots[name] = _Robot(name)
        return r

    def _count_rate(self, kind: str, now: float) -> None:
        b = self._buckets[kind]
        slot = math.floor(now / RATE_BUCKET)
        if b and b[-1][0] == slot:
            b[-1][1] += 1
        else:
            b.append([slot, 1])
            while b and b[0][0] < slot - RATE_BUCKETS:
                b.popleft()

    def _pose(self, msg: Any, now: float) -> None:
        r = self._robot(msg.robot)
        t = msg.t
        if r.t is not None and t < r.t - NEW_RUN:
            r.trail.clear()
            r.recent.clear()
            r.trail_n = 0
            r.trail_epoch += 1
        base = "tracker" if msg.source == "tracker" else "sim"
        if base == "sim" or self._t_sim is None:  # the poses that give the swarm time also give the RMSE's instants
            if self._instant is not None and t > self._instant + 1e-9:
                self._complete_instant()  # every robot's pose of the previous instant is in: before this one moves
            self._instant, self._instant_recv, self._instant_done = t, now, False
        r.source, r.t, r.x, r.y, r.theta, r.recv = msg.source, t, msg.x, msg.y, msg.theta, now
        if r.first_recv is None:
            r.first_recv = now
        r.recent.append((t, msg.x, msg.y, msg.theta))
        if not r.trail or t >= r.trail[-1][0] + TRAIL_STEP:
            r.trail.append((t, msg.x, msg.y))
            r.trail_n += 1
            while r.trail[0][0] < t - TRAIL_SECONDS:
                r.trail.popleft()
        if msg.source == "tracker":
            self._t_track = t if self._t_track is None else max(self._t_track, t)
        else:
            if self._t_sim is not None and t < self._t_sim - NEW_RUN:
                self._t_sim = None
                self._new_epoch()
            self._t_sim = t if self._t_sim is None else max(self._t_sim, t)

    def _pose_at(self, r: _Robot, t: float) -> tuple[float, float, float]:
        for pt, x, y, th in reversed(r.recent):
            if abs(pt - t) < 1e-6:
                return x, y, th
            if pt < t:
                break
        return r.x, r.y, r.theta

    def _belief(self, msg: Any) -> None:
        r = self.robots.get(msg.robot)
        if r is None or r.t is None or not msg.neighbors:
            self._set_beliefs(msg.robot, b"[]", 0)  # no pose to place it yet: nothing drawn
            return
        rows = np.array([(n.x, n.y, n.cov_xx, n.cov_xy, n.cov_yy) for n in msg.neighbors], dtype=np.float64)
        e = np.round(belief_ellipses(self._pose_at(r, msg.t), rows), 4).tolist()
        out = [[n.neighbor, *row] for n, row in zip(msg.neighbors, e)]
        self._set_beliefs(msg.robot, _json.encode(out), len(out))

    def _set_beliefs(self, observer: str, fragment: bytes, count: int) -> None:
        self.belief_version += 1
        self.beliefs[observer] = (self.belief_version, fragment, count)

    def _new_epoch(self) -> None:
        self.epoch += 1
        self.rmse.clear()
        self.rmse_count = 0
        self._last_rmse_t = None
        self._rtf.clear()

    # ---- derived

    def swarm_time(self, now: float) -> float | None:
        if self._t_clock is not None and now - self._clock_recv < CLOCK_FRESH:
            return self._t_clock
        return self._t_sim if self._t_sim is not None else self._t_track

    def _complete_instant(self) -> None:
        """The RMSE of the latest poses, at the instant whose poses are all in (at most one point per RMSE_STEP)."""
        t = self._instant
        self._instant_done = True
        if t is None:
            return
        if self._last_rmse_t is not None and t < self._last_rmse_t - NEW_RUN:
            self._new_epoch()
        if self._last_rmse_t is not None and t < self._last_rmse_t + RMSE_STEP:
            return
        latest = self._instant_recv
        xy = [(r.x, r.y) for r in self.robots.values() if r.recv is not None and latest - r.recv < SILENT_POSE]
        if len(xy) < 2:
            return
        p = np.asarray(xy)
        i, j = np.triu_indices(len(xy), 1)
        rmse = float(np.sqrt(np.mean(np.sum((p[i] - p[j]) ** 2, axis=1))))
        self.rmse.append((_r(t, 3), _r(rmse)))
        self.rmse_count += 1
        self._last_rmse_t = t
        self.version += 1

    def tick(self, now: float) -> None:
        """Once per frame period: the real-time factor's samples; an instant no newer pose has followed for a
        frame period is complete (the last one of a run, a paused swarm)."""
        if not self._instant_done and now - self._instant_recv >= FRAME_PERIOD:
            self._complete_instant()
        t = self.swarm_time(now)
        if t is None:
            return
        self._rtf.append((now, t))
        while self._rtf and self._rtf[0][0] < now - RTF_WINDOW:
            self._rtf.popleft()

    def rtf(self) -> float | None:
        if len(self._rtf) < 2:
            return None
        (w0, t0), (w1, t1) = self._rtf[0], self._rtf[-1]
        return (t1 - t0) / (w1 - w0) if w1 - w0 >= 0.5 else None

    def rates(self, now: float) -> dict[str, float]:
        slot = math.floor(now / RATE_BUCKET)
        first = slot - RATE_BUCKETS  # the whole buckets before the current one (partial): the last RATE_WINDOW s
        out = {}
        for kind, b in self._buckets.items():
            n = sum(c for s, c in b if first <= s < slot)
            if n or self.messages[kind]:
                out[kind] = round(n / RATE_WINDOW, 1)
        return out

    def agent_state(self, robot: str) -> int:
        """1: its agent's token is alive; 0: it was, and is gone; -1: no agent token seen (a replay, a robot without one)."""
        e = self.tokens.get((robot, "agent"))
        return -1 if e is None else int(bool(e[0]))

    def stale(self, now: float) -> list[str]:
        out = []
        for r in self.robots.values():
            if r.recv is None or now - r.recv > SILENT_POSE:
                continue
            since = r.cmd_recv if r.cmd_recv is not None else r.first_recv
            if since is not None and now - since > STALE_COMMAND:
                out.append(r.name)
        return sorted(out, key=_natural)

    def ellipse_count(self) -> int:
        return sum(c for _, _, c in self.beliefs.values())

    def common(self, now: float) -> dict[str, Any]:
        """What every client's frame shares: robots, swarm time, health."""
        robots = []
        stale = set(self.stale(now))
        for name in sorted(self.robots, key=_natural):
            r = self.robots[name]
            if r.t is None:
                continue
            silent = int(r.recv is None or now - r.recv > SILENT_POSE)
            robots.append([name, r.source, _r(r.t, 4), _r(r.x), _r(r.y), _r(r.theta), self.agent_state(name), int(name in stale), silent])
        roles: Counter[str] = Counter(role for (_, role), (alive, _) in self.tokens.items() if alive)
        procs = [[robot, role, bool(alive), _r(now - at, 2)] for (robot, role), (alive, at) in sorted(self.tokens.items(), key=lambda kv: (kv[0][1], _natural(kv[0][0])))]
        t = self.swarm_time(now)
        rtf = self.rtf()
        return {
            "type": "frame",
            "swarm": self.swarm,
            "t": None if t is None else _r(t, 3),
            "rtf": None if rtf is None else _r(rtf, 3),
            "clock": self._t_clock is not None and now - self._clock_recv < CLOCK_FRESH,
            "robots": robots,
            "ellipses": self.ellipse_count(),
            "health": {
                "roles": dict(sorted(roles.items())),
                "procs": procs,
                "procs_forgotten": self.procs_forgotten,
                "rates": self.rates(now),
                "received": sum(self.messages.values()),
                "rejected": sum(self.rejections.counts.values()),
                "rejected_by": self.rejections.by_reason(),
                "gaps": sum(self.gaps.values()),
                "gaps_by": dict(self.gaps),
                "stale": sorted(stale, key=_natural),
                "stale_after": STALE_COMMAND,
                "foreign": self.foreign,
            },
        }

    def frame_for(self, client: "ClientCursor", now: float) -> bytes:
        """The next frame for one client: the shared part (built once per version) and what this client has not seen."""
        if self._frame_cache is None or self._frame_cache[0] != self.version:
            self._frame_cache = (self.version, _json.encode(self.common(now)))
        shared = self._frame_cache[1]
        reset = client.epoch != self.epoch  # a new client, or a new run: everything again
        if reset:
            client.epoch, client.rmse_seen, client.beliefs_seen, client.trails_seen = self.epoch, 0, {}, {}
        new = self.rmse_count - client.rmse_seen
        rmse_reset = reset or new > len(self.rmse)  # further behind than the curve keeps: the whole curve again
        if rmse_reset:
            points = list(self.rmse)
        else:
            points = list(islice(self.rmse, len(self.rmse) - new, None)) if new > 0 else []
        client.rmse_seen = self.rmse_count
        parts = []
        for obs, (ver, frag, _) in self.beliefs.items():
            if client.beliefs_seen.get(obs) != ver:
                client.beliefs_seen[obs] = ver
                parts.append(_json.encode(obs) + b":" + frag)
        head = b'{"reset":' + _json.encode(reset) + b',"rmse_reset":' + _json.encode(rmse_reset) + b',"epoch":' + _json.encode(self.epoch)
        head += b',"rmse":' + _json.encode(points) + b',"beliefs":{' + b",".join(parts) + b"}"
        trails = {}  # name -> [whole (1: replace the client's trail, 0: append), new points]
        for name, r in self.robots.items():
            seen = client.trails_seen.get(name)
            if seen is None or seen[0] != r.trail_epoch or r.trail_n - seen[1] > len(r.trail):
                if r.trail or seen is not None:
                    trails[name] = [1, [[_r(t, 3), _r(x), _r(y)] for t, x, y in r.trail]]
            elif r.trail_n > seen[1]:
                trails[name] = [0, [[_r(t, 3), _r(x), _r(y)] for t, x, y in islice(r.trail, len(r.trail) - (r.trail_n - seen[1]), None)]]
            client.trails_seen[name] = (r.trail_epoch, r.trail_n)
        head += b',"trails":' + _json.encode(trails) + b',"trail_seconds":' + _json.encode(TRAIL_SECONDS)
        return head + b"," + shared[1:]


def _natural(name: str) -> tuple:
    """r2 before r10."""
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name))


@dataclass
class ClientCursor:
    """What one client has been sent: the RMSE epoch and count, each observer's belief version, each robot's trail."""

    epoch: int = -1
    rmse_seen: int = 0
    beliefs_seen: dict = field(default_factory=dict)
    trails_seen: dict = field(default_factory=dict)  # robot -> (trail epoch, points)


# ---------------------------------------------------------------------------------------------- server


def parse_http(text: str, flag: str = "--http") -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:8080`` for IPv6; port 0: a free one) -> (host, port); ViewError (naming ``flag``) otherwise."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    try:
        number = int(port)
    except ValueError:
        number = -1
    if not sep or not host or not 0 <= number < 65536:
        raise ViewError(f"{flag} expects HOST:PORT (e.g. 127.0.0.1:8080), got {text!r}")
    return host, number


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_http(text: str, flag: str = "--http") -> tuple[str, int]:
    """Refuse, before anything starts, an address that cannot be bound (ViewError, one line, naming ``flag``)."""
    host, port = parse_http(text, flag)
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise ViewError(f"{flag} {text}: cannot resolve {host}: {exc.strerror}") from None
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as exc:
            raise ViewError(f"{flag} {text}: cannot listen there: {exc.strerror or exc}") from None
    return host, port


def no_auth_warning(host: str, port: int) -> str | None:
    if is_loopback(host):
        return None
    return (f"warning: the viewer listens on {host}:{port}, not on loopback: the page has no authentication, "
            "anyone who can reach this address sees the swarm")  # fmt: skip


def _static(name: str) -> bytes:
    return resources.files("services.view").joinpath("static", name).read_bytes()


class ViewServer:
    """The viewer on an open Zenoh session: subscribers, and the HTTP + WebSocket server on an asyncio loop
    in a thread. ``start()`` returns once it listens (ViewError if it cannot); ``stop()`` undeclares and joins."""

    def __init__(self, session: Any, swarm: str, http: str = DEFAULT_HTTP) -> None:
        self.session = session
        self.host, self.port = parse_http(http)
        self.state = ViewState(swarm)
        self.keys = Keys(swarm)
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopping: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._subs: list[Any] = []
        self._clients: dict[Any, tuple[ClientCursor, asyncio.Event]] = {}
        self.frames_sent = 0

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def __enter__(self) -> "ViewServer":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> "ViewServer":
        """Subscribe and listen (once: a started server is returned as it is)."""
        import zenoh

        if self._thread is not None:
            return self
        self._data = self.session.declare_subscriber(self.keys.all(), zenoh.handlers.RingChannel(RING_CAPACITY))
        self._subs.append(self._data)
        # liveliness: a FIFO (never drops a DELETE); history: the tokens alive now arrive first
        self._tokens = self.session.liveliness().declare_subscriber(self.keys.every_alive(), zenoh.handlers.FifoChannel(4096), history=True)
        self._subs.append(self._tokens)
        self._thread = threading.Thread(target=self._run, name="swarm-view", daemon=True)
        self._thread.start()
        self._ready.wait(30)
        if self._error is not None or not self._ready.is_set():
            self.stop()
            err = self._error
            if isinstance(err, OSError):
                raise ViewError(f"{self.host}:{self.port}: the viewer cannot listen there: {err.strerror or err}") from None
            raise ViewError(f"the viewer did not start: {err or 'timed out'}")
        return self

    def stop(self) -> None:
        loop, stopping = self._loop, self._stopping
        if loop is not None and stopping is not None and not loop.is_closed():
            with suppress(RuntimeError):
                loop.call_soon_threadsafe(stopping.set)
        if self._thread is not None:
            self._thread.join(10)
            self._thread = None
        for s in self._subs:
            with suppress(Exception):
                s.undeclare()
        self._subs.clear()

    # ---- the loop's thread

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:  # reported by start() when it happens before the server listens
            self._error = exc
            if self._ready.is_set():
                log.error("viewer stopped: %s", exc)
            self._ready.set()

    async def _main(self) -> None:
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stopping = asyncio.Event()
        async with serve(self._client, self.host, self.port, process_request=self._http, compression=None, max_size=2**16,
                         ping_interval=20, ping_timeout=20, close_timeout=1, logger=logging.getLogger("swarm.view.http")) as server:  # fmt: skip
            if self.port == 0:
                self.port = next(iter(server.sockets)).getsockname()[1]
            self._ready.set()
            next_at = time.monotonic()
            while not self._stopping.is_set():
                now = time.monotonic()
                try:
                    self._drain(now)
                    self.state.tick(now)
                except Exception:  # a bug must not stop the page: said, and the next period goes on
                    log.exception("viewer: a frame period failed")
                for _, wake in self._clients.values():
                    wake.set()
                next_at += FRAME_PERIOD
                if next_at < now:  # late (a long drain): keep the period, never a burst
                    next_at = now + FRAME_PERIOD
                with suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(self._stopping.wait(), max(0.0, next_at - time.monotonic()))
            server.close(close_connections=True)

    def _drain(self, now: float) -> None:
        import zenoh

        st = self.state
        while (s := self._tokens.try_recv()) is not None:
            st.token(str(s.key_expr), s.kind == zenoh.SampleKind.PUT, now)
        recv = self._data.try_recv
        while (s := recv()) is not None:
            st.sample(str(s.key_expr), s.payload.to_bytes(), now)

    def _http(self, connection: Any, request: Any) -> Any:
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        path = urlsplit(request.path).path
        if path == "/ws":
            origin = request.headers.get("Origin")
            if origin is not None and urlsplit(origin).netloc != request.headers.get("Host"):
                return connection.respond(HTTPStatus.FORBIDDEN, "cross-origin WebSocket refused\n")
            if len(self._clients) >= MAX_CLIENTS:
                return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, "too many viewers\n")
            return None  # the WebSocket handshake goes on
        if path == "/state.json":
            body = _json.encode(self.state.common(time.monotonic()))
            ctype = "application/json"
        elif path in STATIC_FILES:
            name, ctype = STATIC_FILES[path]
            body = _static(name)
        elif path == "/favicon.ico":
            # the page carries its icon inline (index.html); a browser that asks anyway (state.json in a tab) gets
            # "no content" rather than a 404 in its console; a 204 has neither body nor Content-Length
            return Response(HTTPStatus.NO_CONTENT.value, HTTPStatus.NO_CONTENT.phrase, Headers([("Cache-Control", "max-age=86400")]), b"")
        else:
            return connection.respond(HTTPStatus.NOT_FOUND, "not found\n")
        headers = Headers([("Content-Type", ctype), ("Content-Length", str(len(body))), ("Cache-Control", "no-store"),
                           ("X-Content-Type-Options", "nosniff"), ("Referrer-Policy", "no-referrer"),
                           ("Content-Security-Policy", "default-src 'self'; connect-src 'self'; img-src 'self' data:; frame-ancestors 'none'")])  # fmt: skip
        return Response(200, "OK", headers, body)

    async def _client(self, ws: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        cursor, wake = ClientCursor(), asyncio.Event()
        self._clients[ws] = (cursor, wake)
        last = -math.inf
        try:
            wake.set()
            while True:
                await wake.wait()
                wake.clear()
                early = last + FRAME_PERIOD - time.monotonic()
                if early > 0:  # never two frames closer than FRAME_PERIOD: at most 20 a second to each client
                    await asyncio.sleep(early)
                last = time.monotonic()
                await ws.send(self.state.frame_for(cursor, last).decode())
                self.frames_sent += 1
        except ConnectionClosed:
            pass
        finally:
            self._clients.pop(ws, None)


def open_viewer(session: Any, swarm: str, http: str = DEFAULT_HTTP, out: IO[str] | None = None) -> ViewServer:
    """Start a viewer beside a main job (``swarm sim --view``, ``swarm lab --view``): prints its URL on ``out``
    (stdout) and, for an address off loopback, the no-authentication warning on stderr. Use it with ``with``."""
    server = ViewServer(session, swarm, http).start()
    warning = no_auth_warning(server.host, server.port)
    if warning:
        print(f"swarm view: {warning}", file=sys.stderr, flush=True)
    print(f"swarm view: {server.url} (swarm {swarm})", file=out or sys.stdout, flush=True)
    return server
