"""The Khepera III gateway and its drive model: the sans-IO drive model's rules, then the gateway against the fake
Khepera on real TCP and a real bus (router + sessions on loopback). The fault tests read what the fake robot itself
received (its ``received`` and ``speed_log``), never the gateway's own account of what it sent."""

from __future__ import annotations

import math
import signal
import sys
import threading
import time
from collections.abc import Iterator

import msgspec
import pytest
import zenoh

from schemas.codec import CODECS
from schemas.messages import Odometry, Twist
from services.config.runtime import free_tcp_port
from services.config.settings import convert
from services.config.zenoh_config import ZenohOptions, make_config
from services.real.drive import CommandClock, DriveModel, DriveSettings
from services.real.fakes.khepera import FakeKhepera, FakeKheperaSettings
from services.real.gateways.khepera import Gateway, GatewaySettings, stop_wheels
from services.real.protocols.khepera import UNITS_PER_MMS, twist_to_wheels
from waiting import running, wait_for

SWARM = [sys.executable, "-m", "services.cli"]
UNITS_PER_M = 1000.0 * UNITS_PER_MMS  # motor units per m/s of wheel speed
FULL = round(0.3 * UNITS_PER_M)  # 43 203: the regulated maximum


# ------------------------------------------------------------------ the drive model (sans-IO)


def drive(period: float = 0.05, **limits: float) -> DriveModel:
    return DriveModel(convert(limits, DriveSettings), period)


def test_the_deadman_stops_at_once_and_counts_once() -> None:
    d = drive(cmd_timeout=0.5, max_accel=50.0)
    d.twist(0.2, 0.0, now=0.0)
    assert d.command(0.05) == pytest.approx((0.2, 0.2))
    assert d.command(0.5) == pytest.approx((0.2, 0.2))  # 0.5 s after the twist: still valid
    assert d.command(0.55) == (0.0, 0.0)  # past the deadman: zero at once, not along the ramp
    assert d.command(0.60) == (0.0, 0.0) and d.stats["deadman_stops"] == 1


def test_the_acceleration_step_runs_on_the_commands_own_clock_and_never_widens() -> None:
    """Steps of max_accel * (time since the previous command), capped at the period: a loop that stalls for 3 s
    (an encoder read that failed, a late reply) does not let the next command through whole."""
    d = drive(period=0.05, max_accel=1.0)
    d.twist(0.3, 0.0, now=0.0)
    assert d.command(0.0) == pytest.approx((0.05, 0.05))  # the first command: one period's step from standstill
    d.twist(0.3, 0.0, now=3.0)
    assert d.command(3.0) == pytest.approx((0.10, 0.10))  # 3 s later: still one period's step, not 3 m/s of ramp
    assert d.command(3.01) == pytest.approx((0.11, 0.11))  # 10 ms later: a 10 ms step
    assert d.stats["limited_commands"] == 3


def test_the_velocity_limit_keeps_the_curvature() -> None:
    d = drive(max_accel=50.0, max_speed=0.3, axle=0.1)
    for k in range(20):
        d.twist(1.0, 2.0, now=0.05 * k)  # wheels 0.9 and 1.1 m/s: both scaled by 0.3 / 1.1
        left, right = d.command(0.05 * k)
    assert right == pytest.approx(0.3) and left == pytest.approx(0.9 * 0.3 / 1.1)


def test_stop_zeroes_and_the_ramp_starts_again_from_zero() -> None:
    d = drive(max_accel=1.0)
    for k in range(10):
        d.twist(0.3, 0.0, now=0.05 * k)
        d.command(0.05 * k)
    assert d.wheels == pytest.approx((0.3, 0.3))
    assert d.stop(0.5) == (0.0, 0.0)
    d.twist(0.3, 0.0, now=0.55)
    assert d.command(0.55) == pytest.approx((0.05, 0.05))


def test_a_non_finite_twist_is_refused_and_changes_nothing() -> None:
    d = drive(max_accel=50.0)
    d.twist(0.1, 0.0, now=0.0)
    assert not d.twist(math.nan, 0.0, now=0.01) and not d.twist(0.1, math.inf, now=0.01)
    assert d.command(0.02) == pytest.approx((0.1, 0.1)) and d.stats["rejected_twists"] == 2


