"""The agent process: one robot's Bayes filter and control law behind its own Zenoh keys.

Subscribes to ``obs``, ``odom`` (its own robot) and the swarm ``clock``; publishes ``cmd_vel`` and
``belief``; declares the liveliness token ``swarm/<swarm>/<robot>/alive/agent``.

Readings and odometry land in Zenoh ring channels that this process's own loop drains once per
step, so a step costs one wake-up, not one per message; a ring never blocks the session, and what
it overwrites shows up as a gap in the publisher's sequence numbers, which is counted. The clock
comes through a callback that only puts the raw sample on a queue (callbacks must never block).
Decoding, filtering and publishing happen in the loop. Two clocks:

- ``realtime``: a control step every ``period`` seconds of wall time on the latest odometry and
  the readings received since the last step; stale readings stop the robot (stop-and-go, per the
  controller); no odometry for ``odom_timeout`` seconds also stops it. Late periods are counted.
- ``lockstep``: exactly one twist per tick, stamped with the tick, computed once the tick's
  odometry and readings (one message each, same time stamp) have arrived.

SIGINT/SIGTERM: publish a zero twist, close the session, exit 0.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from agents.core.agent_step import AgentConfig, AgentCore
from agents.core.belief import Observations
from schemas.codec import CODECS, Rejections
from schemas.keys import Keys
from schemas.messages import Belief, NeighborBelief, Odometry, RangeBearing, Reading, Tick, Twist

log = logging.getLogger("swarm.agent")
INBOX_LIMIT = 100_000
MAX_NEIGHBORS = 64  # neighbours met on the fly; each costs a filter (512 particles)
CHANNEL_CAPACITY = 4096


@dataclass
class AgentSettings:
    """robot: bus name; neighbors: slot order (from a scenario's graph) or None to add neighbours as they
    are first seen; generator: the agent's random stream (see :mod:`agents.core.seeding`)."""

    robot: str
    agent: AgentConfig
    generator: np.random.Generator
    swarm: str = "demo"
    clock: str = "realtime"
    period: float = 0.064
    belief_every: int = 4
    neighbors: list[str] | None = None
    formation_distance: dict[str, float] | None = None
    odom_timeout: float = 0.5
    status_every: float = 10.0
    stats: dict[str, int] = field(default_factory=dict)


class AgentNode:
    """Runs one agent on an open session until ``stop`` is set (or a stop tick arrives in lockstep)."""

    def __init__(self, session: zenoh.Session, s: AgentSettings) -> None:
        if s.clock not in ("realtime", "lockstep"):
            raise ValueError(f"clock must be 'realtime' or 'lockstep', not {s.clock!r}")
        self.session = session
        self.s = s
        self.keys = Keys(s.swarm)
        self.robot = s.robot
        self.rejections = Rejections()
        self.inbox: queue.Queue[tuple[str, str, bytes]] = queue.Queue()
        self.slots: dict[str, int] = {}
        names = list(s.neighbors or [])
        if self.robot in names:
            raise ValueError(f"robot {self.robot} cannot be its own neighbour")
        distance = None
        if s.agent.law == "formation":
            if not s.formation_distance:
                raise ValueError("the formation law needs formation distances per neighbour")
            distance = np.array([[s.formation_distance.get(n, 0.0) for n in names]]) if names else np.zeros((1, 0))
        self.slots = {n: k for k, n in enumerate(names)}
        self.fixed_neighbors = s.neighbors is not None
        self.core = AgentCore(s.agent, np.ones((1, max(len(names), 0)), bool) if names else np.zeros((1, 0), bool), distance)
        self.stats = s.stats
        for k in ("periods", "steps", "readings", "missed_periods", "stale_odom_stops", "inbox_overflow", "superseded", "not_neighbor", "late_ticks", "seq_gaps", "skipped_ticks", "readings_without_odom", "too_many_neighbors"):
            self.stats.setdefault(k, 0)
        self.seq = {"cmd_vel": 0, "belief": 0}
        self._last_seq: dict[str, int] = {}
        self._last_u = 0.0
        self._last_w = 0.0

    # ------------------------------------------------------------------ plumbing

    def _enqueue(self, kind: str):
        def callback(sample: zenoh.Sample) -> None:
            if self.inbox.qsize() >= INBOX_LIMIT:
                self.stats["inbox_overflow"] += 1  # counted, reported in the status line
                return
            self.inbox.put_nowait((kind, str(sample.key_expr), sample.payload.to_bytes()))

        return callback

    def _decode(self, kind: str, key: str, payload: bytes):
        msg = CODECS[kind].decode(payload, key, self.rejections, robot=self.robot if kind != "clock" else None)
        if msg is not None:
            last = self._last_seq.get(kind)
            if last is not None and msg.seq > last + 1:
                self.stats["seq_gaps"] += msg.seq - last - 1  # lost or overwritten messages: counted
            self._last_seq[kind] = msg.seq
        return msg

    def _drain(self, sub, kind: str):
        """Decoded messages waiting in a ring channel, oldest first."""
        while True:
            sample = sub.try_recv()
            if sample is None:
                return
            msg = self._decode(kind, str(sample.key_expr), sample.payload.to_bytes())
            if msg is not None:
                yield msg

    def _slot(self, neighbor: str) -> int | None:
        k = self.slots.get(neighbor)
        if k is not None:
            return k
        if self.fixed_neighbors or neighbor == self.robot:
            self.stats["not_neighbor"] += 1
            self.rejections.add(self.keys.obs(self.robot), "not-a-neighbour", f"reading of {neighbor!r}")
            return None
        k = self.core.n_slots
        if k >= MAX_NEIGHBORS:
            self.stats["too_many_neighbors"] += 1
            self.rejections.add(self.keys.obs(self.robot), "too-many-neighbours", f"reading of {neighbor!r}: {k} neighbours already")
            return None
        self.core.add_slots(1, (self.s.formation_distance or {}).get(neighbor, 0.0))
        self.slots[neighbor] = k
        log.info("%s: new neighbour %s in slot %d", self.robot, neighbor, k)
        return k

    def _observations(self, readings: list[Reading]) -> Observations:
        latest: dict[int, Reading] = {}
        for r in readings:
            k = self._slot(r.neighbor)
            if k is None:
                continue
            if k in latest:
                self.stats["superseded"] += 1  # two readings of one neighbour in one step: the newer wins
                if r.t < latest[k].t:
                    continue
            latest[k] = r
        self.stats["readings"] += len(latest)
        slots = np.fromiter(latest.keys(), np.intp, len(latest))
        z = np.array([[r.range, r.bearing] for r in latest.values()]).reshape(-1, 2)
        return Observations(np.zeros(len(slots), np.intp), slots, z)

    # ------------------------------------------------------------------ one step

    def step(self, t: float, odom: Odometry, readings: list[Reading], tick: int | None) -> Twist:
        obs = self._observations(readings)
        pose = np.array([[odom.x, odom.y, odom.theta]])
        want_belief = self.s.belief_every > 0 and self.stats["steps"] % self.s.belief_every == 0
        out = self.core.step(t, pose, obs, self.s.generator, want_belief=want_belief and self.core.n_slots > 0)
        self.stats["steps"] += 1
        u, w = float(out.u[0]), float(out.omega[0])
        twist = Twist(robot=self.robot, t=t, seq=self.seq["cmd_vel"], u=u, omega=w, tick=tick)
        self.seq["cmd_vel"] += 1
        self.cmd_pub.put(CODECS["cmd_vel"].encode(twist))
        if out.belief is not None:
            self._publish_belief(t, out.belief)
        self._last_u, self._last_w = u, w
        return twist

    def _publish_belief(self, t: float, b) -> None:
        names = {k: n for n, k in self.slots.items()}
        nbs = [
            NeighborBelief(
                neighbor=names[k],
                x=float(b.mean[0, k, 0]),
                y=float(b.mean[0, k, 1]),
                cov_xx=float(b.cov[0, k, 0, 0]),
                cov_xy=float(b.cov[0, k, 0, 1]),
                cov_yy=float(b.cov[0, k, 1, 1]),
                ess=float(b.ess[0, k]),
            )
            for k in range(self.core.n_slots)
            if b.valid[0, k] and k in names
        ]
        msg = Belief(robot=self.robot, t=t, seq=self.seq["belief"], neighbors=nbs, controller=self.s.agent.controller)
        self.seq["belief"] += 1
        self.belief_pub.put(CODECS["belief"].encode(msg))

    def publish_zero(self, t: float = 0.0, tick: int | None = None) -> None:
        twist = Twist(robot=self.robot, t=t, seq=self.seq["cmd_vel"], u=0.0, omega=0.0, tick=tick)
        self.seq["cmd_vel"] += 1
        self.cmd_pub.put(CODECS["cmd_vel"].encode(twist))

    # ------------------------------------------------------------------ loops

    def run(self, stop: threading.Event) -> int:
        k = self.keys
        r = self.robot
        self.cmd_pub = self.session.declare_publisher(k.cmd_vel(r), congestion_control=zenoh.CongestionControl.BLOCK)
        self.belief_pub = self.session.declare_publisher(k.belief(r))
        self.obs_sub = self.session.declare_subscriber(k.obs(r), zenoh.handlers.RingChannel(CHANNEL_CAPACITY))
        self.odom_sub = self.session.declare_subscriber(k.odom(r), zenoh.handlers.RingChannel(CHANNEL_CAPACITY))
        subs = [self.obs_sub, self.odom_sub]
        if self.s.clock == "lockstep":
            subs.append(self.session.declare_subscriber(k.clock(), self._enqueue("clock")))
        # the token goes last: once it is visible, this agent's subscribers exist
        token = self.session.liveliness().declare_token(k.alive(r, "agent"))
        log.info("%s: agent up (%s, %s clock)", r, self.s.agent.controller, self.s.clock)
        self._next_status = time.monotonic() + self.s.status_every
        try:
            if self.s.clock == "lockstep":
                self._run_lockstep(stop)
            else:
                self._run_realtime(stop)
        finally:
            self.publish_zero(tick=None)
            token.undeclare()
            for s in subs:
                s.undeclare()
            self._status(final=True)
        return 0

    def _status(self, final: bool = False) -> None:
        now = time.monotonic()
        if not final and now < self._next_status:
            return
        self._next_status = now + self.s.status_every
        rej = self.rejections.by_reason()
        log.info(
            "%s: %s periods %d, steps %d, readings %d, rejected %s, missed periods %d, inbox overflow %d, seq gaps %d, "
            "skipped ticks %d, readings without odometry %d",
            self.robot,
            "final" if final else "status",
            self.stats["periods"],
            self.stats["steps"],
            self.stats["readings"],
            rej or 0,
            self.stats["missed_periods"],
            self.stats["inbox_overflow"],
            self.stats["seq_gaps"],
            self.stats["skipped_ticks"],
            self.stats["readings_without_odom"],
        )

    def _run_lockstep(self, stop: threading.Event) -> None:
        odoms: dict[float, Odometry] = {}
        obs: dict[float, RangeBearing] = {}
        ticks: list[Tick] = []
        while not stop.is_set():
            try:
                # a tick waiting for its inputs: poll briefly (they were published before it and are
                # normally already here); otherwise sleep until the next tick
                kind, key, payload = self.inbox.get(timeout=0.0005 if ticks else 0.1)
            except queue.Empty:
                pass
            else:
                tick = self._decode(kind, key, payload)
                if tick is not None:
                    if tick.stop:
                        log.info("%s: stop tick at step %d", self.robot, tick.step)
                        return
                    ticks.append(tick)
            for m in self._drain(self.odom_sub, "odom"):
                odoms[m.t] = m
            for m in self._drain(self.obs_sub, "obs"):
                obs[m.t] = m
            # a tick whose inputs never came (lost, or published before this agent subscribed) must not
            # block the newer ones: once a newer tick is complete, the older ones are skipped, and counted
            complete = [j for j, tk in enumerate(ticks) if tk.t in odoms and tk.t in obs]
            if complete and complete[0] > 0:
                self.stats["skipped_ticks"] += complete[0]
                del ticks[: complete[0]]
            # serve every tick whose inputs are complete, in order
            while ticks and ticks[0].t in odoms and ticks[0].t in obs:
                tick = ticks.pop(0)
                self.stats["periods"] += 1
                self.step(tick.t, odoms.pop(tick.t), obs.pop(tick.t).readings, tick.step)
                # inputs of ticks that will never be served (a tick lost): forget them
                for d in (odoms, obs):
                    for t in [t for t in d if t < tick.t]:
                        del d[t]
            if len(ticks) > 1:
                self.stats["late_ticks"] += 1
            self._status()

    def _run_realtime(self, stop: threading.Event) -> None:
        period = self.s.period
        t0 = time.monotonic()
        deadline = t0 + period
        odom: Odometry | None = None
        odom_at = -np.inf
        while not stop.is_set():
            timeout = deadline - time.monotonic()
            if timeout > 0 and stop.wait(timeout):
                break
            now = time.monotonic()
            for m in self._drain(self.odom_sub, "odom"):
                odom, odom_at = m, now
            readings = [r for m in self._drain(self.obs_sub, "obs") for r in m.readings]
            late = int((now - deadline) // period)
            if late > 0:
                self.stats["missed_periods"] += late
            deadline += (late + 1) * period
            self.stats["periods"] += 1 + max(late, 0)
            t = now - t0
            if odom is None or now - odom_at > self.s.odom_timeout:
                if odom is not None:
                    self.stats["stale_odom_stops"] += 1
                # without odometry a reading cannot be placed in the odometry frame: counted, not used
                self.stats["readings_without_odom"] += len(readings)
                self.publish_zero(t)
                self._status()
                continue
            self.step(t, odom, readings, None)
            self._status()
