"""``swarm status``: who is alive and how recently each robot's keys carried a message, on a real router."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import zenoh

from services.config.runtime import free_tcp_port
from services.config.zenoh_config import ZenohOptions, make_config
from services.ops.status import StatusBoard, format_board

SWARM = [sys.executable, "-m", "services.cli"]


def test_the_board_groups_tokens_and_messages_by_robot() -> None:
    b = StatusBoard("s1")
    b.token("swarm/s1/r1/alive/agent")
    b.token("swarm/s1/r1/alive/gateway")
    b.token("swarm/s1/r1/alive/agent")  # the query and the history subscriber both report it
    b.token("swarm/s1/world/alive/simulator")
    b.token("swarm/other/r5/alive/agent")  # another swarm: not this survey's
    for i in range(10):
        b.sample("swarm/s1/r1/pose", 100.0 + 0.1 * i)
    b.sample("swarm/s1/r2/cmd_vel", 100.5)
    b.sample("swarm/s1/clock", 100.2)
    b.sample("swarm/s1/r1/nonsense", 100.3)
    rows = {r.robot: r for r in b.rows()}
    assert set(rows) == {"r1", "r2", "world"}
    assert rows["r1"].roles == ["agent", "gateway"] and rows["r1"].messages == {"pose": 10}
    assert rows["r2"].roles == [] and rows["r2"].messages == {"cmd_vel": 1}
    assert rows["world"].roles == ["simulator"] and rows["world"].messages == {"clock": 1}
    assert b.foreign == 2
    assert b.unhealthy(["r1/agent", "world/simulator", "r2/agent", "s1/r1/gateway"], window=0) == [("r2/agent", "no token")]
    # over a window, a health check is about the process's own output: r1's agent has its token but sent no twist
    # (the poses on r1's keys are the simulator's, not its agent's); the simulator's clock is its own
    assert b.unhealthy(["r1/agent", "world/simulator"], window=2.0) == [("r1/agent", "its token is alive, but no cmd_vel of its own in 2 s")]
    text = format_board(b, 2.0, 101.0)
    assert "r1     agent,gateway" in text and "5.0 Hz" in text and "(no token)" in text and "3 processes alive" in text


def test_swarm_status_on_a_live_router(tmp_path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    conf = lambda mode, **kw: make_config(ZenohOptions(mode=mode, **kw))  # noqa: E731
    stop = threading.Event()
    with zenoh.open(conf("router", listen=(endpoint,))), zenoh.open(conf("client", connect=(endpoint,))) as s:
        tokens = [s.liveliness().declare_token(k) for k in ("swarm/st/r0/alive/agent", "swarm/st/r1/alive/agent", "swarm/st/world/alive/simulator",
                                                             "swarm/other/r0/alive/agent")]  # fmt: skip
        pub, cmd, r1_pose = (s.declare_publisher(k) for k in ("swarm/st/r0/pose", "swarm/st/r0/cmd_vel", "swarm/st/r1/pose"))

        def publish() -> None:  # r0's pose and twists at 20 Hz; r1's agent alive but silent (its robot's pose goes on)
            while not stop.wait(0.05):
                for p in (pub, cmd, r1_pose):
                    p.put(b"{}")

        th = threading.Thread(target=publish)
        th.start()
        try:
            ok = subprocess.run([*SWARM, "status", "--connect", endpoint, "--swarm", "st", "--expect", "r0/agent", "--expect", "world/simulator"],
                                capture_output=True, text=True, timeout=60)  # fmt: skip
            missing = subprocess.run([*SWARM, "status", "--connect", endpoint, "--window", "0", "--expect", "st/r2/agent"], capture_output=True, text=True, timeout=60)
            silent = subprocess.run([*SWARM, "status", "--connect", endpoint, "--swarm", "st", "--expect", "r1/agent"], capture_output=True, text=True, timeout=60)
            which = subprocess.run([*SWARM, "status", "--connect", endpoint, "--window", "0", "--expect", "r0/agent"], capture_output=True, text=True, timeout=60)
            wild = subprocess.run([*SWARM, "status", "--connect", endpoint, "--expect", "*/agent"], capture_output=True, text=True, timeout=60)
        finally:
            stop.set()
            th.join()
            for t in tokens:
                t.undeclare()
    assert ok.returncode == 0, ok.stdout + ok.stderr
    lines = {line.split()[1]: line for line in ok.stdout.splitlines() if line.startswith("st ")}
    assert set(lines) == {"r0", "r1", "world"}, ok.stdout
    rate = float(lines["r0"].split()[3])
    assert 10.0 <= rate <= 25.0 and "s ago" in lines["r0"], ok.stdout  # about 20 Hz, recently
    assert lines["r1"].split()[2] == "agent" and lines["r1"].split()[5] == "-", ok.stdout  # alive, its robot's poses, no twist
    assert "3 processes alive" in ok.stdout
    assert missing.returncode == 1 and "not healthy: st/r2/agent (no token)" in missing.stdout, missing.stdout
    # found by a hostile operator: a SIGSTOPped agent's check passed for its robot's messages; another swarm's r0
    # satisfied r0/agent; '*/agent' was accepted and never true
    assert silent.returncode == 1 and "st/r1/agent" not in silent.stdout and "r1/agent (its token is alive, but no cmd_vel" in silent.stdout, silent.stdout
    assert which.returncode == 1 and "r0/agent (alive in several swarms (other, st): give --swarm" in which.stdout, which.stdout
    assert wild.returncode == 2 and "no wildcards" in wild.stderr, wild.stderr


def test_swarm_status_without_a_router_fails_in_one_line() -> None:
    t0 = time.monotonic()
    p = subprocess.run([*SWARM, "status", "--connect", f"tcp/127.0.0.1:{free_tcp_port()}"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 1 and p.stdout.count("\n") == 1 and "cannot open a zenoh client session" in p.stdout, p.stdout + p.stderr
    assert time.monotonic() - t0 < 30