def test_the_command_clock_sends_on_arrival_and_every_period_never_two_within_min_period() -> None:
    """The rule both gateways drive by (sans-IO): a twist goes out when it arrives, the period's command every
    period, and no two commands closer than min_period, the period's own included."""
    c = CommandClock(period=0.05, min_period=0.01, next_at=0.05)
    assert c.action(0.0, arrived=False) == ("idle", 0.05)
    assert c.action(0.0, arrived=True) == ("arrival", 0.0)
    c.sent(0.0)
    kind, wait = c.action(0.004, arrived=True)  # a second twist 4 ms later waits for min_period
    assert kind == "hold" and wait == pytest.approx(0.006)
    assert c.action(0.01, arrived=True) == ("arrival", 0.0)
    c.sent(0.045)  # a command just before the period: the period's command waits for min_period too
    kind, wait = c.action(0.05, arrived=False)
    assert kind == "idle" and wait == pytest.approx(0.005)
    assert c.action(0.055, arrived=False) == ("period", 0.0)
    assert c.period_begins(0.055) is False and c.next_at == pytest.approx(0.10)
    c.sent(0.055)
    # more than a period late: counted, and the periods start again from now (no burst to catch up)
    assert c.action(0.30, arrived=True) == ("period", 0.0)
    assert c.period_begins(0.30) is True and c.next_at == pytest.approx(0.35)
    with pytest.raises(ValueError, match="min_period"):
        CommandClock(period=0.05, min_period=0.1, next_at=0.0)


# ------------------------------------------------------------------ the gateway in this process


