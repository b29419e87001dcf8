"""Every child dies with its launcher: ``swarm lab`` (real robots at endpoints of this test, its own dry run, with
and without --connect), ``swarm sim``'s agent hosts and ``swarm sweep``'s Dask workers, each launcher SIGKILLed.

Found by a lab operator: `swarm lab` SIGKILLed with --connect left 6 of its 10 children (fake lab, tracker, both
gateways, sense, simulator) running under PID 1 50 s later, still publishing; without --connect the fake lab kept
its ports and the next `swarm lab --fake` failed. Only agents were tied to their launcher. The fake robots here are
this test's, so what their wheels were last told is read from the robots themselves.
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from labs import example_lab, free_port_run, write_lab
from processes import ProcessTree, children_of, cmdline, reap, subreaper
from waiting import wait_for

from services.config.runtime import free_tcp_port
from services.config.settings import convert
from services.real.fakes.lab import FakeLab, FakeLabSettings

pytestmark = [pytest.mark.slow, pytest.mark.realtime]  # real-time labs and runs of many processes, each launcher killed
SWARM = [sys.executable, "-m", "services.cli"]
UP_WITHIN = 90.0  # [s] eleven fresh interpreters on a loaded 2-core machine
GONE_WITHIN = 10.0  # [s] after the launcher's SIGKILL: a gateway's zero command, every session closed


def lab_file(tmp_path: Path, swistrack: int, khepera_base: int) -> Path:
    """The shipped example at these endpoints, long enough to be killed."""
    return write_lab(tmp_path, example_lab(swistrack, khepera_base, duration=600.0))


@contextmanager
def fake_robots(robots: list[str], poses: dict[str, tuple[float, float, float]]) -> Iterator[FakeLab]:
    """The lab's robots and camera, in this test: the launcher's children drive them."""
    base = free_port_run(len(robots))
    s = convert({"robots": robots, "poses": poses, "swistrack_port": 0, "khepera_ports": {r: base + k for k, r in enumerate(robots)},
                 "ids": {"r0": 8, "r1": 11}, "units": "mm"}, FakeLabSettings)  # fmt: skip
    stop = threading.Event()
    with FakeLab(s, np.random.default_rng(0)) as lab:
        th = threading.Thread(target=lab.serve, args=(stop,), daemon=True)
        th.start()
        try:
            yield lab
        finally:
            stop.set()
            th.join(10)


def kill_and_check(procs, launcher, tree: ProcessTree, what: str) -> dict[int, int]:  # type: ignore[no-untyped-def]
    """SIGKILL the launcher; every process of its tree gone within GONE_WITHIN; their exit statuses (adopted here)."""
    tree.add_tree(launcher.pid)
    children = [pid for pid in tree.known if pid != launcher.pid]
    print(f"\n[{what}] {len(children)} children: " + "; ".join(cmdline(c).split(" -m services.cli ")[-1][:60] for c in children))
    with subreaper():
        launcher.kill()
        t0 = time.monotonic()
        launcher.wait()
        statuses = reap(children, GONE_WITHIN)  # adopted children: their exit statuses
        waited = time.monotonic() - t0
        gone = tree.wait_gone(children, max(0.1, GONE_WITHIN - waited))  # and any that were not adopted (a grandchild)
    left = set(children) - set(gone)
    print(f"[{what}] every child gone {waited:.2f} s after the SIGKILL; exit statuses {sorted(statuses.values())}")
    assert not left, f"{what}: still running {GONE_WITHIN:g} s after the launcher's SIGKILL: {tree.describe(left)}"
    launcher.close_streams()
    return statuses


@pytest.mark.parametrize("connect", [False, True], ids=["embedded-router", "connect"])
def test_a_killed_lab_takes_every_child_with_it_and_the_wheels_stop(procs, tmp_path: Path, connect: bool) -> None:  # type: ignore[no-untyped-def]
    poses = {"r0": (-1.0, -0.8, 0.5), "r1": (1.0, -0.9, 2.0)}
    with fake_robots(["r0", "r1"], poses) as fake:
        ends = fake.endpoints()
        path = lab_file(tmp_path, int(ends["swistrack"].rsplit(":", 1)[1]), int(ends["r0"].rsplit(":", 1)[1]))
        extra: list[str] = []
        if connect:
            endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
            procs.start([*SWARM, "router", "--listen", endpoint]).wait_for_line("listening", timeout=30)
            extra = ["--connect", endpoint]
        lab = procs.start([*SWARM, "lab", str(path), "--out", str(tmp_path / "out"), "--quiet", "--log-level", "info", *extra])
        lab.wait_for_line("every robot seen", stream="stderr", timeout=UP_WITHIN)
        wait_for(lambda: all(k.speeds != (0, 0) for k in fake.kheperas.values()), 30.0, "both real robots driven by their agents")
        tree = ProcessTree()
        statuses = kill_and_check(procs, lab, tree, f"swarm lab{' --connect' if connect else ''}")
        assert len(statuses) >= 9, statuses  # tracker, 2 gateways, sense, simulator, 4 agents
        assert set(statuses.values()) == {1}, f"children of a vanished launcher exit 1: {statuses}"
        for name, k in fake.kheperas.items():
            last = k.speed_log[-1]
            print(f"[lab{' --connect' if connect else ''}] {name}'s last command: D,{last[1]},{last[2]}")
            assert k.speeds == (0, 0) and last[1:] == (0, 0), f"{name} left driving: its last command {last}"


def test_a_killed_dry_run_frees_its_ports_for_the_next(procs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    base, track = free_port_run(2), free_tcp_port()
    path = lab_file(tmp_path, track, base)
    lab = procs.start([*SWARM, "lab", "--fake", str(path), "--out", str(tmp_path / "out"), "--quiet", "--log-level", "info"])
    lab.wait_for_line("every robot seen", stream="stderr", timeout=UP_WITHIN)
    kill_and_check(procs, lab, ProcessTree(), "swarm lab --fake")
    for port in (track, base, base + 1):  # the fake lab's SwisTrack and Khepera ports are free again
        with socket.create_server(("127.0.0.1", port)):
            pass


def test_a_killed_sim_takes_its_agent_hosts_with_it(procs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    sim = procs.start([*SWARM, "sim", "--duration", "600", "--robots", "4", "--agents-per-process", "2", "--out", str(tmp_path / "out"),
                       "--quiet", "--log-level", "info"])  # fmt: skip
    sim.wait_for_line("all 4 agents are up", stream="stderr", timeout=UP_WITHIN)
    hosts = [c for c in children_of(sim.pid) if "--robots" in cmdline(c)]
    assert len(hosts) == 2, [cmdline(c) for c in children_of(sim.pid)]
    statuses = kill_and_check(procs, sim, ProcessTree(), "swarm sim --agents-per-process 2")
    assert [statuses.get(h) for h in hosts] == [1, 1], statuses


def test_a_killed_sweep_leaves_no_dask_worker(procs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    sweep = procs.start([*SWARM, "sweep", "fig6b", "--grid", "agent.walk_sigma=0.05,0.1,0.2,0.3", "--controller", "bayesian", "--runs", "200",
                         "--workers", "2", "--out", str(tmp_path / "sweep")])  # fmt: skip
    # the LocalCluster is up once its two worker processes run (beside multiprocessing's resource tracker) and blocks are done
    sweep.wait_for_line("run/s", stream="stderr", timeout=120)
    kill_and_check(procs, sweep, ProcessTree(), "swarm sweep --workers 2")


def test_a_lab_whose_gateway_is_killed_zeroes_that_robot_itself(procs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """Found with bench/estop.py: a gateway SIGKILLed mid-run (a crash, the OOM killer) runs no exit, and its Khepera
    kept its last wheel speeds, after `swarm lab` had ended too (5 of 5). Now the launcher, seeing the gateway gone,
    sends that robot zero speeds on its serial line itself and says so; the robot's own log has the last word."""
    poses = {"r0": (-1.0, -0.8, 0.5), "r1": (1.0, -0.9, 2.0)}
    with fake_robots(["r0", "r1"], poses) as fake:
        ends = fake.endpoints()
        path = lab_file(tmp_path, int(ends["swistrack"].rsplit(":", 1)[1]), int(ends["r0"].rsplit(":", 1)[1]))
        lab = procs.start([*SWARM, "lab", str(path), "--out", str(tmp_path / "out"), "--quiet", "--log-level", "info"])
        lab.wait_for_line("every robot seen", stream="stderr", timeout=UP_WITHIN)
        r0 = fake.kheperas["r0"]
        wait_for(lambda: r0.speeds != (0, 0), 30.0, "r0 driven by its agent")
        gateway = [p for p in children_of(lab.pid) if "gateway-r0.toml" in cmdline(p)]
        assert len(gateway) == 1, [cmdline(p) for p in children_of(lab.pid)]
        os.kill(gateway[0], signal.SIGKILL)
        t_kill = time.monotonic()
        assert lab.wait(timeout=60) == 1, lab.output()
        out = lab.output()
        print(out[-800:])
        assert "wheels zeroed by swarm lab after their gateway died: r0" in out and "run INCOMPLETE" in out
        zeros = [t for t, left, right in r0.speed_log if t > t_kill and (left, right) == (0, 0)]
        assert zeros and r0.speeds == (0, 0) and r0.speed_log[-1][1:] == (0, 0), r0.speed_log[-5:]
        print(f"[gateway-r0 SIGKILLed] r0 at zero {zeros[0] - t_kill:.3f} s after the kill")
