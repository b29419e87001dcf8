"""The agent host: several robots' agents in one process, as ROS 2 component containers co-locate nodes.

Each hosted robot keeps everything its own agent process has (:class:`agents.node.AgentNode`, one per
robot): its keys (``obs``, ``odom`` in; ``cmd_vel``, ``belief`` out), its liveliness token
``swarm/<swarm>/<robot>/alive/agent``, its random stream, its neighbour slots, its lockstep inbox,
its counters and status lines, its stop-and-go state, its zero twist on the way out. What the robots
share is the process: one Zenoh session, one clock subscription, one watch on the simulator's token,
one loop, and one numerical core (:class:`agents.core.agent_step.AgentCore`) in which robot ``i`` is
row ``i``: their filter and control steps run as one batched call. Each row draws from its robot's
own generator (the core's one-generator-per-row mode) and rows are padded to the widest robot's
neighbour slots (padding slots are never valid), so every robot's twists are bit for bit those of
its own process: the simulator cannot tell the difference, and a lockstep run with any grouping
reproduces the in-process run exactly (tests/test_bus.py). A robot that meets a new neighbour (no
fixed graph) grows its own row (:meth:`AgentCore.grow_row`); the batch widens when it must.

Lockstep: every tick goes to every robot's inbox; each robot's tick is ready once its own odometry
and readings for it have arrived (exactly the single agent's rule). The batched step for a tick runs
as soon as every hosted robot that still waits for that tick has its inputs, or ``GATHER`` seconds
after the first one had them: then the ready robots step (the core steps those rows only) and a
robot whose inputs come later answers alone when they come, or skips the tick as a single agent
would (once a newer tick is complete). Why ``GATHER`` costs nothing: the simulator waits for every
live robot's twist before its next tick, so while one hosted robot's inputs are late the tick
cannot end sooner than that robot answers; the others' answers are held at most ``GATHER``
(50 ms, against the simulator's 2 s ``--tick-timeout``) and are never late when the late robot's
inputs are lost for good (the simulator then waits its whole tick timeout). Normally a tick's
inputs are published before the tick and are all in their rings when the tick arrives: one wake-up,
one batched step, one twist per robot.

Real time: every ``period`` one batched step of the robots with fresh odometry; a robot without it
publishes a zero twist (counted, as its own process would).

Uniqueness: the host refuses to start (:class:`agents.presence.AlreadyRunning`, naming each robot
taken) while any hosted robot already has an agent. Supervision: once the simulator's token has
been gone for ``orphan_timeout`` every robot says so and the process exits 1; a tick before the
last one a robot answered (a new simulator run) ends the process with status 1 too.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from contextlib import ExitStack

import numpy as np
import zenoh

from agents.core.agent_step import AgentCore
from agents.core.belief import Observations
from agents.inbox import ReadyTick
from agents.node import IDLE_WAIT, INPUT_POLL, AgentNode
from agents.presence import claim_all
from agents.settings import AgentSettings
from schemas.codec import CODECS, Rejections
from schemas.keys import Keys
from schemas.messages import Odometry, Reading, Tick

log = logging.getLogger("swarm.agent")
GATHER = 0.05  # [s] the longest the ready robots of a tick wait for a hosted robot whose inputs are late
CLOCK_LIMIT = 100_000


class _AllRejections(Rejections):
    """A bad clock payload, told to every hosted robot's tally (logged once, by the first)."""

    def __init__(self, nodes: list[AgentNode]) -> None:
        super().__init__()
        self.nodes = nodes

    def add(self, key: str, reason: str, detail: str) -> None:
        self.nodes[0].rejections.add(key, reason, detail)
        for node in self.nodes[1:]:
            with node.rejections._lock:
                node.rejections.counts[(key, reason)] += 1


def shared_core(settings: list[AgentSettings]) -> AgentCore:
    """One core for the robots of ``settings``: row ``i`` robot ``i``, its neighbour slots first, padded to the widest."""
    cfg = settings[0].agent
    widths = [len(s.neighbors or []) for s in settings]
    k = max(widths)
    valid = np.arange(k)[None, :] < np.array(widths)[:, None]
    distance = None
    if cfg.law == "formation":
        distance = np.zeros((len(settings), k))
        for i, s in enumerate(settings):
            for j, n in enumerate(s.neighbors or []):
                distance[i, j] = (s.formation_distance or {}).get(n, 0.0)
    return AgentCore(cfg, valid, distance, widths=widths)