@pytest.mark.realtime
def test_gateway_drives_stops_reads_encoders_and_reconnects(bus) -> None:  # type: ignore[no-untyped-def]
    gw_session, test_session, _ = bus
    port = free_tcp_port()
    fake = FakeKhepera(FakeKheperaSettings(port=port, encoder_start=2**31 - 3000))  # the encoders wrap during the run
    odoms: list[Odometry] = []
    dec = msgspec.msgpack.Decoder(Odometry)
    settings = convert({"robot": "k1", "khepera": f"127.0.0.1:{port}", "cmd_timeout": 0.5, "odom_rate": 20.0, "max_accel": 1.0}, GatewaySettings)
    gw = Gateway(gw_session, settings)
    pub = test_session.declare_publisher("swarm/demo/k1/cmd_vel")
    sub = test_session.declare_subscriber("swarm/demo/k1/odom", lambda s: odoms.append(dec.decode(s.payload.to_bytes())))
    seq = [0]

    def send(u: float, w: float) -> None:
        pub.put(CODECS["cmd_vel"].encode(Twist(robot="k1", t=time.time(), seq=seq[0], u=u, omega=w)))
        seq[0] += 1

    gw_stop = threading.Event()
    gw_thread = threading.Thread(target=lambda: gw_result.update(gw.run(gw_stop)), daemon=True)
    gw_result: dict[str, int] = {}
    try:
        with fake, running(fake.serve):
            gw_thread.start()
            # at rest: the odometry's start and the robot's true start are the same instant
            wait_for(lambda: len(odoms) >= 3, 5.0, "odometry")
            x0, y0, th0 = fake.pose()
            o0 = odoms[-1]
            # a known twist -> the hand-computed wheel speeds (once the acceleration ramp is done)
            target = twist_to_wheels(0.1, 0.5)
            assert target == (round((0.1 - 0.5 * 0.0884 / 2) * 144010), round((0.1 + 0.5 * 0.0884 / 2) * 144010))
            wait_for(lambda: (send(0.1, 0.5), fake.speeds)[1] == target, 5.0, f"wheel speeds {target}")
            t_end = time.monotonic() + 2.0
            while time.monotonic() < t_end:
                send(0.1, 0.5)
                time.sleep(0.05)  # the agent's 20 Hz of twists: the input being driven, not a synchronisation
            # commands stop: zero speeds within cmd_timeout + 100 ms of the last twist
            send(0.1, 0.5)
            t_last = time.monotonic()
            wait_for(lambda: fake.speeds == (0, 0), 3.0, "deadman stop")
            stopped = time.monotonic() - t_last
            print(f"deadman: wheels at zero {stopped:.3f} s after the last twist (cmd_timeout 0.5 s)")
            assert stopped <= 0.5 + 0.1
            assert gw.counters()["deadman_stops"] >= 1
            # at rest again: odometry from the encoders against the robot's true motion
            n_stop = len(odoms)
            wait_for(lambda: len(odoms) >= n_stop + 3, 5.0, "odometry at rest")
            x1, y1, th1 = fake.pose()
            o1 = odoms[-1]
            travelled = math.hypot(x1 - x0, y1 - y0)
            odo = math.hypot(o1.x - o0.x, o1.y - o0.y)
            print(f"true chord {travelled:.4f} m, odometry {odo:.4f} m; heading change {th1 - th0:.4f} vs {o1.theta - o0.theta:.4f} rad")
            assert travelled > 0.15
            assert odo == pytest.approx(travelled, rel=0.01)
            assert (o1.theta - o0.theta) == pytest.approx(th1 - th0, rel=0.01)
            assert math.hypot(o1.x - x1, o1.y - y1) < 0.01 * travelled  # the same end point: the odometry frame is the start's
            assert [o.seq for o in odoms] == list(range(len(odoms)))
        # the robot's endpoint went away; another comes up on the same port: the gateway reconnects and drives it
        fake2 = FakeKhepera(FakeKheperaSettings(port=port))
        with fake2, running(fake2.serve):
            wait_for(lambda: gw.counters()["reconnects"] >= 1, 15.0, "reconnection")
            wait_for(lambda: (send(0.05, 0.0), fake2.speeds)[1] == twist_to_wheels(0.05, 0.0), 5.0, "driving after the reconnection")
            # the gateway stops: its last word to the robot is zero speeds
            gw_stop.set()
            gw_thread.join(timeout=10)
            assert not gw_thread.is_alive()
            # the fake reads its socket on its own thread: the gateway's last line may still be in flight
            wait_for(lambda: fake2.speeds == (0, 0), 2.0, "zero speeds after the gateway stopped")
    finally:
        gw_stop.set()
        gw_thread.join(timeout=10) if gw_thread.is_alive() else None
    print(f"gateway counters: {gw_result}")
    assert gw_result["reconnects"] >= 1 and gw_result["odometry"] > 30
    sub.undeclare()
    pub.undeclare()


# ------------------------------------------------------------------ the gateway as a process, and its faults


class Rig:
    """A fake Khepera in this process, a router session, a twist publisher, and ``swarm gateway`` as a process."""

    def __init__(self, procs, endpoint: str, session: zenoh.Session, fake: FakeKhepera) -> None:  # type: ignore[no-untyped-def]
        self.procs, self.endpoint, self.session, self.fake = procs, endpoint, session, fake
        self.pub = session.declare_publisher("swarm/demo/r0/cmd_vel")
        self.seq = 0
        self.gw = None

    def start(self, *extra: str):  # type: ignore[no-untyped-def]
        self.gw = self.procs.start([*SWARM, "gateway", "--robot", "r0", "--khepera", f"127.0.0.1:{self.fake.port}", "--connect", self.endpoint,
                                    "--mode", "client", *extra])  # fmt: skip
        return self.gw

    def send(self, u: float, omega: float = 0.0) -> None:
        self.pub.put(CODECS["cmd_vel"].encode(Twist(robot="r0", t=time.time(), seq=self.seq, u=u, omega=omega)))
        self.seq += 1

    def start_at_full_speed(self):  # type: ignore[no-untyped-def]
        """``swarm gateway`` started (--max-accel 20) and driven until the robot is at full speed; the process."""
        gw = self.start("--max-accel", "20")
        wait_for(lambda: len(self.applied()) >= 1, 30.0, "the gateway's first command")
        t_end = time.monotonic() + 10.0
        while self.fake.speeds[0] < 0.9 * FULL:
            assert time.monotonic() < t_end, f"the robot never reached full speed: {self.fake.speeds}\n{gw.output()}"
            self.drive_for(0.1, 0.3)
        return gw

    def drive_for(self, seconds: float, u: float) -> None:
        """An agent's twists at 20 Hz for ``seconds``: the input the gateway drives from (its pace, not a synchronisation)."""
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            self.send(u)
            time.sleep(0.05)

    def applied(self, since: float = 0.0) -> list[tuple[float, int, int]]:
        """Every speed command the robot applied after ``since`` (monotonic)."""
        return [e for e in list(self.fake.speed_log) if e[0] > since]


