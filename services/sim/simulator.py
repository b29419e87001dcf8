"""The simulator service: the world of a scenario behind the robots' keys.

Publishes every robot's ``pose`` (ground truth), ``obs`` (its range-and-bearing readings) and
``odom`` (its own pose and applied twist: perfect encoders), and applies ``cmd_vel``.

- ``lockstep``: per step, publish the readings and odometry of that instant, then the ``clock`` tick;
  wait for a twist stamped with that tick from every robot whose agent's liveliness token is
  present (at most ``tick_timeout`` seconds; a robot without an answer stands still for the step,
  and an agent whose token disappears is dropped: its robot stops); integrate; repeat. Runs as
  fast as the agents answer, and reproduces :func:`services.offline.experiment.run_single` exactly.
- ``realtime``: paced by the wall clock; each robot follows its latest command, or stops once that
  command is older than ``cmd_timeout`` (deadman).

Supervision (lockstep): the world is never stepped while no agent is alive; the simulator waits up
to ``wait_agents`` seconds for one to come back, then ends the run early. Losing the route to the
swarm (this session has no router or peer left, so every token vanished at once) is an outage, not
the agents' death: the tick in flight is held, and once the route and the agents are back it is
sent again (agents that had answered answer again with the same twist) and the run resumes; the
outage and the time to resume are logged and kept in the result. A run is *complete* when every
step was simulated, no agent was dropped and no twist was missing; ``swarm sim`` exits 0 only then.
Only one simulator runs a swarm: a second one refuses to start while the first one's token is alive.

The world is :class:`agents.core.world.World` with one run: the same code as the experiment engine.
"""

from __future__ import annotations

import logging
import queue
import tempfile
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from array import array
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from agents.core.seeding import world_generators
from agents.core.world import World, pairwise_rmse
from agents.presence import claim
from schemas.codec import CODECS, Publication, Rejections
from schemas.keys import Keys
from agents.core.kinematics import DEADMAN_TIMEOUT
from schemas.messages import Odometry, Pose, RangeBearing, Reading, Tick
from services.config.scenario import Scenario
from services.config.zenoh_config import connected

log = logging.getLogger("swarm.simulator")
TOKEN_EVENTS = 100_000  # liveliness events waiting for the simulator to take them (a full FIFO blocks its producer, losing nothing)


def _not_declared(data: bytes) -> None:
    raise RuntimeError("the simulator publishes inside its `with` block only")


@dataclass
class SimulatorSettings:
    scenario: Scenario
    controller: str = "bayesian"  # selects the sensing-noise stream (agents.core.seeding)
    swarm: str = "demo"
    clock: str = "lockstep"
    cmd_timeout: float = DEADMAN_TIMEOUT  # [s] real time: a robot whose latest twist is older stops (the gateways' deadman too)
    tick_timeout: float = 2.0  # [s] lockstep: the longest wait for a tick's twists
    # lockstep: an agent whose token is alive but that answers this many ticks in a row with nothing usable (no twist,
    # or twists for other ticks: a real-time agent, a hung loop) is dropped, or every tick would wait tick_timeout for it
    max_missed_ticks: int = 3
    # real time: a run whose robots stood in deadman (no fresh twist) for more than this share of their steps is
    # incomplete: an outage of the router, a network cut or agents too slow, however the run ended
    max_deadman_share: float = 0.05
    wait_agents: float = 60.0  # [s] long enough for N fresh interpreters to import numpy and zenoh on a loaded machine
    max_outage: float = 300.0  # [s] the longest the run waits for a lost route to come back
    sensing: bool = True  # False (real time only): no readings; `swarm sense` makes them from the poses (mixed swarms)
    speed: float = 1.0  # real-time factor (realtime clock only)
    block: int = 0

    def __post_init__(self) -> None:
        if self.max_missed_ticks < 1:
            raise ValueError(f"max_missed_ticks must be at least 1, not {self.max_missed_ticks}")
        if not self.sensing and self.clock == "lockstep":
            raise ValueError("sensing off needs the real-time clock: in lockstep every tick carries its robot's readings")