class AgentHost:
    """Runs the agents of several robots on one open session until ``stop`` (or a stop tick in lockstep)."""

    def __init__(self, session: zenoh.Session, settings: list[AgentSettings]) -> None:
        if not settings:
            raise ValueError("an agent host needs at least one robot")
        robots = [s.robot for s in settings]
        dup = sorted({r for r in robots if robots.count(r) > 1})
        if dup:
            raise ValueError(f"robot {dup[0]} is hosted twice")
        first = settings[0]
        for s in settings[1:]:
            for name in ("swarm", "clock", "period", "orphan_timeout"):
                if getattr(s, name) != getattr(first, name):
                    raise ValueError(f"hosted robots share one {name}: {first.robot} has {getattr(first, name)!r}, {s.robot} {getattr(s, name)!r}")
            if s.agent != first.agent:
                raise ValueError(f"hosted robots share one core: {first.robot} and {s.robot} have different agent settings")
        self.session = session
        self.s = first
        self.keys = Keys(first.swarm)
        self.core = shared_core(settings)
        self.nodes = [AgentNode(session, s, core=self.core, row=i) for i, s in enumerate(settings)]
        self.rngs = [s.generator for s in settings]
        self.odom = np.zeros((len(settings), 3))  # each row's latest odometry pose (a row that does not step keeps its own)
        self.clock_rejections = _AllRejections(self.nodes)
        self.orphaned = False
        self.clock_queue: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self.stats = {"batched_steps": 0, "partial_steps": 0}  # host-wide: core calls, and those for some robots only

    @property
    def robots(self) -> list[str]:
        return [n.robot for n in self.nodes]

    # ------------------------------------------------------------------ callbacks (never block)

    def _on_tick(self, sample: zenoh.Sample) -> None:
        if self.clock_queue.qsize() >= CLOCK_LIMIT:
            for node in self.nodes:
                node.stats["clock_overflow"] += 1
            return
        self.clock_queue.put_nowait((str(sample.key_expr), sample.payload.to_bytes()))

    def _on_simulator(self, sample: zenoh.Sample) -> None:
        for node in self.nodes:
            node._on_simulator(sample)

    # ------------------------------------------------------------------ run

    def run(self, stop: threading.Event) -> int:
        """Until ``stop`` (or a stop tick); 0, or 1 when a lockstep host's simulator is gone for good.
        Raises AlreadyRunning, before declaring anything, when any hosted robot already has an agent."""
        k = self.keys
        lockstep = self.s.clock == "lockstep"
        claim_all(self.session, {k.alive(r, "agent"): f"an agent for robot {r} on swarm {self.s.swarm}" for r in self.robots})
        with ExitStack() as stack:
            for node in self.nodes:
                node.declare(stack)
            if lockstep:
                stack.enter_context(self.session.declare_subscriber(k.clock(), self._on_tick))
                stack.enter_context(self.session.liveliness().declare_subscriber(k.alive("world", "simulator"), self._on_simulator, history=True))
            for node in self.nodes:  # the tokens last: once one is visible, every subscriber of the process exists
                node.declare_token(stack)
            log.info("agent host up: %d robots (%s) in one process", len(self.nodes), ", ".join(self.robots))
            if lockstep:
                self._run_lockstep(stop)
            else:
                self._run_realtime(stop)
            log.info("agent host: %d batched steps, %d of them for some robots only", self.stats["batched_steps"], self.stats["partial_steps"])
        return 1 if self.orphaned else 0

    def _status(self) -> None:
        for node in self.nodes:
            node._status()

    def _supervise(self, started: float) -> bool:
        ok = [node._supervise(started) for node in self.nodes]  # each robot says it (its own status line)
        if not all(ok):
            self.orphaned = True
            return False
        return True

    # ------------------------------------------------------------------ one batched step

    def _step(self, t: float, rows: list[int], inputs: list[tuple[Odometry, list[Reading]]], tick: int | None) -> None:
        """One core call for the robots in ``rows`` (each with its odometry and readings) at time ``t``."""
        parts = []
        want = []
        for i, (odom, readings) in zip(rows, inputs):
            node = self.nodes[i]
            parts.append(node.neighbors.observations(readings))  # may grow the robot's row: before the step
            self.odom[i] = (odom.x, odom.y, odom.theta)
        for i in rows:
            want.append(self.nodes[i].wants_belief())
        if len(parts) == 1:
            obs = parts[0]
        else:
            obs = Observations(np.concatenate([p.agent for p in parts]), np.concatenate([p.slot for p in parts]),
                               np.concatenate([p.z for p in parts]).reshape(-1, 2))  # fmt: skip
        mask = None
        if len(rows) < len(self.nodes):
            mask = np.zeros(len(self.nodes), bool)
            mask[rows] = True
            self.stats["partial_steps"] += 1
        out = self.core.step(t, self.odom, obs, self.rngs, rows=mask)
        self.stats["batched_steps"] += 1
        for i in rows:
            self.nodes[i].answer(t, out, tick)
        if any(want):  # after every twist is out: the simulator waits for the twists, nobody waits for beliefs
            belief = self.core.belief(t, self.odom)
            for i, w in zip(rows, want):
                if w:
                    self.nodes[i].publish_belief(t, belief)

    # ------------------------------------------------------------------ lockstep

    def _decode_tick(self, key: str, payload: bytes) -> Tick | None:
        tick = CODECS["clock"].decode(payload, key, self.clock_rejections, robot=None)
        if tick is not None:
            for node in self.nodes:
                node.count_seq("clock", tick.seq)
        return tick

    def _take_tick(self, tick: Tick) -> bool:
        """Hand a tick to every robot's inbox; False when the run is over (a stop tick, or a new run)."""
        if tick.stop:
            for node in self.nodes:
                log.info("%s: stop tick at step %d", node.robot, tick.step)
            return False
        restarted = [node for node in self.nodes if node.inbox.is_restart(tick)]
        if restarted:
            # these robots' beliefs and random streams belong to the old run: a new run needs new agents
            for node in restarted:
                log.error("%s: the simulator started again (tick %d after %d): exiting", node.robot, tick.step, node.inbox.last_served.step)  # type: ignore[union-attr]
            self.orphaned = True
            return False
        for node in self.nodes:
            last = node._last_twist
            if node.inbox.add_tick(tick) and last is not None and last.tick == tick.step:
                # the simulator re-sent the tick (after an outage): the same answer again
                node.stats["answers_repeated"] += 1
                node._publish_twist(last.t, last.u, last.omega, last.tick)
        return True

    def _run_lockstep(self, stop: threading.Event) -> None:
        started = time.monotonic()
        pending: list[deque[ReadyTick]] = [deque() for _ in self.nodes]  # ready ticks not yet stepped, per robot
        first_ready: dict[int, float] = {}  # tick -> when its first hosted robot had its inputs
        while not stop.is_set() and self._supervise(started):
            waiting = any(p for p in pending) or any(node.inbox.waiting for node in self.nodes)
            try:
                item: tuple[str, bytes] | None = self.clock_queue.get(timeout=INPUT_POLL if waiting else IDLE_WAIT)
            except queue.Empty:
                item = None
            while item is not None:
                tick = self._decode_tick(*item)
                if tick is not None and not self._take_tick(tick):
                    return
                try:
                    item = self.clock_queue.get_nowait()
                except queue.Empty:
                    item = None
            for node, p in zip(self.nodes, pending):
                for m in node._drain("odom"):
                    node.inbox.add_odom(m)
                for m in node._drain("obs"):
                    node.inbox.add_obs(m)
                p.extend(node.inbox.ready())
            self._step_ready(pending, first_ready)
            self._status()

    def _step_ready(self, pending: list[deque[ReadyTick]], first_ready: dict[int, float]) -> None:
        """Step every tick some robots are ready for, oldest first, once no hosted robot still waiting
        for it is worth waiting for (see the module docstring)."""
        now = time.monotonic()
        while True:
            heads = [p[0].tick.step for p in pending if p]
            if not heads:
                return
            step = min(heads)
            rows = [i for i, p in enumerate(pending) if p and p[0].tick.step == step]
            late = [i for i, node in enumerate(self.nodes) if i not in rows and any(tk.step == step for tk in node.inbox.ticks)]
            if late:
                since = first_ready.setdefault(step, now)
                if now - since < GATHER:
                    return
                log.debug("tick %d: %s without inputs after %.0f ms: the others step", step, ", ".join(self.nodes[i].robot for i in late), 1e3 * (now - since))
            first_ready.pop(step, None)
            ready = [pending[i].popleft() for i in rows]
            for i in rows:
                self.nodes[i].stats["periods"] += 1
            self._step(ready[0].tick.t, rows, [(r.odom, r.obs.readings) for r in ready], step)

    # ------------------------------------------------------------------ real time

    def _run_realtime(self, stop: threading.Event) -> None:
        period = self.s.period
        t0 = time.monotonic()
        deadline = t0 + period
        n = len(self.nodes)
        odom: list[Odometry | None] = [None] * n
        odom_at = [-np.inf] * n
        while not stop.is_set():
            timeout = deadline - time.monotonic()
            if timeout > 0 and stop.wait(timeout):
                break
            now = time.monotonic()
            late = int((now - deadline) // period)
            deadline += (late + 1) * period
            t = now - t0
            rows: list[int] = []
            inputs: list[tuple[Odometry, list[Reading]]] = []
            for i, node in enumerate(self.nodes):
                for m in node._drain("odom"):
                    odom[i], odom_at[i] = m, now
                readings = [r for m in node._drain("obs") for r in m.readings]
                if late > 0:
                    node.stats["missed_periods"] += late
                node.stats["periods"] += 1 + max(late, 0)
                o = odom[i]
                if o is None or now - odom_at[i] > node.s.odom_timeout:
                    if o is not None:
                        node.stats["stale_odom_stops"] += 1
                    # without odometry a reading cannot be placed in the odometry frame: counted, not used
                    node.stats["readings_without_odom"] += len(readings)
                    node.publish_zero(t)
                    continue
                rows.append(i)
                inputs.append((o, readings))
            if rows:
                self._step(t, rows, inputs, None)
            self._status()