@pytest.fixture
def rig(procs, bus) -> Iterator[Rig]:  # type: ignore[no-untyped-def]
    _, session, endpoint = bus
    with FakeKhepera(FakeKheperaSettings(port=0)) as fake, running(fake.serve):
        r = Rig(procs, endpoint, session, fake)
        yield r
        r.pub.undeclare()


def steps(log: list[tuple[float, int, int]]) -> list[int]:
    """The change of each wheel from one applied command to the next [motor units]."""
    return [max(abs(b[1] - a[1]), abs(b[2] - a[2])) for a, b in zip(log, log[1:])]


@pytest.mark.realtime
@pytest.mark.parametrize("fault", ["silent", "garbage"])
def test_encoder_failures_never_widen_an_acceleration_step(rig: Rig, fault: str) -> None:
    """Encoder reads that fail (no `R` reply, or garbage) once let the next command through whole: the first
    non-zero command was D,43203,43203 (full speed) instead of one period's step (--max-accel 1 at 20 Hz:
    0.05 m/s = 7201 units). Read from the robot's own log: every applied command within one step of the last."""
    gw = rig.start("--max-accel", "1", "--odom-rate", "20")
    wait_for(lambda: len(rig.applied()) >= 3, 30.0, "the gateway's first commands")
    getattr(rig.fake, fault).add("R")
    reads = sum(1 for _, _, ln in rig.fake.received if ln.startswith("R"))
    wait_for(lambda: sum(1 for _, _, ln in rig.fake.received if ln.startswith("R")) >= reads + 10, 10.0, "ten failed encoder reads")
    t_fault = time.monotonic()
    rig.drive_for(2.0, 0.3)  # full speed asked while the encoders still fail
    log = rig.applied(since=t_fault)
    bound = math.ceil(1.0 * 0.05 * UNITS_PER_M) + 1  # max_accel x period, and a unit of rounding
    print(f"[{fault} R] applied {[(l, r) for _, l, r in log[:8]]} ...; largest step {max(steps(log))} units (bound {bound})")
    assert log and max(steps(rig.applied(since=t_fault - 1.0))) <= bound, f"a step wider than max_accel * period: {log[:10]}"
    assert max(l for _, l, _ in log) >= 0.9 * FULL  # the ramp went on: full speed reached along it
    gw.send_signal(signal.SIGINT)
    assert gw.wait(timeout=10) == 0, gw.output()
    wait_for(lambda: rig.fake.speeds == (0, 0), 2.0, "zero speeds at exit")


@pytest.mark.realtime
@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGQUIT, signal.SIGTERM, signal.SIGINT], ids=lambda s: s.name)
def test_every_stop_signal_leaves_the_wheels_at_zero(rig: Rig, sig: signal.Signals) -> None:
    """SIGHUP (what a dropped SSH session sends) once ended a driving gateway with status -1 and the robot's last
    command D,43203,43203 left running; now it stops as SIGINT does: zero speeds, exit 0."""
    gw = rig.start_at_full_speed()
    t_sig = time.monotonic()
    gw.send_signal(sig)
    rc = gw.wait(timeout=10)
    last = rig.fake.speed_log[-1]
    print(f"[{sig.name}] exit {rc}; the robot's last command {last[1:]} {last[0] - t_sig:.3f} s after the signal")
    assert rc == 0, gw.output()
    wait_for(lambda: rig.fake.speeds == (0, 0), 2.0, f"zero speeds after {sig.name}")
    assert rig.fake.speed_log[-1][1:] == (0, 0)