def pose_history(steps: int, robots: int, directory: Path | None = None) -> np.ndarray:
    """Room for a run's poses, (steps + 1, robots, 3) [m, m, rad] float64, on an unlinked file in ``directory``
    (default: the system's temporary folder) mapped into memory.

    A real-time run's history grows with its length (256 robots at 15.6 Hz: ~330 MiB an hour): on a file, its
    pages are the kernel's page cache, written back and reclaimed under pressure, not the process's anonymous
    memory; the file has no name, so no exit leaves it behind. Reads and writes are those of any array."""
    with tempfile.TemporaryFile(dir=directory, prefix=".swarm-poses-") as f:
        f.truncate((steps + 1) * robots * 3 * 8)  # sparse: no page is written before its step
        return np.memmap(f, dtype=np.float64, mode="r+", shape=(steps + 1, robots, 3))  # the map keeps its own descriptor


@dataclass
class SimResult:
    """times (T + 1,) [s]; poses (T + 1, N, 3); stats: counters; latency: tick published -> twist received [s]."""

    names: list[str]
    times: np.ndarray
    poses: np.ndarray
    stats: dict[str, int] = field(default_factory=dict)
    rejections: dict[str, int] = field(default_factory=dict)
    dropped_agents: list[str] = field(default_factory=list)
    wall_seconds: float = 0.0
    latency: np.ndarray = field(default_factory=lambda: np.empty(0))  # (twists,) [s]
    steps_planned: int = 0
    ended_early: str | None = None  # why the run stopped before its last step (None: it did not)
    outages: list[dict[str, float]] = field(default_factory=list)  # per outage: step, seconds without a route, seconds to resume
    unresponsive: dict[str, str] = field(default_factory=dict)  # agents dropped with their token alive -> why
    max_deadman_share: float = 1.0  # real time: the most of the robot-steps the deadman may hold for a complete run
    # real time: the route lost and not back when the run ended: (step it went, seconds without it to the end)
    route_lost_at_end: tuple[int, float] | None = None

    @property
    def deadman_share(self) -> float:
        """Of every robot's steps, the share its deadman held it still (real time; 0 in lockstep)."""
        steps = (self.poses.shape[0] - 1) * len(self.names)
        return self.stats.get("deadman_stops", 0) / steps if steps else 0.0

    @property
    def rmse(self) -> np.ndarray:
        return pairwise_rmse(self.poses)

    @property
    def complete(self) -> bool:
        """Every step simulated, no agent dropped, no twist missing, the route to the swarm there at the end (real time)."""
        return (
            self.ended_early is None
            and self.poses.shape[0] == self.steps_planned + 1
            and not self.dropped_agents
            and self.stats.get("missing_twists", 0) == 0
            and self.route_lost_at_end is None
            and self.deadman_share <= self.max_deadman_share
        )

    def faults(self) -> list[str]:
        """What makes the run incomplete, one phrase each (empty for a complete run)."""
        out = []
        if self.ended_early is not None:
            out.append(f"ended early at step {self.poses.shape[0] - 1} of {self.steps_planned}: {self.ended_early}")
        elif self.poses.shape[0] != self.steps_planned + 1:
            out.append(f"stopped at step {self.poses.shape[0] - 1} of {self.steps_planned}")
        if self.dropped_agents:
            out.append(f"agents dropped: {', '.join(self.dropped_agents)}"
                       + "".join(f" ({r}: {why})" for r, why in self.unresponsive.items()))  # fmt: skip
        if self.stats.get("missing_twists", 0):
            out.append(f"{self.stats['missing_twists']} twists missing")
        if self.route_lost_at_end is not None:
            step, secs = self.route_lost_at_end
            out.append(f"no route to the swarm from step {step} to the end ({secs:.1f} s): the route never came back")
        if self.deadman_share > self.max_deadman_share:
            out.append(f"robots held by the deadman (no fresh twist) for {100 * self.deadman_share:.1f} % of their steps "
                       f"(at most {100 * self.max_deadman_share:g} %)" + (f"; {len(self.outages)} outage(s) of the route" if self.outages else ""))  # fmt: skip
        return out


