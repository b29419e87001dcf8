"""Two rules of the real-time simulator, on a real Simulator on Zenoh sessions over loopback (an in-process router
on a free port, client sessions, no scouting):

1. Deadman: a robot whose latest twist is older than 0.5 s (``SimulatorSettings.cmd_timeout``'s default, the
   ``swarm simulator --cmd-timeout`` default) stops, and each step it is held is counted (``deadman_stops``).
   One twist, then silence: the robot drives for about half a second, then stands still for the rest of the run.
2. Non-finite twists never reach the world: NaN and infinite ``u``/``omega`` sent to the running simulator are
   refused and counted, the robot's pose stays finite, and a good twist sent after them still drives it.

What the tests read is what the simulator publishes (its ``odom``: applied twist and pose at each step; its
``pose``) and the :class:`SimResult` it returns.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import msgspec
import numpy as np
import pytest
import zenoh

from schemas.codec import CODECS, Rejections, encode
from schemas.keys import Keys
from schemas.messages import Odometry, Pose, Twist
from services.config.runtime import free_tcp_port
from services.config.scenario import PROFILES
from services.config.zenoh_config import ZenohOptions, make_config
from services.sim.simulator import SimResult, Simulator, SimulatorSettings
from waiting import wait_until_matched

DEADMAN = 0.5  # [s] the rule: a command older than this stops its robot (the documented default of cmd_timeout)
# A simulator thread held up by a loaded machine catches up afterwards, stepping faster than the wall clock, so
# more simulated time than DEADMAN can pass while a command is younger than DEADMAN of wall time. One second of
# that is allowed; a deadman of seconds (the mutation "0.5 s made 5 s") still fails by far.
LOAD_SLACK = 1.0  # [s]
STILL_AT_END = 2.0  # [s] simulated: the robot must stand still this long before the run's end (so it stopped itself)
UP_WITHIN = 30.0  # [s] deadline for the first message on the bus (a loaded 2-core machine)
U = 0.1  # [m/s] the one command's forward speed: well inside the Khepera III limits, so it is applied as sent
SWARM = "rules"


def scenario(duration: float):  # type: ignore[no-untyped-def]
    """fig6b with two robots: r0 is driven by the test, r1 by nobody (it never moves)."""
    fig6b = PROFILES["fig6b"]
    return msgspec.structs.replace(fig6b, runs=1, duration=duration, world=msgspec.structs.replace(fig6b.world, robots=2))


@dataclass
class Bus:
    """What the test session received from the simulator, in arrival order (callbacks append under ``cond``)."""

    odom: dict[str, list[Odometry]] = field(default_factory=dict)
    pose: dict[str, list[Pose]] = field(default_factory=dict)
    rejections: Rejections = field(default_factory=Rejections)
    cond: threading.Condition = field(default_factory=threading.Condition)

    def on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        robot, kind = Keys(SWARM).parse(key)
        msg = CODECS[kind].decode(sample.payload.to_bytes(), key, self.rejections, robot=robot)
        with self.cond:
            if msg is not None:
                getattr(self, kind).setdefault(robot, []).append(msg)
            self.cond.notify_all()

    def counts(self, kind: str) -> dict[str, int]:
        return {r: len(v) for r, v in getattr(self, kind).items()}

    def snapshot(self, kind: str, robot: str) -> list:  # type: ignore[type-arg]
        with self.cond:
            return list(getattr(self, kind).get(robot, []))


@dataclass
class Run:
    sim: Simulator
    bus: Bus
    cmd: zenoh.Publisher  # r0's cmd_vel, matched by the simulator's subscriber
    stop: threading.Event
    thread: threading.Thread
    box: dict[str, object]

    def wait(self, what: str, ready: Callable[[], bool], timeout: float = UP_WITHIN, after_the_run: bool = False) -> None:
        """Until ``ready()`` holds for what the test session received; fails at once if the run ends (or raises)
        first, unless ``after_the_run`` (what is waited for is the run's last message)."""
        with self.bus.cond:
            self.bus.cond.wait_for(lambda: ready() or ("done" in self.box and not after_the_run), timeout)
            if ready():
                return
        if "error" in self.box:
            raise AssertionError(f"waiting for {what}: the simulator's run raised {self.box['error']!r}") from self.box["error"]  # type: ignore[misc]
        ended = "the run ended" if "done" in self.box else f"not within {timeout:g} s"
        pytest.fail(f"{what}: {ended} (received odom {self.bus.counts('odom')}, pose {self.bus.counts('pose')})")

    def result(self, timeout: float) -> SimResult:
        """The run's result once ``Simulator.run`` has returned (an exception in it fails the test here)."""
        self.thread.join(timeout)
        if self.thread.is_alive():
            self.stop.set()
            self.thread.join(10.0)
            pytest.fail(f"the simulator's run did not end within {timeout:g} s")
        if "error" in self.box:
            raise AssertionError(f"the simulator's run raised {self.box['error']!r}") from self.box["error"]  # type: ignore[misc]
        return self.box["result"]  # type: ignore[return-value]


@contextmanager
def realtime_run(duration: float) -> Iterator[Run]:
    """A real-time simulator (default settings but the clock, and no wait for agents: there are none) on its own
    client session, a test session subscribed to every robot's odom and pose, and r0's cmd_vel publisher; the
    run is started once the test's subscribers and publisher are matched, and yielded once r0's first odometry
    has arrived (the world is stepping and reaching the test)."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    keys = Keys(SWARM)
    settings = SimulatorSettings(scenario=scenario(duration), swarm=SWARM, clock="realtime", wait_agents=0.0)
    assert settings.speed == 1.0
    bus = Bus()

    def client() -> zenoh.Session:
        return zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,))))

    with zenoh.open(make_config(ZenohOptions(mode="router", listen=(endpoint,)))), client() as sim_s, client() as test_s:
        with Simulator(sim_s, settings) as sim, test_s.declare_subscriber(keys.every("odom"), bus.on_sample), test_s.declare_subscriber(
            keys.every("pose"), bus.on_sample
        ), test_s.declare_publisher(keys.cmd_vel("r0"), congestion_control=zenoh.CongestionControl.BLOCK) as cmd:
            wait_until_matched(cmd)  # the simulator's cmd_vel subscriber: what the test sends from now on arrives
            stop = threading.Event()
            box: dict[str, object] = {}

            def target() -> None:
                try:
                    box["result"] = sim.run(stop)
                except BaseException as exc:  # handed to the test by Run.wait and Run.result
                    box["error"] = exc
                finally:
                    with bus.cond:  # wakes a test waiting on the bus: nothing more will come
                        box["done"] = True
                        bus.cond.notify_all()

            th = threading.Thread(target=target, name="simulator", daemon=True)
            th.start()
            run = Run(sim, bus, cmd, stop, th, box)
            try:
                run.wait("r0's first odometry", lambda: bool(bus.odom.get("r0")))
                yield run
            finally:
                stop.set()
                th.join(30.0)


def moved_steps(poses: np.ndarray, robot: int) -> np.ndarray:
    """Indices k of the steps that moved ``robot`` (its pose after step k differs from before it)."""
    return np.flatnonzero(np.any(poses[1:, robot] != poses[:-1, robot], axis=-1))


@pytest.mark.realtime
def test_a_robot_whose_only_twist_has_gone_stale_stops_and_the_deadman_is_counted() -> None:
    duration = 6.0
    with realtime_run(duration) as run:
        sent_at_t = run.bus.snapshot("odom", "r0")[-1].t  # [s] simulated: the world's time when the twist is sent
        run.cmd.put(encode(Twist(robot="r0", t=0.0, seq=0, u=U, omega=0.0)))
        res = run.result(timeout=duration + 60.0)
        dt = run.sim.world.cfg.dt
        t_end = res.times[-1]
        # the pose after the last step is the simulator's last message: wait for it, then read what arrived
        run.wait("r0's final pose", lambda: any(p.t == t_end for p in run.bus.pose.get("r0", [])), after_the_run=True)
        odom = run.bus.snapshot("odom", "r0")
        poses = run.bus.snapshot("pose", "r0")

    assert res.poses.shape[0] == res.steps_planned + 1, f"the run ended early: {res.faults()}"
    assert res.stats["twists"] == 1 and res.rejections == {}, (res.stats, res.rejections)

    # From the simulator's messages: the steps whose odometry reports the twist applied.
    driving = [m for m in odom if m.u != 0.0]
    assert driving, f"the twist never reached the world (sent at t = {sent_at_t:.3f} s; applied u per odometry: {[m.u for m in odom]})"
    assert all(m.u == pytest.approx(U) and m.omega == 0.0 for m in driving)
    first, last = driving[0].t, driving[-1].t
    # one odometry per step, published before the step: a message with u != 0 reports the step before it
    drove_for = len(driving) * dt
    assert drove_for <= DEADMAN + dt + LOAD_SLACK, (
        f"r0 drove for {drove_for:.2f} s of simulated time (t = {first - dt:.2f} .. {last:.2f} s of a {t_end:g} s run) on one "
        f"twist: the deadman ({DEADMAN:g} s) did not stop it"
    )
    print(f"\n[deadman] r0 drove for {drove_for:.3f} s of simulated time on one twist ({len(driving)} steps of {dt:g} s), "
          f"then stood still for {t_end - last:.2f} s; deadman_stops {res.stats['deadman_stops']}")  # fmt: skip
    assert [m.t for m in driving] == pytest.approx([first + i * dt for i in range(len(driving))]), "it drove, stopped, drove again"
    # ... and it stood still from then on: every later pose is the one it stopped at, to the run's end
    stopped = [p for p in poses if p.t >= last]
    assert stopped and stopped[-1].t == t_end
    assert {(p.x, p.y, p.theta) for p in stopped} == {(stopped[0].x, stopped[0].y, stopped[0].theta)}, "r0 moved after its deadman stop"
    assert t_end - last >= STILL_AT_END, f"r0 stopped at t = {last:.2f} s, only {t_end - last:.2f} s before the run's end"

    # From the run's own record: the same motion, and every step it was held counted as a deadman stop.
    moved = moved_steps(res.poses, 0)
    assert moved.tolist() == list(range(moved[0], moved[-1] + 1)), "one stretch of motion"
    assert len(moved) == len(driving)
    held = res.stats["steps"] - (moved[-1] + 1)  # steps after the last moving one: the command was there, but stale
    assert held > 0 and res.stats["deadman_stops"] == held, f"deadman_stops {res.stats['deadman_stops']}, {held} steps held"
    assert moved_steps(res.poses, 1).size == 0, "r1 has no command: it never moves"


@pytest.mark.realtime
def test_non_finite_twists_are_refused_and_never_reach_the_world() -> None:
    duration = 30.0  # ended by the test once the good twist has been applied
    bad = [
        {"robot": "r0", "t": 0.0, "seq": 0, "u": math.nan, "omega": 0.0},
        {"robot": "r0", "t": 0.0, "seq": 1, "u": 0.0, "omega": math.inf},
        {"robot": "r0", "t": 0.0, "seq": 2, "u": -math.inf, "omega": 0.0},
        {"robot": "r0", "t": 0.0, "seq": 3, "u": 0.1, "omega": -math.nan},
    ]
    with realtime_run(duration) as run:
        for payload in bad:
            run.cmd.put(msgspec.msgpack.encode(payload))
        # a few steps pass with nothing but the bad twists sent: were one applied, the world would take it now
        n0 = len(run.bus.snapshot("odom", "r0"))
        run.wait("five more steps of r0's odometry", lambda: len(run.bus.odom["r0"]) >= n0 + 5)
        # the good twist, after them on the same publisher: once it drives r0, every bad one has been handled
        run.cmd.put(encode(Twist(robot="r0", t=0.0, seq=4, u=U, omega=0.0)))
        run.wait("r0 driven by the good twist", lambda: any(m.u != 0.0 for m in run.bus.odom["r0"]))
        run.stop.set()
        res = run.result(timeout=60.0)
        odom = run.bus.snapshot("odom", "r0")

    assert res.rejections == {"invalid": len(bad)}, f"rejections {res.rejections}, {len(bad)} non-finite twists sent"
    assert run.sim.rejections.total == len(bad)
    assert res.stats["twists"] == 1, f"twists taken {res.stats['twists']}: only the finite one counts"
    assert np.isfinite(res.poses).all(), "a non-finite twist reached the world"
    assert all(np.isfinite([m.u, m.omega, m.x, m.y, m.theta]).all() for m in odom)
    applied = [m.u for m in odom if m.u != 0.0]
    assert applied and applied == pytest.approx([U] * len(applied)), f"applied u per odometry {sorted(set(m.u for m in odom))}"
    # before the good twist nothing moved r0: its first moving step is the good twist's
    moved = moved_steps(res.poses, 0)
    assert moved.size and np.isfinite(res.poses[: moved[0] + 1, 0]).all()
    assert (res.poses[: moved[0] + 1, 0] == res.poses[0, 0]).all()