@pytest.mark.realtime
def test_a_killed_gateway_leaves_its_robot_driving_until_stop_wheels_zeroes_it(rig: Rig) -> None:
    """A gateway SIGKILLed runs no exit: the robot keeps its last speeds (a Khepera III has no deadman of its own;
    measured with bench/estop.py, 5 of 5 still driving after the lab had ended). stop_wheels, what swarm lab now
    calls when a gateway dies, connects to the robot's line and sends zero speeds; read from the robot itself."""
    gw = rig.start_at_full_speed()
    gw.kill()
    gw.wait(timeout=10)
    time.sleep(1.0)  # ten times the deadman's look, twice the cmd_timeout: nothing on the robot's side stops it
    assert rig.fake.speeds[0] >= 0.9 * FULL, f"the robot stopped by itself: {rig.fake.speeds}"
    s = convert({"robot": "r0", "khepera": f"127.0.0.1:{rig.fake.port}"}, GatewaySettings)
    t0 = time.monotonic()
    assert stop_wheels(s, timeout=5.0)
    print(f"[gateway SIGKILLed] stop_wheels: robot at zero {time.monotonic() - t0:.3f} s after the call")
    assert rig.fake.speeds == (0, 0) and rig.fake.speed_log[-1][1:] == (0, 0)


def test_stop_wheels_says_so_when_the_robot_does_not_acknowledge() -> None:
    """A robot that never answers D: stop_wheels gives up after its timeout and returns False (the launcher then says
    the robot is NOT STOPPED), never True for a command nobody confirmed."""
    with FakeKhepera(FakeKheperaSettings(port=0)) as fake, running(fake.serve):
        fake.silent.add("D")
        s = convert({"robot": "r0", "khepera": f"127.0.0.1:{fake.port}"}, GatewaySettings)
        t0 = time.monotonic()
        assert stop_wheels(s, timeout=1.0) is False
        assert 0.9 <= time.monotonic() - t0 < 5.0
        assert any(ln.startswith("D") for _, _, ln in fake.received)  # it was asked, and did not answer
    port = free_tcp_port()  # nobody listening at all
    assert stop_wheels(convert({"robot": "r0", "khepera": f"127.0.0.1:{port}"}, GatewaySettings), timeout=1.0) is False


@pytest.mark.realtime
def test_a_reconnected_robot_is_stopped_before_anything_else(rig: Rig) -> None:
    """A robot keeps its last speeds while its serial line is down; the first command of the new connection is zero
    speeds, before any encoder read or speed from the old ramp."""
    gw = rig.start("--max-accel", "20")
    wait_for(lambda: len(rig.applied()) >= 1, 30.0, "the gateway's first command")
    while rig.fake.speeds[0] < 0.9 * FULL:
        rig.drive_for(0.1, 0.3)
    rig.fake.drop()
    wait_for(lambda: rig.fake.connections >= 2 and any(c == 2 for _, c, _ in rig.fake.received), 15.0, "the gateway's reconnection")
    rig.drive_for(0.5, 0.3)  # twists keep coming: the gateway must still not resume at the old speed
    first = [ln for _, c, ln in rig.fake.received if c == 2][:3]
    print(f"after the reconnection the robot received first: {first}")
    assert first[0] == "D,l0,l0", first
    new = [e for e in rig.fake.speed_log if e[0] > min(t for t, c, _ in rig.fake.received if c == 2)]
    assert new[0][1:] == (0, 0) and max(steps(new)) <= math.ceil(20 * 0.05 * UNITS_PER_M) + 1
    gw.send_signal(signal.SIGINT)
    assert gw.wait(timeout=10) == 0


