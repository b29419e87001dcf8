"""The agent process: the loops of N >= 1 robots' agents behind their own Zenoh keys (one on a robot, many on a
simulation machine, as ROS 2 component containers co-locate nodes).

Each robot is an :class:`agents.slot.AgentSlot` (its keys: ``obs``, ``odom`` in; ``cmd_vel``, ``belief`` out;
its liveliness token ``swarm/<swarm>/<robot>/alive/agent``; its random stream, neighbour slots, lockstep
inbox, counters, status lines, stop-and-go state, its zero twist on the way out). What the robots of one
process share is the process: one Zenoh session, one clock subscription, one watch on the simulator's
token, one loop, and one numerical core (:class:`agents.core.agent_step.AgentCore`) in which robot ``i`` is
row ``i``, so their filter and control steps run as one batched call. With one robot the core is the
robot's own and draws from its generator (a batch of one); with several, each row draws from its robot's
own generator (the core's one-generator-per-row mode) and rows are padded to the widest robot's neighbour
slots (padding slots are never valid): every robot's twists are bit for bit those of its own process, so
the simulator cannot tell the difference and a lockstep run with any grouping reproduces the in-process
run exactly (tests/test_bus.py). A robot that meets a new neighbour (no fixed graph) grows its own row.

Hand-off (measured, ``bench/bus.py`` lockstep rate beside the alternative in the same run): readings and
odometry land in Zenoh ring channels, stored without Python, that the loop drains once per step; a ring
never blocks the session, and what it overwrites shows up as a gap in the publisher's sequence numbers,
which is counted. In lockstep the tick's own Zenoh callback steps (no thread hand-off: the tick's odometry and
readings were published before it and are normally already in their rings), under a lock it shares with the
loop; the loop only looks at the rings again every ``INPUT_POLL`` seconds while a tick waits for inputs that
have not arrived, and supervises. Against the tick put on a queue for the loop to wake up to, the same runs
alternated on a 2-core Zen 1: tick -> twist p50 2.19 against 2.36 ms with 4 agent processes and 1.05 against
1.18 ms with 2, 270 against 261 and 518 against 476 steps/s (three rounds each). Waking the loop from Python
callbacks on readings and odometry too (no polling at all) measured 13 % fewer lockstep steps per second with
4 agents.

- **Lockstep**: every tick goes to every robot's inbox; a robot's tick is ready once its own odometry and
  readings for it have arrived (:class:`agents.inbox.LockstepInbox`). The step for a tick runs as soon as
  every robot still waiting for that tick has its inputs, or ``GATHER`` seconds after the first one had
  them: then the ready robots step (the core steps those rows only) and a robot whose inputs come later
  answers alone when they come, or skips the tick (once a newer tick is complete). ``GATHER`` costs
  nothing: the simulator waits for every live robot's twist before its next tick, so while one robot's
  inputs are late the tick cannot end sooner; the others' answers are held at most 50 ms (against the
  simulator's 2 s ``--tick-timeout``). A tick that repeats the last one a robot answered (a simulator
  re-sending it after an outage) is answered again with the same twist; a tick before it means the
  simulator started a new run, and the process exits 1 (its beliefs and random streams belong to the old run).
- **Real time**: a control step every ``period`` seconds of wall time, of the robots with fresh odometry and
  the readings received since the last step; stale readings stop a robot (stop-and-go, per the controller);
  no odometry for ``odom_timeout`` seconds publishes a zero twist (counted). Late periods are counted.

A controller that fails a robot's step (its code raises, or gives a non-finite twist, or a plugin's twist out of
range: :mod:`agents.slot`) is a fault, not a crash: counted, reported at most every 5 s, and a zero twist
answers that step (in lockstep, stamped with the tick, so the simulator does not wait for it); after
``MAX_FAULTS_IN_A_ROW`` faults in a row of one robot the process exits 1.

Uniqueness: the process refuses to start (:class:`agents.presence.AlreadyRunning`, naming each robot taken)
while any of its robots already has an agent. Supervision in lockstep: until the simulator's token has been
seen each robot says once what it waits for; once seen, if it has been gone for ``orphan_timeout`` seconds
every robot says so and the process exits 1. SIGINT/SIGTERM: every robot publishes a zero twist, exit 0.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from contextlib import ExitStack

import numpy as np
import zenoh

from agents.core.agent_step import AgentCore
from agents.core.belief import Observations
from agents.inbox import ReadyTick
from agents.presence import claim_all
from agents.settings import AgentSettings
from agents.slot import AgentSlot
from schemas.codec import Rejections
from schemas.keys import Keys
from schemas.messages import Odometry, Reading, Tick

log = logging.getLogger("swarm.agent")
CHANNEL_CAPACITY = 4096  # samples of one kind waiting in a ring; past it the oldest goes (a counted seq gap)
IDLE_WAIT = 0.1  # [s] the longest the loop sleeps without a tick, so a stop is seen promptly
WAITING_NOTE = 2.0  # [s] without a simulator before the agent says what it waits for
INPUT_POLL = 0.0005  # [s] how often the rings are looked at again while a tick waits for its inputs
GATHER = 0.05  # [s] the longest the ready robots of a tick wait for one of the process's robots whose inputs are late
SHARED = ("swarm", "clock", "period", "orphan_timeout")  # what the robots of one process must agree on
# a robot whose controller fails this many steps in a row (raises, or gives an unusable twist) ends the process with
# status 1: 6.4 s at the paper's 64 ms, long enough for a transient, short enough that a broken plugin is not a swarm
MAX_FAULTS_IN_A_ROW = 100


class _AllRejections(Rejections):
    """A bad clock payload, told to every robot's tally (logged once, by the first)."""

    def __init__(self, slots: list[AgentSlot]) -> None:
        super().__init__()
        self.slots = slots

    def add(self, key: str, reason: str, detail: str) -> None:
        self.slots[0].rejections.add(key, reason, detail)
        for slot in self.slots[1:]:
            with slot.rejections._lock:
                slot.rejections.counts[(key, reason)] += 1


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


