"""The Khepera III gateway against the fake Khepera: real TCP, a real bus (router + sessions on loopback)."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import msgspec
import pytest
import zenoh

from schemas.codec import CODECS
from schemas.messages import Odometry, Twist
from services.config.runtime import free_tcp_port
from services.config.zenoh_config import ZenohOptions, make_config
from services.real.fake_khepera import FakeKhepera, FakeKheperaSettings
from services.real.gateway import Gateway, GatewaySettings
from services.real.khepera import twist_to_wheels
from waiting import wait_for


@contextmanager
def running(target, *args) -> Iterator[threading.Event]:  # type: ignore[no-untyped-def]
    stop = threading.Event()
    th = threading.Thread(target=target, args=(*args, stop), daemon=True)
    th.start()
    try:
        yield stop
    finally:
        stop.set()
        th.join(timeout=10)
        assert not th.is_alive()


@pytest.fixture
def bus() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with zenoh.open(make_config(ZenohOptions(mode="router", listen=(endpoint,)))):
        with zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,)))) as a, zenoh.open(
            make_config(ZenohOptions(mode="client", connect=(endpoint,)))
        ) as b:
            yield a, b


def test_gateway_drives_stops_reads_encoders_and_reconnects(bus) -> None:  # type: ignore[no-untyped-def]
    gw_session, test_session = bus
    port = free_tcp_port()
    fake = FakeKhepera(FakeKheperaSettings(port=port, encoder_start=2**31 - 3000))  # the encoders wrap during the run
    odoms: list[Odometry] = []
    dec = msgspec.msgpack.Decoder(Odometry)
    settings = GatewaySettings(robot="k1", host="127.0.0.1", port=port, cmd_timeout=0.5, odom_rate=20.0, max_accel=1.0)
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
                time.sleep(0.05)
            # commands stop: zero speeds within cmd_timeout + 100 ms of the last twist
            send(0.1, 0.5)
            t_last = time.monotonic()
            wait_for(lambda: fake.speeds == (0, 0), 3.0, "deadman stop")
            stopped = time.monotonic() - t_last
            print(f"deadman: wheels at zero {stopped:.3f} s after the last twist (cmd_timeout 0.5 s)")
            assert stopped <= 0.5 + 0.1
            assert gw.stats["deadman_stops"] >= 1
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
        # the robot's endpoint went away; another comes up on the same port: the gateway reconnects and drives it
        fake2 = FakeKhepera(FakeKheperaSettings(port=port))
        with fake2, running(fake2.serve):
            wait_for(lambda: gw.stats["reconnects"] >= 1, 15.0, "reconnection")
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


def test_the_commands_as_processes(procs) -> None:  # type: ignore[no-untyped-def]
    """swarm fake-khepera + swarm gateway, as a user runs them: odometry on the bus, a clean exit, counters printed."""
    import sys

    swarm = [sys.executable, "-m", "services.cli"]
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    procs.start([*swarm, "router", "--listen", endpoint]).wait_for_line("listening", timeout=30)
    fake = procs.start([*swarm, "fake-khepera", "--port", "0"])
    port = int(fake.wait_for_line("listening on", timeout=30).rsplit(":", 1)[1])
    got: list[bytes] = []
    with zenoh.open(make_config(ZenohOptions(mode="client", connect=(endpoint,)))) as s, s.declare_subscriber("swarm/demo/k7/odom", lambda x: got.append(x.payload.to_bytes())):
        gw = procs.start([*swarm, "gateway", "--robot", "k7", "--khepera", f"127.0.0.1:{port}", "--connect", endpoint, "--mode", "client"])
        wait_for(lambda: len(got) >= 10, 30.0, "odometry from the gateway process")
    gw.send_signal(2)
    assert gw.wait(timeout=10) == 0
    assert "gateway counters:" in gw.output() and "missing_replies 0" in gw.output(), gw.output()
    odom = CODECS["odom"].decode(got[-1], "swarm/demo/k7/odom", __import__("schemas.codec", fromlist=["Rejections"]).Rejections(), robot="k7")
    assert odom is not None and odom.u == 0.0 and odom.x == 0.0  # no twist: the robot stayed where it was