@pytest.mark.realtime
@pytest.mark.slow
def test_a_slow_robot_is_named_in_one_warning_line(rig: Rig) -> None:
    """A robot answering in 0.35 s (the reply timeout is 0.2 s) was never driven: reconnects every second and only
    the counters said why. Now one warning line names it and the delay measured; with --reply-timeout above the
    delay it is driven."""
    rig.fake.reply_delay = 0.35
    gw = rig.start()
    line = gw.wait_for_line("later than the reply timeout", stream="stderr", timeout=30)
    print(f"warning: {line.strip()}")
    assert "answers" in line and "after 0.3" in line and "--reply-timeout" in line
    wait_for(lambda: rig.fake.connections >= 4, 30.0, "three more connection attempts")
    warned = [ln for ln in gw.lines["stderr"] if "later than the reply timeout" in ln]
    assert len(warned) == 1, warned  # one line, not one per reconnection
    gw.send_signal(signal.SIGINT)
    assert gw.wait(timeout=15) == 0
    n = len(rig.fake.speed_log)
    slow = rig.start("--reply-timeout", "0.6", "--odom-rate", "4", "--max-accel", "20", "--cmd-timeout", "1")
    t_end = time.monotonic() + 30.0
    while not any(l > 0 for _, l, _ in rig.fake.speed_log[n:]):
        assert time.monotonic() < t_end, f"never driven with --reply-timeout 0.6\n{slow.output()}"
        rig.drive_for(0.2, 0.1)
    slow.send_signal(signal.SIGINT)
    assert slow.wait(timeout=15) == 0
    assert "late_replies 0" in slow.output(), slow.output()


def lines_since(fake: FakeKhepera, since: float) -> list[tuple[float, str]]:
    """(monotonic time, command line) of every command the robot read after ``since``."""
    return [(t, ln) for t, _, ln in list(fake.received) if t > since]


@pytest.mark.realtime
def test_a_twist_goes_to_the_wheels_when_it_arrives_not_at_the_next_period(rig: Rig) -> None:
    """A twist waited for the next period's D (up to 1/--odom-rate: 25 ms median at 20 Hz). Now it is sent as it
    arrives. At --odom-rate 1 a twist put 0.2 s after the robot read an R is, by the robot's own log, followed by
    a D at its speed, then the period's D and R: two D's between two R's where the period alone sends one."""
    gw = rig.start("--odom-rate", "1", "--cmd-timeout", "2", "--max-accel", "20")
    wait_for(lambda: sum(ln.startswith("R") for _, _, ln in rig.fake.received) >= 2, 30.0, "two periods")
    n_r = sum(ln.startswith("R") for _, _, ln in rig.fake.received)
    wait_for(lambda: sum(ln.startswith("R") for _, _, ln in rig.fake.received) > n_r, 5.0, "the next encoder read")
    t_r = max(t for t, _, ln in rig.fake.received if ln.startswith("R"))
    time.sleep(0.2)  # mid-period; and max_accel x 0.2 s since the period's D is a step to any speed: the twist's own
    t_put = time.monotonic()
    rig.send(0.1)
    wait_for(lambda: sum(ln.startswith("R") for _, ln in lines_since(rig.fake, t_r)) >= 1, 5.0, "the period's encoder read")
    seen = lines_since(rig.fake, t_r)
    upto = [ln for _, ln in seen[: next(i for i, (_, ln) in enumerate(seen) if ln.startswith("R")) + 1]]
    target = twist_to_wheels(0.1, 0.0)
    print(f"after the R at +0, the twist put at +{t_put - t_r:.4f} s; the robot read {[(round(t - t_r, 4), ln) for t, ln in seen[:4]]}")
    assert upto == [f"D,l{target[0]},l{target[1]}"] * 2 + ["R"], upto
    assert seen[0][0] - t_put < 0.5  # long before the period's D (1 s after the last): sent on arrival
    gw.send_signal(signal.SIGINT)
    assert gw.wait(timeout=10) == 0, gw.output()
    assert "arrival_commands 1," in gw.output(), gw.output()