class Simulator:
    """The simulator on an open session; a context manager that declares its publishers, subscribers and
    liveliness token on entry and undeclares them on every exit path."""

    def __init__(self, session: zenoh.Session, s: SimulatorSettings) -> None:
        if s.clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock must be 'lockstep' or 'realtime', not {s.clock!r}")
        self.session = session
        self.s = s
        self.keys = Keys(s.swarm)
        scn = s.scenario
        self.names = scn.robot_names()
        self.index = {n: i for i, n in enumerate(self.names)}
        rng_init, self.rng = world_generators(scn.seed, s.block, s.controller)
        self.world = World(scn.world_config(), 1, rng_init)
        self.rejections = Rejections()
        self.cmds: queue.Queue[tuple[str, bytes, float]] = queue.Queue()
        self.alive: set[str] = set()
        self._alive_lock = threading.Lock()
        self._tokens: zenoh.Subscriber | None = None  # the agents' liveliness events, waiting to be taken
        self.stats = {k: 0 for k in ("steps", "twists", "stale_twists", "missing_twists", "deadman_stops", "foreign_twists", "ticks_resent")}
        self.dropped: list[str] = []
        self.unresponsive: dict[str, str] = {}  # lockstep: agents dropped with their token alive -> why
        self._missed: dict[str, int] = {}  # lockstep: ticks in a row each expected agent left unanswered
        self._stale_from: dict[str, int] = {}  # ... and the twists for other ticks it sent meanwhile
        self.outages: list[dict[str, float]] = []
        self.ended_early: str | None = None
        self._seen: set[str] = set()  # agents alive at the previous step
        self._latest: dict[str, tuple[float, float, float]] = {}  # realtime: robot -> (u, omega, arrival time)
        self._held: dict[str, float] = {}  # realtime: robots in deadman -> since when [s, monotonic]
        self._route_lost: float | None = None  # realtime: when the route to the swarm went [s, monotonic]
        self._route_lost_step = 0  # realtime: the step it went at
        self.latency = array("d")  # lockstep: tick published -> twist received [s], per twist (8 bytes each, not an object)
        n = len(self.names)
        self.applied = np.zeros((n, 2))
        # every robot's odom, obs and pose publications (numbered: each key's seq counts from 0); their puts are set on entry
        self._out = {name: {kind: Publication(kind, _not_declared) for kind in ("odom", "obs", "pose")} for name in self.names}

    # --------------------------------------------------------------- callbacks (never block)

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        self.cmds.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), time.monotonic()))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            robot, _ = self.keys.parse(str(sample.key_expr))
        except ValueError:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            self.alive.add(robot)  # type: ignore[arg-type]
        else:
            self.alive.discard(robot)  # type: ignore[arg-type]

    def alive_agents(self) -> set[str]:
        """The robots whose agent's token is alive, after every token event that has arrived (taken from the FIFO here,
        on the caller's thread: no Python callback on Zenoh's threads, which in ``swarm sim`` are the router's)."""
        with self._alive_lock:
            if self._tokens is not None:
                while (sample := self._tokens.try_recv()) is not None:
                    self._on_alive(sample)
            return set(self.alive) & set(self.names)

    # --------------------------------------------------------------- publishing

    def state_messages(self, obs, tick: int | None) -> list[tuple[int, str, Odometry | RangeBearing | Pose]]:
        """This instant's messages, in publishing order: per robot (index i, kind, message) its ``odom``, its ``obs``
        (with sensing on; ``tick``: the lockstep step they belong to) and its ``pose``. Each takes its key's next seq.
        obs: the world's readings of this instant (:meth:`World.sense`)."""
        w = self.world
        t = w.t
        # Python floats and the readings grouped by observer once per instant, not numpy scalars and an
        # obs.agent == i pass per robot: the messages are the same, built in ~half the time (bench/simulator.py)
        poses = w.pose[0].tolist()
        applied = self.applied.tolist()  # (N, 2) float64: every path that sets it stacks float arrays
        per_robot: list[list[Reading]] = [[] for _ in self.names]
        if self.s.sensing and len(obs.agent):
            order = np.argsort(obs.agent, kind="stable")  # each observer's readings in the world's order
            agents = obs.agent[order].tolist()
            neighbors = w.slot_neighbor[obs.agent[order], obs.slot[order]].tolist()
            for a, k, (r, b) in zip(agents, neighbors, obs.z[order].tolist()):
                per_robot[a].append(Reading(neighbor=self.names[k], t=t, range=r, bearing=b))
        out: list[tuple[int, str, Odometry | RangeBearing | Pose]] = []
        for i, name in enumerate(self.names):
            pubs = self._out[name]
            x, y, th = poses[i]
            u, om = applied[i]
            out.append((i, "odom", pubs["odom"].next(robot=name, t=t, u=u, omega=om, x=x, y=y, theta=th, tick=tick)))  # type: ignore[arg-type]
            if self.s.sensing:
                out.append((i, "obs", pubs["obs"].next(robot=name, t=t, readings=per_robot[i], tick=tick)))  # type: ignore[arg-type]
            out.append((i, "pose", pubs["pose"].next(robot=name, t=t, x=x, y=y, theta=th, source="sim")))  # type: ignore[arg-type]
        return out

    def _publish_state(self, obs, tick: int | None) -> None:
        """Every robot's odometry, readings (``tick``: the lockstep step they belong to) and pose at this instant."""
        for i, kind, msg in self.state_messages(obs, tick):
            self._out[self.names[i]][kind].publish(msg)

    def _publish_poses(self) -> None:
        w = self.world
        for i, name in enumerate(self.names):
            x, y, th = (float(v) for v in w.pose[0, i])
            self._out[name]["pose"].send(robot=name, t=w.t, x=x, y=y, theta=th, source="sim")

    def _decode_twist(self, key: str, payload: bytes):
        try:
            robot, kind = self.keys.parse(key)
        except ValueError:
            self.rejections.add(key, "bad-key", "not a swarm key")
            return None, None
        if robot not in self.index:
            self.stats["foreign_twists"] += 1
            self.rejections.add(key, "unknown-robot", f"no simulated robot {robot!r}")
            return None, None
        return robot, CODECS["cmd_vel"].decode(payload, key, self.rejections, robot=robot)

    # --------------------------------------------------------------- run

    def connected(self) -> bool:
        """Does this session still reach a router or a peer (a route to the swarm)?"""
        return connected(self.session)

    def __enter__(self) -> "Simulator":
        k = self.keys
        claim(self.session, k.world("simulator"), f"a simulator for swarm {self.s.swarm}")
        with ExitStack() as stack:

            def publisher(key: str) -> zenoh.Publisher:
                return stack.enter_context(self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK))

            for n in self.names:
                for kind, pub in self._out[n].items():
                    pub.put = publisher(k.robot(n, kind)).put
            self._clock = publisher(k.clock())
            # its own robots' commands only: in a mixed swarm the real robots' twists are the gateways' business
            for n in self.names:
                stack.enter_context(self.session.declare_subscriber(k.cmd_vel(n), self._on_cmd))
            # a FIFO, not a callback: a flood of token events (a hostile client declaring and undeclaring tokens every
            # 5 ms) made the callback queue on the GIL inside the router's threads, and ~3 % of every other client's
            # reliable messages never reached a subscriber (bench/fuzz.py); a FIFO loses no event and blocks only when full
            self._tokens = stack.enter_context(self.session.liveliness().declare_subscriber(
                k.every_alive("agent"), zenoh.handlers.FifoChannel(TOKEN_EVENTS), history=True))
            stack.enter_context(self.session.liveliness().declare_token(k.world("simulator")))
            self._stack = stack.pop_all()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    def run(
        self,
        stop: threading.Event,
        on_step: Callable[[int, float, np.ndarray], None] | None = None,
        agents_gone: threading.Event | None = None,
        history_dir: Path | None = None,
    ) -> SimResult:
        """Run the scenario's duration (inside ``with``); ``on_step(step, t, poses (N, 3))`` after each step.

        agents_gone: set by a launcher once none of its agent processes can come back, so a run without
        agents ends at once instead of after ``wait_agents``. history_dir: where the poses wait
        (:func:`pose_history`; default the system's temporary folder)."""
        self._agents_gone = agents_gone or threading.Event()
        clock = self._clock
        steps = self.s.scenario.steps
        poses = pose_history(steps, len(self.names), history_dir)
        poses[0] = self.world.pose[0]
        t_start = time.monotonic()
        done = 0
        log.info("simulator up: %d robots, %s, %d steps of %g s", len(self.names), self.s.clock, steps, self.world.cfg.dt)
        try:
            if self.s.wait_agents > 0:
                self._wait_for_agents(stop)
                t_start = time.monotonic()
            for step in range(steps):
                if stop.is_set():
                    break
                if self.s.clock == "lockstep":
                    if not self._await_agents(step, stop):
                        break
                    self._lockstep_step(step, clock, stop)
                else:
                    self._realtime_step(step, t_start)
                poses[step + 1] = self.world.pose[0]
                done = step + 1
                self.stats["steps"] = done
                if on_step is not None:
                    on_step(done, self.world.t, self.world.pose[0])
            # the pose after the last step, so a recording holds the whole trajectory
            self._publish_poses()
        finally:
            if self.s.clock == "lockstep":
                # numbered after the last step sent, so an early end does not look like lost ticks
                clock.put(CODECS["clock"].encode(Tick(t=self.world.t, seq=done, step=done, dt=self.world.cfg.dt, stop=True)))
        times = np.arange(done + 1) * self.world.cfg.dt
        return SimResult(
            self.names,
            times,
            poses[: done + 1],
            dict(self.stats),
            self.rejections.by_reason(),
            sorted(self.dropped, key=self.index.__getitem__),  # in the swarm's order, not the order they happened to leave in
            time.monotonic() - t_start,
            np.array(self.latency),
            steps,
            self.ended_early,
            list(self.outages),
            dict(self.unresponsive),
            self.s.max_deadman_share if self.s.clock == "realtime" else 1.0,
            None if self._route_lost is None else (self._route_lost_step, time.monotonic() - self._route_lost),
        )

    def _wait_for_agents(self, stop: threading.Event) -> None:
        deadline = time.monotonic() + self.s.wait_agents
        while not stop.is_set() and time.monotonic() < deadline:
            if self.alive_agents() >= set(self.names):
                log.info("all %d agents are up", len(self.names))
                return
            time.sleep(0.02)
        missing = sorted(set(self.names) - self.alive_agents())
        if missing:
            log.warning("starting without agents for %s: those robots stand still", ", ".join(missing))

    def _await_agents(self, step: int, stop: threading.Event) -> bool:
        """Lockstep, before a step: True once some agent is alive; False (the run ends) when none comes back."""
        alive = self.alive_agents()
        self._note_departures(step, alive)
        if alive - self.unresponsive.keys():  # a dropped unresponsive agent's token drives nothing
            return True
        t0 = time.monotonic()
        # at step 0 the start has already waited wait_agents for the agents to come up
        deadline = t0 + (0.0 if step == 0 and self.s.wait_agents > 0 else self.s.wait_agents)
        log.warning("step %d: no live agent; not stepping a world nobody drives (waiting up to %g s for agents)", step, deadline - t0)
        outage_from: float | None = None
        while not stop.is_set():
            now = time.monotonic()
            if back := self.alive_agents() - self.unresponsive.keys():
                log.warning("step %d: agents %s back after %.1f s; resuming", step, ", ".join(sorted(back)), now - t0)
                if outage_from is not None:
                    self.outages.append({"step": step, "outage": now - outage_from, "resume": now - t0})
                return True
            if self._agents_gone.is_set():
                self.ended_early = "every agent process has exited"
                break
            if not self.connected():
                if outage_from is None:
                    outage_from = now
                    log.warning("step %d: this simulator has no route to the swarm (no router or peer): pausing", step)
                if now - outage_from > self.s.max_outage:
                    self.ended_early = f"no route to the swarm for {self.s.max_outage:g} s (max_outage)"
                    break
                deadline = now + self.s.wait_agents  # the wait counts from the route's return
            if now > deadline:
                self.ended_early = f"no live agent for {self.s.wait_agents:g} s (--wait-agents)" + (
                    f" (dropped as unresponsive: {', '.join(sorted(self.unresponsive))})" if self.unresponsive else "")
                break
            time.sleep(0.05)
        if self.ended_early:
            log.error("step %d: %s: ending the run", step, self.ended_early)
        return False

    def _ride_out_outage(self, step: int, waiting_for: set[str], stop: threading.Event) -> bool:
        """The route to the swarm is gone mid-tick: hold the tick until the route and the agents in ``waiting_for``
        are back (at most ``wait_agents`` after the route returns); True if the tick is to be sent again."""
        t0 = time.monotonic()
        log.warning("step %d: lost the route to the swarm (agents %s unreachable): pausing the run", step, ", ".join(sorted(waiting_for)))
        route_back: float | None = None
        while not stop.is_set():
            now = time.monotonic()
            if self._agents_gone.is_set() or now - t0 > self.s.max_outage:
                break  # nobody can come back, or the route has been gone too long: the agents are dropped
            if self.connected():
                if route_back is None:
                    route_back = now
                    log.warning("step %d: route back after %.1f s; waiting for the agents", step, now - t0)
                if waiting_for <= self.alive_agents():
                    break
                if now - route_back > self.s.wait_agents:
                    break
            else:
                route_back = None
            time.sleep(0.05)
        else:
            return False
        now = time.monotonic()
        back = waiting_for & self.alive_agents()
        outage = (route_back if route_back is not None else now) - t0
        self.outages.append({"step": step, "outage": outage, "resume": now - t0})
        log.warning("step %d: resumed %.1f s after the route was lost (outage %.1f s); agents back: %s",
                    step, now - t0, outage, ", ".join(sorted(back)) or "none")  # fmt: skip
        return bool(back)

    def _send_tick(self, obs, step: int) -> float:
        self._publish_state(obs, step)
        t_tick = time.monotonic()
        self._clock.put(CODECS["clock"].encode(Tick(t=self.world.t, seq=step, step=step, dt=self.world.cfg.dt)))
        return t_tick

    def _note_departures(self, step: int, alive: set[str]) -> None:
        """Drop the agents that drove the last step and whose token is gone while this session has its route
        (an agent that left between two ticks, after answering the last one, is dropped too)."""
        if not self.connected():
            return
        for gone in sorted(self._seen - alive):
            log.warning("agent %s left before step %d: its robot stops", gone, step)
            if gone not in self.dropped:
                self.dropped.append(gone)
        for back in sorted((alive - self._seen) & set(self.dropped)):
            log.warning("agent %s rejoined at step %d: its robot drives again (the run stays incomplete)", back, step)
        self._seen = set(alive)

    def _lockstep_step(self, step: int, clock, stop: threading.Event) -> None:
        obs = self.world.sense(self.rng)
        # who is expected is decided before the tick goes out: an agent whose token arrives meanwhile may have
        # subscribed too late for this tick, and waiting for it would stall the step
        expected = self.alive_agents() - self.unresponsive.keys()
        t_tick = self._send_tick(obs, step)
        got: dict[str, tuple[float, float]] = {}
        deadline = time.monotonic() + self.s.tick_timeout
        while expected - got.keys() and not stop.is_set():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            try:
                key, payload, arrived = self.cmds.get(timeout=min(remaining, 0.05))
            except queue.Empty:
                now_alive = self.alive_agents()
                lost = expected - now_alive - got.keys()
                if lost and not self.connected():
                    # every token vanished because this session lost its route: an outage, not deaths
                    if self._ride_out_outage(step, expected - got.keys(), stop):
                        self.stats["ticks_resent"] += 1
                        t_tick = self._send_tick(obs, step)
                        deadline = time.monotonic() + self.s.tick_timeout
                        continue
                    now_alive = self.alive_agents()
                    lost = expected - now_alive - got.keys()
                # an agent whose token is gone will never answer: drop it now, not at the timeout
                for gone in sorted(lost):
                    log.warning("agent %s left at step %d: its robot stops", gone, step)
                    if gone not in self.dropped:
                        self.dropped.append(gone)
                    self._seen.discard(gone)
                expected &= now_alive | got.keys()
                continue
            robot, twist = self._decode_twist(key, payload)
            if twist is None:
                continue
            if twist.tick != step:
                self.stats["stale_twists"] += 1  # an answer to an older tick (or a real-time twist)
                self._stale_from[robot] = self._stale_from.get(robot, 0) + 1  # type: ignore[index]
                continue
            got[robot] = (twist.u, twist.omega)  # type: ignore[index]
            self.latency.append(arrived - t_tick)
            self.stats["twists"] += 1
        self.stats["missing_twists"] += len(expected - got.keys())
        self._count_missed(step, expected, got.keys(), stop)
        u = np.array([got.get(n, (0.0, 0.0))[0] for n in self.names])
        w = np.array([got.get(n, (0.0, 0.0))[1] for n in self.names])
        self._apply(u, w)

    def _count_missed(self, step: int, expected: set[str], answered, stop: threading.Event) -> None:  # type: ignore[no-untyped-def]
        """After a tick: an expected agent that answered starts its count again; one that did not, with its token
        still alive, counts a miss, and after ``max_missed_ticks`` in a row it is dropped (its robot stops for the
        rest of the run): alive but useless, every tick would otherwise wait ``tick_timeout`` for it."""
        if stop.is_set() or not self.connected():
            return  # an interrupted tick or an outage: nobody's fault
        alive = self.alive_agents()
        for robot in expected:
            if robot in answered:
                self._missed[robot] = 0
                self._stale_from[robot] = 0
                continue
            if robot not in alive:
                continue  # gone: dropped as a departure
            self._missed[robot] = self._missed.get(robot, 0) + 1
            if self._missed[robot] < self.s.max_missed_ticks:
                continue
            stale = self._stale_from.get(robot, 0)
            why = (f"answered none of the last {self.s.max_missed_ticks} ticks (to step {step}) within --tick-timeout "
                   f"{self.s.tick_timeout:g} s, its token is alive; "
                   + (f"{stale} twists for other ticks meanwhile (a real-time agent? start it with --clock lockstep)" if stale
                      else "no twist at all (a hung or stopped agent?)"))  # fmt: skip
            self.unresponsive[robot] = why
            if robot not in self.dropped:
                self.dropped.append(robot)
            log.warning("agent %s dropped at step %d: it %s; its robot stops for the rest of the run", robot, step, why)

    def _realtime_step(self, step: int, t_start: float) -> None:
        dt = self.world.cfg.dt
        target = t_start + step * dt / self.s.speed
        delay = target - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        while True:
            try:
                key, payload, at = self.cmds.get_nowait()
            except queue.Empty:
                break
            robot, twist = self._decode_twist(key, payload)
            if twist is not None:
                self._latest[robot] = (twist.u, twist.omega, at)  # type: ignore[index]
                self.stats["twists"] += 1
        self._note_departures(step, self.alive_agents())
        obs = self.world.sense(self.rng)
        self._publish_state(obs, None)
        now = time.monotonic()
        self._note_route(step, now)
        u = np.zeros(len(self.names))
        w = np.zeros(len(self.names))
        for i, n in enumerate(self.names):
            cmd = self._latest.get(n)
            if cmd is None:
                continue
            if (now - cmd[2]) * self.s.speed > self.s.cmd_timeout:
                self.stats["deadman_stops"] += 1
                if n not in self._held:  # said once per stop, not per step: when it began and, below, how long it lasted
                    self._held[n] = now
                    log.warning("%s: no twist for %.2f s at step %d: stopped (deadman)", n, now - cmd[2], step)
                continue
            if (since := self._held.pop(n, None)) is not None:
                log.warning("%s: twists again at step %d, after %.1f s in deadman", n, step, now - since)
            u[i], w[i] = cmd[0], cmd[1]
        self._apply(u, w)

    def _note_route(self, step: int, now: float) -> None:
        """Real time: say when this simulator loses its route to the swarm and when it is back (an outage)."""
        up = self.connected()
        if not up and self._route_lost is None:
            self._route_lost, self._route_lost_step = now, step
            log.warning("step %d: this simulator has no route to the swarm (no router or peer): its robots stop on their deadman", step)
        elif up and self._route_lost is not None:
            log.warning("step %d: the route to the swarm is back after %.1f s", step, now - self._route_lost)
            self.outages.append({"step": step, "outage": now - self._route_lost, "resume": now - self._route_lost})
            self._route_lost = None

    def _apply(self, u: np.ndarray, w: np.ndarray) -> None:
        su, sw = self.world.cfg.saturation.apply(u, w)
        self.applied = np.stack([su, sw], axis=-1)
        self.world.step(u, w)
