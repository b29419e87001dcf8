"""The agent process: one robot's Bayes filter and control law behind its own Zenoh keys.

Subscribes to ``obs``, ``odom`` (its own robot) and, in lockstep, the swarm ``clock``; publishes
``cmd_vel`` and ``belief``; declares the liveliness token ``swarm/<swarm>/<robot>/alive/agent``.

Hand-off (measured, ``bench/bus.py`` lockstep rate beside the alternative in the same run):
readings and odometry land in Zenoh ring channels, stored without Python, that this process's
own loop drains once per step; a ring never blocks the session, and what it overwrites shows up
as a gap in the publisher's sequence numbers, which is counted. The clock comes through a
callback that only puts the raw sample on a queue, so the loop sleeps until the tick (one
wake-up per tick: the tick's odometry and readings were published before it and are normally
already in their rings). Only while a tick waits for inputs that have not arrived does the loop
look at the rings again every ``INPUT_POLL`` seconds. Waking the loop from Python callbacks on
readings and odometry too (no polling at all) measured 13 % fewer lockstep steps per second with
4 agents: each such callback takes the interpreter lock from Zenoh's thread while the filter runs.
Decoding, filtering and publishing happen in the loop. Two clocks:

- ``realtime``: a control step every ``period`` seconds of wall time on the latest odometry and
  the readings received since the last step; stale readings stop the robot (stop-and-go, per the
  controller); no odometry for ``odom_timeout`` seconds also stops it. Late periods are counted.
- ``lockstep``: exactly one twist per tick, stamped with the tick, computed once the tick's
  odometry and readings have arrived (:class:`agents.inbox.LockstepInbox`).

Uniqueness: an agent refuses to start (:class:`agents.presence.AlreadyRunning`) while another
agent's token for its robot is alive. Supervision in lockstep: until the simulator's token has
been seen the agent says once what it waits for; once seen, if it has been gone for
``orphan_timeout`` seconds the agent exits with status 1. A tick that repeats the last one answered
(a simulator re-sending it after an outage) is answered again with the same twist; a tick before
it means the simulator started a new run, and the agent exits with status 1.

SIGINT/SIGTERM: publish a zero twist, close the session, exit 0.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from contextlib import ExitStack
from typing import Any

import numpy as np
import zenoh

from agents.core.agent_step import AgentCore, AgentOutput
from agents.core.belief import BeliefSummary
from agents.inbox import LockstepInbox
from agents.neighbors import Neighbors
from agents.presence import claim
from agents.settings import AgentSettings
from schemas.codec import CODECS, Rejections
from schemas.keys import Keys
from schemas.messages import Belief, NeighborBelief, Odometry, Reading, Twist

log = logging.getLogger("swarm.agent")
CHANNEL_CAPACITY = 4096  # samples of one kind waiting in a ring; past it the oldest goes (a counted seq gap)
CLOCK_LIMIT = 100_000  # ticks waiting for the loop; past it they are counted (clock_overflow) and dropped
IDLE_WAIT = 0.1  # [s] the longest the loop sleeps without a tick, so a stop is seen promptly
MAX_SEQ_JUMP = 100_000  # a sequence number this far ahead is a restarted or foreign publisher, not lost messages
WAITING_NOTE = 2.0  # [s] without a simulator before the agent says what it waits for
INPUT_POLL = 0.0005  # [s] how often the rings are looked at again while a tick waits for its inputs


class AgentNode:
    """Runs one agent on an open session until ``stop`` is set (or a stop tick arrives in lockstep).

    core, row: the robot's row of a core shared with the other robots of an agent host
    (:class:`agents.host.AgentHost`, which then runs the loop and calls this robot's pieces: :meth:`declare`,
    :meth:`declare_token`, its rings, inbox and neighbour slots, :meth:`wants_belief`, :meth:`answer`, its
    status and supervision); default: a core of its own, and :meth:`run`.
    """

    def __init__(self, session: zenoh.Session, s: AgentSettings, core: AgentCore | None = None, row: int = 0) -> None:
        self.session = session
        self.s = s
        self.keys = Keys(s.swarm)
        self.robot = s.robot
        self.row = row
        self.rejections = Rejections()
        self.stats = s.stats
        for k in ("periods", "steps", "missed_periods", "stale_odom_stops", "seq_gaps", "seq_jumps", "readings_without_odom", "clock_overflow", "answers_repeated", "stale_stops", "stale_restarts", "stopped_steps"):
            self.stats.setdefault(k, 0)
        obs_key = self.keys.obs(self.robot)
        self.neighbors = Neighbors(
            self.robot, s.agent, s.neighbors, s.formation_distance, self.stats, lambda reason, detail: self.rejections.add(obs_key, reason, detail),
            core=core, row=row,
        )  # fmt: skip
        self.inbox = LockstepInbox(self.stats)
        self.seq = {"cmd_vel": 0, "belief": 0}
        self._last_seq: dict[str, int] = {}
        self._last_twist: Twist | None = None
        self._simulator_seen = False
        self._simulator_gone_at: float | None = None
        self._said_waiting = False
        self.orphaned = False
        self._moving: bool | None = None  # stop-and-go: None until a neighbour estimate first drives the robot

    @property
    def core(self):
        return self.neighbors.core

    # ------------------------------------------------------------------ plumbing

    def _decode(self, kind: str, key: str, payload: bytes) -> Any:
        msg = CODECS[kind].decode(payload, key, self.rejections, robot=self.robot if kind != "clock" else None)
        if msg is not None:
            self.count_seq(kind, msg.seq)
        return msg

    def count_seq(self, kind: str, seq: int) -> None:
        """Sequence accounting of one message of ``kind`` (a host decodes each tick once and tells every robot)."""
        last = self._last_seq.get(kind)
        if last is not None and seq > last + MAX_SEQ_JUMP:
            self.stats["seq_jumps"] += 1  # not lost messages: a restarted publisher, or a forged number
        elif last is not None and seq > last + 1:
            self.stats["seq_gaps"] += seq - last - 1  # lost or overwritten messages: counted
        self._last_seq[kind] = seq

    def _on_tick(self, sample: zenoh.Sample) -> None:
        # a Zenoh callback: never blocks, only hands the raw sample over
        if self.clock_queue.qsize() >= CLOCK_LIMIT:
            self.stats["clock_overflow"] += 1
            return
        self.clock_queue.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))

    def _drain(self, kind: str) -> list[Any]:
        """Decoded messages of one kind waiting in its ring channel, oldest first."""
        sub = self.rings[kind]
        out = []
        while (sample := sub.try_recv()) is not None:
            msg = self._decode(kind, str(sample.key_expr), sample.payload.to_bytes())
            if msg is not None:
                out.append(msg)
        return out

    # ------------------------------------------------------------------ one step

    def step(self, t: float, odom: Odometry, readings: list[Reading], tick: int | None) -> Twist:
        obs = self.neighbors.observations(readings)
        pose = np.array([[odom.x, odom.y, odom.theta]])
        want_belief = self.wants_belief()
        out = self.core.step(t, pose, obs, self.s.generator)
        twist = self.answer(t, out, tick)
        if want_belief:  # after the twist is out: the summary is not on the tick's critical path
            self.publish_belief(t, self.core.belief(t, pose))
        return twist

    def wants_belief(self) -> bool:
        """Does this step publish the belief (every ``belief_every`` steps, once the robot has a neighbour slot)?
        Asked after the step's readings are folded into slots (a neighbour first seen counts)."""
        return self.s.belief_every > 0 and self.stats["steps"] % self.s.belief_every == 0 and len(self.neighbors.slots) > 0

    def answer(self, t: float, out: AgentOutput, tick: int | None) -> Twist:
        """This robot's part of a core step's output (its row): counters and its twist (its belief, when
        :meth:`wants_belief` said so, follows with :meth:`publish_belief` once every twist of the step is out)."""
        r = self.row
        self.stats["steps"] += 1
        self._count_stop_and_go(int(out.active[r]) > 0)
        return self._publish_twist(t, float(out.u[r]), float(out.omega[r]), tick)

    def _count_stop_and_go(self, active: bool) -> None:
        """Stop-and-go as it happens: a robot that had estimates and now has none fresh enough stands
        still (``stale_stops`` once per stop, ``stopped_steps`` per step) until a reading restarts it."""
        if active:
            if self._moving is False:
                self.stats["stale_restarts"] += 1
            self._moving = True
        elif self._moving is not None:  # before the first estimate the robot has not stopped: it never started
            if self._moving:
                self.stats["stale_stops"] += 1
            self._moving = False
            self.stats["stopped_steps"] += 1

    def _publish_twist(self, t: float, u: float, omega: float, tick: int | None) -> Twist:
        twist = Twist(robot=self.robot, t=t, seq=self.seq["cmd_vel"], u=u, omega=omega, tick=tick)
        self.seq["cmd_vel"] += 1
        self.cmd_pub.put(CODECS["cmd_vel"].encode(twist))
        self._last_twist = twist
        return twist

    def publish_belief(self, t: float, b: BeliefSummary) -> None:
        """This robot's row of ``b`` on its ``belief`` key (the valid slots, by neighbour name)."""
        r = self.row
        nbs = [
            NeighborBelief(
                neighbor=name,
                x=float(b.mean[r, k, 0]),
                y=float(b.mean[r, k, 1]),
                cov_xx=float(b.cov[r, k, 0, 0]),
                cov_xy=float(b.cov[r, k, 0, 1]),
                cov_yy=float(b.cov[r, k, 1, 1]),
                ess=float(b.ess[r, k]),
            )
            for k, name in sorted(self.neighbors.names().items())
            if b.valid[r, k]
        ]
        msg = Belief(robot=self.robot, t=t, seq=self.seq["belief"], neighbors=nbs, controller=self.s.agent.controller)
        self.seq["belief"] += 1
        self.belief_pub.put(CODECS["belief"].encode(msg))

    def publish_zero(self, t: float = 0.0, tick: int | None = None) -> None:
        self._publish_twist(t, 0.0, 0.0, tick)

    # ------------------------------------------------------------------ loops

    def _on_simulator(self, sample: zenoh.Sample) -> None:
        # a Zenoh callback: two assignments, never blocks
        if sample.kind == zenoh.SampleKind.PUT:
            self._simulator_seen, self._simulator_gone_at = True, None
        else:
            self._simulator_gone_at = time.monotonic()

    def run(self, stop: threading.Event) -> int:
        """Until ``stop`` (or a stop tick); 0, or 1 when a lockstep agent's simulator is gone for good.
        Raises AlreadyRunning, before declaring anything, when this robot already has an agent."""
        k = self.keys
        r = self.robot
        lockstep = self.s.clock == "lockstep"
        claim(self.session, k.alive(r, "agent"), f"an agent for robot {r} on swarm {self.s.swarm}")
        self.clock_queue: queue.Queue[tuple[str, bytes]] = queue.Queue()
        with ExitStack() as stack:
            # entered in order, left in reverse: the token goes first, the publishers last
            self.declare(stack)
            if lockstep:
                stack.enter_context(self.session.declare_subscriber(k.clock(), self._on_tick))
                stack.enter_context(self.session.liveliness().declare_subscriber(k.alive("world", "simulator"), self._on_simulator, history=True))
            # the token goes last: once it is visible, this agent's subscribers exist
            self.declare_token(stack)
            if lockstep:
                self._run_lockstep(stop)
            else:
                self._run_realtime(stop)
        return 1 if self.orphaned else 0

    def declare(self, stack: ExitStack) -> None:
        """This robot's publishers, its ring subscribers, and (on the way out) its zero twist and final status."""
        k, r = self.keys, self.robot
        self.cmd_pub = stack.enter_context(self.session.declare_publisher(k.cmd_vel(r), congestion_control=zenoh.CongestionControl.BLOCK))
        self.belief_pub = stack.enter_context(self.session.declare_publisher(k.belief(r)))
        stack.callback(self._status, final=True)
        stack.callback(self.publish_zero)
        self.rings = {
            kind: stack.enter_context(self.session.declare_subscriber(key, zenoh.handlers.RingChannel(CHANNEL_CAPACITY)))
            for kind, key in (("obs", k.obs(r)), ("odom", k.odom(r)))
        }

    def declare_token(self, stack: ExitStack) -> None:
        """This robot's liveliness token (declared once its subscribers exist), and the "agent up" line."""
        stack.enter_context(self.session.liveliness().declare_token(self.keys.alive(self.robot, "agent")))
        log.info("%s: agent up (%s, %s clock)", self.robot, self.s.agent.controller, self.s.clock)
        self._next_status = time.monotonic() + self.s.status_every

    def _status(self, final: bool = False) -> None:
        now = time.monotonic()
        if not final and now < self._next_status:
            return
        self._next_status = now + self.s.status_every
        st = self.stats
        log.info(
            "%s: %s periods %d, steps %d, readings %d, rejected %s, missed periods %d, seq gaps %d, "
            "skipped ticks %d, dropped inputs %d, readings without odometry %d, stale stops %d, restarts %d, stopped steps %d, "
            "stale odometry stops %d",
            self.robot,
            "final" if final else "status",
            st["periods"],
            st["steps"],
            st["readings"],
            self.rejections.by_reason() or 0,
            st["missed_periods"],
            st["seq_gaps"],
            st["skipped_ticks"],
            st["dropped_inputs"],
            st["readings_without_odom"],
            st["stale_stops"],
            st["stale_restarts"],
            st["stopped_steps"],
            st["stale_odom_stops"],
        )

    def _supervise(self, started: float) -> bool:
        """Lockstep: say once what the agent waits for; False once the simulator has been gone too long."""
        now = time.monotonic()
        if not self._simulator_seen:
            if not self._said_waiting and now - started > WAITING_NOTE:
                self._said_waiting = True
                log.info("%s: waiting for a simulator on swarm %s (its token %s and ticks on %s)", self.robot, self.s.swarm,
                         self.keys.alive("world", "simulator"), self.keys.clock())  # fmt: skip
            return True
        gone = self._simulator_gone_at
        if gone is not None and now - gone > self.s.orphan_timeout:
            log.error("%s: the simulator's token has been gone for %.0f s (--orphan-timeout): exiting", self.robot, now - gone)
            self.orphaned = True
            return False
        return True

    def _run_lockstep(self, stop: threading.Event) -> None:
        inbox = self.inbox
        started = time.monotonic()
        while not stop.is_set() and self._supervise(started):
            try:
                # sleep until the next tick; while one waits for its inputs, look at the rings again soon
                item: tuple[str, bytes] | None = self.clock_queue.get(timeout=INPUT_POLL if inbox.waiting else IDLE_WAIT)
            except queue.Empty:
                item = None
            while item is not None:
                tick = self._decode("clock", *item)
                if tick is not None:
                    if tick.stop:
                        log.info("%s: stop tick at step %d", self.robot, tick.step)
                        return
                    if inbox.is_restart(tick):
                        # this agent's beliefs and random stream belong to the old run: a new run needs new agents
                        log.error("%s: the simulator started again (tick %d after %d): exiting", self.robot, tick.step, inbox.last_served.step)
                        self.orphaned = True
                        return
                    if inbox.add_tick(tick) and self._last_twist is not None:
                        # the simulator re-sent the tick (after an outage): the same answer again
                        self.stats["answers_repeated"] += 1
                        last = self._last_twist
                        self._publish_twist(last.t, last.u, last.omega, last.tick)
                try:
                    item = self.clock_queue.get_nowait()
                except queue.Empty:
                    item = None
            for m in self._drain("odom"):
                inbox.add_odom(m)
            for m in self._drain("obs"):
                inbox.add_obs(m)
            for ready in inbox.ready():
                self.stats["periods"] += 1
                self.step(ready.tick.t, ready.odom, ready.obs.readings, ready.tick.step)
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
            for m in self._drain("odom"):
                odom, odom_at = m, now
            readings = [r for m in self._drain("obs") for r in m.readings]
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