@pytest.mark.realtime
def test_a_burst_of_twists_is_thinned_to_one_command_per_min_period_and_its_latest_twist(rig: Rig) -> None:
    """Twists at 100 Hz with --min-period 0.3: by the robot's own clock no two D's closer than min_period (less the
    jitter of its reads), every step within max_accel x the time since the previous command (the twists ask for more),
    and the robot ends at the burst's last twist, not an earlier one."""
    gw = rig.start("--odom-rate", "2", "--cmd-timeout", "1", "--min-period", "0.3", "--max-accel", "0.5")
    wait_for(lambda: len(rig.applied()) >= 1, 30.0, "the gateway's first command")
    t0 = time.monotonic()
    u = 0.0
    for k in range(200):
        u = 0.123 if k == 199 else 0.25 * (k % 2)  # full and zero in turn, past what the ramp allows; then one of its own
        rig.send(u)
        time.sleep(0.01)
    t_last = time.monotonic()
    target = twist_to_wheels(u, 0.0)
    wait_for(lambda: rig.fake.speeds == target, 2.0, f"the last twist's speeds {target}")
    d = [(t, ln) for t, ln in lines_since(rig.fake, t0) if ln.startswith("D") and t <= t_last + 0.35]
    gaps = [b[0] - a[0] for a, b in zip(d, d[1:])]
    log = rig.applied(since=t0 - 1.0)
    worst = max(s / (0.5 * min(b[0] - a[0], 0.5) * UNITS_PER_M + 1) for s, a, b in zip(steps(log), log, log[1:]))
    print(f"{len(d)} D's in {t_last - t0 + 0.35:.2f} s for 200 twists; shortest gap {min(gaps):.3f} s; largest step / (max_accel x dt) {worst:.2f}")
    assert min(gaps) >= 0.3 - 0.05, gaps
    assert 5 <= len(d) <= (t_last + 0.35 - t0) / 0.3 + 2, d
    assert 0.9 <= worst <= 1.05  # the limit held and bound; the fake stamps its reads, the gateway its sends: the slack
    gw.send_signal(signal.SIGINT)
    assert gw.wait(timeout=10) == 0, gw.output()


@pytest.mark.realtime
def test_a_non_finite_twist_is_counted_and_the_gateway_drives_on(rig: Rig) -> None:
    """A payload with u = NaN is refused (counted in rejected_twists); the next good twist drives the robot."""
    gw = rig.start("--max-accel", "20")
    wait_for(lambda: len(rig.applied()) >= 1, 30.0, "the gateway's first command")
    bad = msgspec.msgpack.encode({"robot": "r0", "t": time.time(), "seq": 0, "u": math.nan, "omega": 0.0})
    rig.pub.put(bad)
    rig.drive_for(1.0, 0.2)
    assert rig.fake.speeds[0] > 0, gw.output()
    gw.send_signal(signal.SIGINT)
    assert gw.wait(timeout=10) == 0
    assert "rejected_twists 1" in gw.output(), gw.output()


def test_the_commands_as_processes(procs) -> None:  # type: ignore[no-untyped-def]
    """swarm fake-khepera + swarm gateway, as a user runs them: odometry on the bus, a clean exit, counters printed."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    procs.start([*SWARM, "router", "--listen", endpoint]).wait_for_line("listening", timeout=30)
    fake = procs.start([*SWARM, "fake-khepera", "--port", "0"])
    port = int(fake.wait_for_line("listening on", timeout=30).rsplit(":", 1)[1])
    got: list[bytes] = []
    with zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,)))) as s, s.declare_subscriber("swarm/demo/k7/odom", lambda x: got.append(x.payload.to_bytes())):
        gw = procs.start([*SWARM, "gateway", "--robot", "k7", "--khepera", f"127.0.0.1:{port}", "--connect", endpoint, "--mode", "client"])
        wait_for(lambda: len(got) >= 10, 30.0, "odometry from the gateway process")
    gw.send_signal(2)
    assert gw.wait(timeout=10) == 0
    assert "gateway counters:" in gw.output() and "missing_replies 0" in gw.output(), gw.output()
    odom = CODECS["odom"].decode(got[-1], "swarm/demo/k7/odom", __import__("schemas.codec", fromlist=["Rejections"]).Rejections(), robot="k7")
    assert odom is not None and odom.u == 0.0 and odom.x == 0.0  # no twist: the robot stayed where it was
