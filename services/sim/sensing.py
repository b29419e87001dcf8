"""``swarm sense``: virtual range-and-bearing sensing from the robots' poses, simulated and tracked alike.

What lets a real robot and a simulated one observe each other: every robot's ``pose`` (from the
simulator or the SwisTrack tracker) in, each robot's ``obs`` out, drawn with the scenario's noise
model, observation rate, maximum range, drop probability and graph through the same core functions
the simulator uses (:func:`agents.core.range_bearing.range_bearing`, :meth:`RangeBearingNoise.observe`).

:class:`VirtualSensing` is sans-IO (poses and times in, readings out); :class:`SensingService` is the
adapter. Each (observer, neighbour) pair is observed every ``1 / obs_rate`` seconds of wall time with
a random phase; a pair is skipped (counted) when either pose is older than ``max_pose_age``.
"""

from __future__ import annotations

import logging
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from typing import Annotated

import msgspec
import numpy as np
import zenoh

from agents.core.range_bearing import RangeBearingNoise, range_bearing
from schemas.codec import CODECS, Publication, Rejections
from schemas.keys import Keys
from schemas.messages import Pose, Reading
from services.config.scenario import WorldSection
from services.config.settings import Seconds, Settings, default

log = logging.getLogger("swarm.sense")
COUNTERS = ("poses", "readings", "out_of_range", "dropped", "stale_poses", "messages",
            "impossible_poses", "teleports", "backwards_stamps", "future_stamps", "relocations", "second_source")  # fmt: skip
# What a pose can be (a pose beyond is a tracker's or a publisher's error, never a range to sense): every coordinate
# within MAX_COORD of the origin; from one pose of a robot to its next, no faster than MAX_SPEED (jumps within
# MIN_JUMP are jitter), its stamp never earlier, and never ahead of the time between their arrivals by more than
# MAX_STAMP_LEAD. A pose that breaks one of these is held as a candidate: the next one continuing it (a robot
# carried across the arena, a publisher restarted with a new clock) moves the robot's track there (a relocation).
MAX_COORD = 1000.0  # [m] no lab arena is a kilometre across
MAX_SPEED = 10.0  # [m/s] thirty times a Khepera III's 0.3 m/s
MIN_JUMP = 0.5  # [m]
MAX_STAMP_LEAD = 1.0  # [s]