class AgentRuntime:
    """Runs the agents of ``settings``' robots (one or more) on an open session until ``stop`` (or a stop tick)."""

    def __init__(self, session: zenoh.Session, settings: list[AgentSettings]) -> None:
        if not settings:
            raise ValueError("an agent process needs at least one robot")
        robots = [s.robot for s in settings]
        dup = sorted({r for r in robots if robots.count(r) > 1})
        if dup:
            raise ValueError(f"robot {dup[0]} is hosted twice")
        first = settings[0]
        for s in settings[1:]:
            for name in SHARED:
                if getattr(s, name) != getattr(first, name):
                    raise ValueError(f"hosted robots share one {name}: {first.robot} has {getattr(first, name)!r}, {s.robot} {getattr(s, name)!r}")
            if s.agent != first.agent:
                raise ValueError(f"hosted robots share one core: {first.robot} and {s.robot} have different agent settings")
        self.session = session
        self.s = first
        self.keys = Keys(first.swarm)
        if len(settings) == 1:
            self.slots = [AgentSlot(first)]
            self.rng: np.random.Generator | list[np.random.Generator] = first.generator  # a batch of one: the core's own draws
        else:
            core = shared_core(settings)
            self.slots = [AgentSlot(s, core=core, row=i) for i, s in enumerate(settings)]
            self.rng = [s.generator for s in settings]
        self.core = self.slots[0].core
        self.odom = np.zeros((len(settings), 3))  # each row's latest odometry pose (a row that does not step keeps its own)
        self.clock_rejections = _AllRejections(self.slots)
        self.orphaned = False
        self.failed = False  # a robot's controller failed MAX_FAULTS_IN_A_ROW steps in a row
        self.stats = {"batched_steps": 0, "partial_steps": 0}  # process-wide: core calls, and those for some robots only
        self._simulator_seen = False
        self._simulator_gone_at: float | None = None
        self._said_waiting = False
        self._next_status = 0.0
        # lockstep: the tick's callback steps (under _lock); the loop only looks again for late inputs
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._lockstep_over = False  # a stop tick or a new run seen, or the loop left: callbacks do nothing more
        self._pending: list[deque[ReadyTick]] = [deque() for _ in self.slots]  # ready ticks not yet stepped, per robot
        self._first_ready: dict[int, float] = {}  # tick -> when its first robot had its inputs
        self._callback_error: BaseException | None = None

    @property
    def robots(self) -> list[str]:
        return [slot.robot for slot in self.slots]

    # ------------------------------------------------------------------ callbacks (the tick's steps; the others never block)

    def _on_tick(self, sample: zenoh.Sample) -> None:
        """The tick's Zenoh callback: the step itself (see the module docstring), serialised with the loop."""
        item = (str(sample.key_expr), sample.payload.to_bytes())
        with self._lock:
            if self._lockstep_over:
                return
            try:
                self._lockstep_pass(item)
            except BaseException as exc:  # raised again by the loop: a callback's exception would only be printed
                self._callback_error, self._lockstep_over = exc, True
                self._wake.set()

    def _on_simulator(self, sample: zenoh.Sample) -> None:
        # two assignments
        if sample.kind == zenoh.SampleKind.PUT:
            self._simulator_seen, self._simulator_gone_at = True, None
        else:
            self._simulator_gone_at = time.monotonic()

    # ------------------------------------------------------------------ run

    def run(self, stop: threading.Event) -> int:
        """Until ``stop`` (or a stop tick); 0, or 1 when a lockstep process's simulator is gone for good or began a new run.
        Raises AlreadyRunning, before declaring anything, when any of its robots already has an agent."""
        k = self.keys
        lockstep = self.s.clock == "lockstep"
        claim_all(self.session, {k.alive(r, "agent"): f"an agent for robot {r} on swarm {self.s.swarm}" for r in self.robots})
        with ExitStack() as stack:
            # entered in order, left in reverse: the tokens go first, the publishers (and the zero twists) last
            self.rings = [self._declare(stack, slot) for slot in self.slots]
            if lockstep:
                stack.enter_context(self.session.declare_subscriber(k.clock(), self._on_tick))
                stack.enter_context(self.session.liveliness().declare_subscriber(k.world("simulator"), self._on_simulator, history=True))
            for slot in self.slots:  # the tokens last: once one is visible, every subscriber of the process exists
                stack.enter_context(self.session.liveliness().declare_token(k.alive(slot.robot, "agent")))
                log.info("%s: agent up (%s, %s clock)", slot.robot, self.s.agent.controller, self.s.clock)
            if len(self.slots) > 1:
                log.info("agent host up: %d robots (%s) in one process", len(self.slots), ", ".join(self.robots))
            self._next_status = time.monotonic() + self.s.status_every
            if lockstep:
                self._run_lockstep(stop)
            else:
                self._run_realtime(stop)
            if len(self.slots) > 1:
                log.info("agent host: %d batched steps, %d of them for some robots only", self.stats["batched_steps"], self.stats["partial_steps"])
        return 1 if self.orphaned or self.failed else 0

    def _declare(self, stack: ExitStack, slot: AgentSlot) -> dict[str, zenoh.Subscriber]:
        """A robot's publishers, its ring subscribers, and (on the way out) its zero twist and final status."""
        k, r = self.keys, slot.robot
        slot.cmd.put = stack.enter_context(self.session.declare_publisher(k.cmd_vel(r), congestion_control=zenoh.CongestionControl.BLOCK)).put
        slot.belief.put = stack.enter_context(self.session.declare_publisher(k.belief(r))).put
        stack.callback(lambda: log.info("%s", slot.status_line(final=True)))
        stack.callback(slot.zero)
        return {
            kind: stack.enter_context(self.session.declare_subscriber(key, zenoh.handlers.RingChannel(CHANNEL_CAPACITY)))
            for kind, key in (("obs", k.obs(r)), ("odom", k.odom(r)))
        }

    def _drain(self, i: int, kind: str) -> list:
        """Decoded messages of one kind waiting in robot ``i``'s ring, oldest first."""
        slot, sub = self.slots[i], self.rings[i][kind]
        out = []
        while (sample := sub.try_recv()) is not None:
            msg = slot.decode(kind, str(sample.key_expr), sample.payload.to_bytes())
            if msg is not None:
                out.append(msg)
        return out

    def _status(self) -> None:
        now = time.monotonic()
        if now < self._next_status:
            return
        self._next_status = now + self.s.status_every
        for slot in self.slots:
            log.info("%s", slot.status_line())

    def _supervise(self, started: float) -> bool:
        """Lockstep: each robot says once what it waits for; False (every robot says why) once the simulator has been gone too long."""
        now = time.monotonic()
        if not self._simulator_seen:
            if not self._said_waiting and now - started > WAITING_NOTE:
                self._said_waiting = True
                for slot in self.slots:
                    log.info("%s: waiting for a simulator on swarm %s (its token %s and ticks on %s)", slot.robot, self.s.swarm,
                             self.keys.world("simulator"), self.keys.clock())  # fmt: skip
            return True
        gone = self._simulator_gone_at
        if gone is not None and now - gone > self.s.orphan_timeout:
            for slot in self.slots:
                log.error("%s: the simulator's token has been gone for %.0f s (--orphan-timeout): exiting", slot.robot, now - gone)
            self.orphaned = True
            return False
        return True

    # ------------------------------------------------------------------ one (batched) step

    def _step(self, t: float, rows: list[int], inputs: list[tuple[Odometry, list[Reading]]], tick: int | None) -> None:
        """One core call for the robots in ``rows`` (each with its odometry and readings) at time ``t``."""
        parts = []
        for i, (odom, readings) in zip(rows, inputs):
            parts.append(self.slots[i].neighbors.observations(readings))  # may grow the robot's row: before the step
            self.odom[i] = (odom.x, odom.y, odom.theta)
        want = [self.slots[i].wants_belief() for i in rows]
        if len(parts) == 1:
            obs = parts[0]
        else:
            obs = Observations(np.concatenate([p.agent for p in parts]), np.concatenate([p.slot for p in parts]),
                               np.concatenate([p.z for p in parts]).reshape(-1, 2))  # fmt: skip
        mask = None
        if len(rows) < len(self.slots):
            mask = np.zeros(len(self.slots), bool)
            mask[rows] = True
            self.stats["partial_steps"] += 1
        try:
            out = self.core.step(t, self.odom, obs, self.rng, rows=mask)
        except Exception as exc:  # the controller's code (a plugin's) failed: no robot waits for an answer that never comes
            for i in rows:
                self.slots[i].fault(t, tick, f"an exception ({type(exc).__name__}: {exc})")
            self._faults_check()
            return
        self.stats["batched_steps"] += 1
        for i in rows:
            self.slots[i].answer(t, out, tick)
        self._faults_check()
        if any(want):  # after every twist is out: the simulator waits for the twists, nobody waits for beliefs
            try:
                belief = self.core.belief(t, self.odom)
            except Exception as exc:  # the twists are out; a summary the controller cannot give is not published
                log.warning("no belief published at t %.3f s: the controller's summary raised %s: %s", t, type(exc).__name__, exc)
                return
            for i, w in zip(rows, want):
                if w:
                    self.slots[i].publish_belief(t, belief)

    def _faults_check(self) -> None:
        """A robot whose controller failed MAX_FAULTS_IN_A_ROW steps in a row ends the process (status 1)."""
        for slot in self.slots:
            if slot.faults_in_a_row >= MAX_FAULTS_IN_A_ROW and not self.failed:
                log.error("%s: the controller failed %d steps in a row (%d in all): exiting", slot.robot, slot.faults_in_a_row, slot.stats["controller_faults"])
                self.failed = True

    # ------------------------------------------------------------------ lockstep

    def _decode_tick(self, key: str, payload: bytes) -> Tick | None:
        tick = self.slots[0].decode("clock", key, payload, self.clock_rejections)
        if tick is not None:
            for slot in self.slots[1:]:
                slot.count_seq("clock", tick.seq)
        return tick

    def _take_tick(self, tick: Tick) -> bool:
        """Hand a tick to every robot's inbox; False when the run is over (a stop tick, or a new run)."""
        if tick.stop:
            for slot in self.slots:
                log.info("%s: stop tick at step %d", slot.robot, tick.step)
            return False
        restarted = [slot for slot in self.slots if slot.inbox.is_restart(tick)]
        if restarted:
            # these robots' beliefs and random streams belong to the old run: a new run needs new agents
            for slot in restarted:
                log.error("%s: the simulator started again (tick %d after %d): exiting", slot.robot, tick.step, slot.inbox.last_served.step)  # type: ignore[union-attr]
            self.orphaned = True
            return False
        for slot in self.slots:
            if slot.inbox.add_tick(tick):
                slot.repeat(tick)  # the simulator re-sent the tick (after an outage): the same answer again
        return True

    def _lockstep_pass(self, item: tuple[str, bytes] | None) -> None:
        """Take a tick (if any), the rings' inputs, and step what is ready; a stop tick or a new run ends the
        lockstep (``_lockstep_over``, and the loop is woken). Called with ``_lock`` held."""
        if item is not None:
            tick = self._decode_tick(*item)
            if tick is not None and not self._take_tick(tick):
                self._lockstep_over = True
                self._wake.set()
                return
        for i, (slot, p) in enumerate(zip(self.slots, self._pending)):
            for m in self._drain(i, "odom"):
                slot.inbox.add_odom(m)
            for m in self._drain(i, "obs"):
                slot.inbox.add_obs(m)
            p.extend(slot.inbox.ready())
        self._step_ready(self._pending, self._first_ready)
        self._status()
        if item is not None and self._waiting():
            self._wake.set()  # a tick came before its inputs: the loop looks at the rings again every INPUT_POLL

    def _waiting(self) -> bool:
        """Some robot holds a ready tick not yet stepped, or a tick whose inputs have not all arrived."""
        return any(self._pending) or any(slot.inbox.waiting for slot in self.slots)

    def _run_lockstep(self, stop: threading.Event) -> None:
        started = time.monotonic()
        try:
            while not stop.is_set() and not self.failed and self._supervise(started):
                self._wake.wait(INPUT_POLL if self._waiting() else IDLE_WAIT)
                self._wake.clear()
                with self._lock:
                    if self._lockstep_over:
                        break
                    self._lockstep_pass(None)
        finally:
            with self._lock:  # no callback steps after this: the publishers go next
                self._lockstep_over = True
        if self._callback_error is not None:
            raise self._callback_error

    def _step_ready(self, pending: list[deque[ReadyTick]], first_ready: dict[int, float]) -> None:
        """Step every tick some robots are ready for, oldest first, once no robot still waiting
        for it is worth waiting for (see the module docstring)."""
        now = time.monotonic()
        while True:
            heads = [p[0].tick.step for p in pending if p]
            if not heads:
                return
            step = min(heads)
            rows = [i for i, p in enumerate(pending) if p and p[0].tick.step == step]
            late = [i for i, slot in enumerate(self.slots) if i not in rows and any(tk.step == step for tk in slot.inbox.ticks)]
            if late:
                since = first_ready.setdefault(step, now)
                if now - since < GATHER:
                    return
                log.debug("tick %d: %s without inputs after %.0f ms: the others step", step, ", ".join(self.slots[i].robot for i in late), 1e3 * (now - since))
            first_ready.pop(step, None)
            ready = [pending[i].popleft() for i in rows]
            for i in rows:
                self.slots[i].stats["periods"] += 1
            self._step(ready[0].tick.t, rows, [(r.odom, r.obs.readings) for r in ready], step)

    # ------------------------------------------------------------------ real time

    def _run_realtime(self, stop: threading.Event) -> None:
        period = self.s.period
        t0 = time.monotonic()
        deadline = t0 + period
        n = len(self.slots)
        odom: list[Odometry | None] = [None] * n
        odom_at = [-np.inf] * n
        while not stop.is_set() and not self.failed:
            timeout = deadline - time.monotonic()
            if timeout > 0 and stop.wait(timeout):
                break
            now = time.monotonic()
            late = int((now - deadline) // period)
            deadline += (late + 1) * period
            t = now - t0
            rows: list[int] = []
            inputs: list[tuple[Odometry, list[Reading]]] = []
            for i, slot in enumerate(self.slots):
                for m in self._drain(i, "odom"):
                    odom[i], odom_at[i] = m, now
                readings = [r for m in self._drain(i, "obs") for r in m.readings]
                if late > 0:
                    slot.stats["missed_periods"] += late
                slot.stats["periods"] += 1 + max(late, 0)
                o = odom[i]
                if o is None or now - odom_at[i] > slot.s.odom_timeout:
                    if o is not None:
                        slot.stats["stale_odom_stops"] += 1
                    # without odometry a reading cannot be placed in the odometry frame: counted, not used
                    slot.stats["readings_without_odom"] += len(readings)
                    slot.zero(t)
                    continue
                rows.append(i)
                inputs.append((o, readings))
            if rows:
                self._step(t, rows, inputs, None)
            self._status()