class SenseOptions(Settings, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``swarm sense``'s own options (the rest is the scenario's): no reading from a pose older than
    ``max_pose_age`` [s]; due readings looked for every ``period`` [s]; counters every ``status_every`` [s]."""

    max_pose_age: Annotated[float, msgspec.Meta(gt=0, le=60.0)] = 0.3
    period: Annotated[float, msgspec.Meta(gt=0, le=1.0)] = 0.02
    status_every: Seconds = 10.0


@dataclass
class SensingSettings:
    """What :class:`VirtualSensing` runs on: the robots, the graph (observer -> the robots it observes), the
    noise model, the observation rate [Hz] per pair, the maximum range [m], the drop probability, and the options."""

    robots: list[str]
    neighbors: dict[str, list[str]]
    noise: RangeBearingNoise
    obs_rate: float = default(WorldSection, "obs_rate")
    max_range: float = float("inf")
    drop_prob: float = 0.0
    options: SenseOptions = SenseOptions()
    swarm: str = "demo"
    seed: int = 0


def _discontinuity(a: tuple[float, ...], b: tuple[float, ...]) -> str | None:
    """Why pose ``b`` (x, y, theta, received at, stamp) cannot follow pose ``a`` of the same robot, or None."""
    if b[4] < a[4]:
        return "backwards_stamps"
    if (b[4] - a[4]) - (b[3] - a[3]) > MAX_STAMP_LEAD:
        return "future_stamps"
    d = float(np.hypot(b[0] - a[0], b[1] - a[1]))
    if d > MIN_JUMP and d / max(b[3] - a[3], b[4] - a[4], 1e-3) > MAX_SPEED:
        return "teleports"
    return None


class VirtualSensing:
    """Due readings of every observer from the latest poses; ``stats`` counts what was made and what was not."""

    def __init__(self, s: SensingSettings, rng: np.random.Generator, now: float) -> None:
        self.s = s
        self.rng = rng
        self.poses: dict[str, tuple[float, float, float, float, float]] = {}  # robot -> (x, y, theta, received at, stamp)
        self.sources: dict[str, str | None] = {}  # robot -> the source of its first pose
        self._candidates: dict[str, tuple[float, float, float, float, float]] = {}  # a pose that broke its robot's track
        self._second_noted: set[str] = set()
        self.pairs = [(i, j) for i in s.robots for j in s.neighbors.get(i, []) if j != i]
        period = 1.0 / s.obs_rate
        self.due = {pair: now + float(rng.uniform(0.0, period)) for pair in self.pairs}
        self.stats = {k: 0 for k in COUNTERS}

    def update(self, robot: str, x: float, y: float, theta: float, now: float, t: float | None = None, source: str | None = None) -> bool:
        """A pose of ``robot`` received at ``now`` [s], stamped ``t`` [s] (None: ``now``), from ``source``; False
        when it is not possible (counted, dropped; see MAX_COORD)."""
        t = now if t is None else t
        if not (abs(x) <= MAX_COORD and abs(y) <= MAX_COORD):
            self.stats["impossible_poses"] += 1
            return False
        first = self.sources.setdefault(robot, source)
        if source is not None and first is not None and source != first:
            # two publishers of one robot's pose (a replay onto a live swarm, a second tracker): the first one keeps it
            self.stats["second_source"] += 1
            if robot not in self._second_noted:
                self._second_noted.add(robot)
                log.warning("%s: poses from a second source (%s; its source is %s): dropped, counted in second_source", robot, source, first)
            return False
        pose = (x, y, theta, now, t)
        last = self.poses.get(robot)
        if last is not None and (why := _discontinuity(last, pose)) is not None:
            cand = self._candidates.get(robot)
            if cand is None or _discontinuity(cand, pose) is not None:
                self._candidates[robot] = pose
                self.stats[why] += 1
                return False
            self.stats["relocations"] += 1
            log.warning("%s: its poses continue from (%.2f, %.2f) m at stamp %.3f s: its track moves there", robot, x, y, t)
        self._candidates.pop(robot, None)
        self.poses[robot] = pose
        self.stats["poses"] += 1
        return True

    def readings(self, now: float) -> dict[str, list[Reading]]:
        """The readings due at ``now`` [s], per observer (pairs whose time has come are rescheduled)."""
        period = 1.0 / self.s.obs_rate
        due = [pair for pair in self.pairs if self.due[pair] <= now]
        out: dict[str, list[Reading]] = {}
        fresh = []
        for pair in due:
            self.due[pair] += period * max(1.0, np.ceil((now - self.due[pair]) / period))  # no burst after a pause
            a, b = self.poses.get(pair[0]), self.poses.get(pair[1])
            if a is None or b is None or now - a[3] > self.s.options.max_pose_age or now - b[3] > self.s.options.max_pose_age:
                self.stats["stale_poses"] += 1
                continue
            fresh.append((pair, a, b))
        if not fresh:
            return out
        pi = np.array([a[:3] for _, a, _ in fresh])
        pj = np.array([b[:3] for _, _, b in fresh])
        e, alpha = range_bearing(pi, pj)
        z = self.s.noise.observe(e, alpha, self.rng)
        keep = e <= self.s.max_range
        self.stats["out_of_range"] += int((~keep).sum())
        if self.s.drop_prob > 0:
            dropped = self.rng.random(e.shape) < self.s.drop_prob
            self.stats["dropped"] += int((dropped & keep).sum())
            keep &= ~dropped
        for k, ((i, j), _, _) in enumerate(fresh):
            if keep[k]:
                out.setdefault(i, []).append(Reading(neighbor=j, t=now, range=float(z[k, 0]), bearing=float(z[k, 1])))
                self.stats["readings"] += 1
        return out


@dataclass
class SensingService:
    session: zenoh.Session
    s: SensingSettings
    rejections: Rejections = field(default_factory=Rejections)

    def run(self, stop: threading.Event) -> dict[str, int]:
        from agents.core.seeding import sensing_generator

        keys = Keys(self.s.swarm)
        t0 = time.time()
        core = VirtualSensing(self.s, sensing_generator(self.s.seed), t0)
        lock = threading.Lock()
        known = set(self.s.robots)

        def on_pose(sample: zenoh.Sample) -> None:
            try:
                robot, _ = keys.parse(str(sample.key_expr))
            except ValueError:
                return
            if robot not in known:
                return
            pose = CODECS["pose"].decode(sample.payload.to_bytes(), str(sample.key_expr), self.rejections, robot=robot)
            if isinstance(pose, Pose):
                with lock:
                    core.update(robot, pose.x, pose.y, pose.theta, time.time(), pose.t, pose.source)

        with ExitStack() as stack:
            pubs = {
                r: Publication("obs", stack.enter_context(self.session.declare_publisher(keys.obs(r), congestion_control=zenoh.CongestionControl.BLOCK)).put)
                for r in self.s.robots
            }
            stack.enter_context(self.session.declare_subscriber(keys.every("pose"), on_pose))
            stack.enter_context(self.session.liveliness().declare_token(keys.world("sense")))  # for swarm status
            next_status = time.monotonic() + self.s.options.status_every
            while not stop.wait(self.s.options.period):
                now = time.time()
                with lock:
                    due = core.readings(now)
                for robot, readings in due.items():
                    pubs[robot].send(robot=robot, t=now, readings=readings)
                    core.stats["messages"] += 1
                if time.monotonic() >= next_status:
                    next_status = time.monotonic() + self.s.options.status_every
                    log.info("sense status: %s", core.stats)
        counters = {**core.stats, "rejected_poses": self.rejections.total}
        log.info("sense final: %s", counters)
        return counters
