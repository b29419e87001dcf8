"""Real robots and simulated robots in one swarm: the lab file, the fake lab, and ``swarm lab`` end to end.

The integration tests run ``swarm lab --fake`` as a user would: every part is its own process (fake
Kheperas and a fake SwisTrack, the tracker, the gateways, the simulator, ``swarm sense``, the agents)
on real TCP sockets and a real Zenoh router on loopback, in real time.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import sys
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
from labs import EXAMPLE, example_lab, write_lab

from services.config.lab import Lab, LabError, decode_lab, load_lab
from services.config.settings import convert
from services.launch.lab import fake_ports
from services.real.fakes.lab import FakeLab, FakeLabSettings
from services.real.protocols.swistrack import NmeaParser
from services.real.trackers.swistrack import SwisTrackMapper, TrackerSettings

SWARM = [sys.executable, "-m", "services.cli"]


def example_on_free_ports(**changes: object) -> Lab:
    """The shipped example lab, its endpoints moved to free ports (and any top-level field changed)."""
    return example_lab(**changes)


def last_counters(log: Path, marker: str) -> dict[str, int]:
    """The counters of a process's last status line containing ``marker`` (``name 12`` pairs)."""
    lines = [line for line in log.read_text().splitlines() if marker in line]
    assert lines, f"no line with {marker!r} in {log}:\n{log.read_text()[-3000:]}"
    out = {}
    for item in lines[-1].split(marker, 1)[1].split(","):
        name, _, value = item.strip().rpartition(" ")
        if value.isdigit():
            out[name] = int(value)
    return out


# --------------------------------------------------------------------------- the lab file


def test_the_example_lab_derives_both_scenarios() -> None:
    lab = load_lab(EXAMPLE)
    assert [r.kind for r in lab.robots] == ["real", "real", "sim", "sim"]
    agents, sim = lab.agent_scenario(), lab.sim_scenario()
    assert agents.robot_names() == ["r0", "r1", "r2", "r3"]
    assert sim is not None and sim.robot_names() == ["r2", "r3"]
    assert sim.world.initial_poses == [r.pose for r in lab.simulated()]
    # the agents of real and simulated robots are wired alike: every other robot is a neighbour
    assert agents.agent_wiring("r0")[0] == ["r1", "r2", "r3"]
    assert agents.agent_wiring("r2")[0] == ["r0", "r1", "r3"]
    assert np.allclose(agents.noise_model().covariance, [[0.15**2, 0.0], [0.0, 0.14**2]])


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        ('\n[tracker]\nswistrack = "h:1"\nunits = "cm"\n', "units"),
        ('\nrobots = []\nspeed = 3\n', "unknown field `speed`"),
        ('\n[[robots]]\nname = "a"\nkind = "real"\ntracker_id = 1\n[[robots]]\nname = "b"\nkind = "sim"\npose = [0.0, 0.0, 0.0]\n', "robots[0].khepera"),
        ('\n[[robots]]\nname = "a"\nkind = "real"\nkhepera = "h:1"\n[[robots]]\nname = "b"\nkind = "real"\nkhepera = "h:2"\ntracker_id = 2\n', "robots[0].tracker_id"),
        ('\n[[robots]]\nname = "a"\nkind = "real"\nkhepera = "h:1"\ntracker_id = 2\n[[robots]]\nname = "b"\nkind = "real"\nkhepera = "h:2"\ntracker_id = 2\n', "also a's"),
        ('\n[[robots]]\nname = "a"\nkind = "real"\nkhepera = "h:1"\ntracker_id = 2\n[[robots]]\nname = "b"\nkind = "sim"\npose = [0.0, 0.0, 0.0]\n', "at least 2"),
        ('\n[[robots]]\nname = "a"\nkind = "sim"\n[[robots]]\nname = "b"\nkind = "sim"\npose = [0.0, 0.0, 0.0]\n', "robots[0].pose"),
        ('\n[[robots]]\nname = "a/b"\nkind = "sim"\npose = [0.0, 0.0, 0.0]\n[[robots]]\nname = "b"\nkind = "sim"\npose = [0.0, 0.0, 0.0]\n', "robots[0].name"),
        ('\n[[robots]]\nname = "a"\nkind = "real"\nkhepera = "nowhere"\ntracker_id = 1\n[[robots]]\nname = "b"\nkind = "real"\nkhepera = "h:2"\ntracker_id = 2\n', "HOST:PORT"),
    ],
)
def test_a_lab_file_that_cannot_run_is_refused_with_the_key_named(edit: str, message: str) -> None:
    with pytest.raises(LabError, match=re.escape(message)):
        decode_lab(edit, "lab.toml")


def test_a_dry_run_needs_the_khepera_endpoints_in_a_row() -> None:
    lab = load_lab(EXAMPLE)
    robots = [msgspec.structs.replace(r, khepera="127.0.0.1:5000") if r.name == "r1" else r for r in lab.robots]
    with pytest.raises(LabError, match="r1 is 127.0.0.1:5000"):
        fake_ports(msgspec.structs.replace(lab, robots=robots))
    assert fake_ports(lab) == ("127.0.0.1", 3000, 4000)


def test_swarm_lab_refuses_a_bad_lab_file_in_one_line(tmp_path: Path) -> None:
    import subprocess

    bad = tmp_path / "bad.toml"
    bad.write_text(EXAMPLE.read_text().replace("tracker_id = 11", "tracker_id = 8"))
    p = subprocess.run([*SWARM, "lab", str(bad), "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().count("\n") == 0 and "robots[1].tracker_id: id 8 is also r0's" in p.stderr
    assert not (tmp_path / "out" / "logs").exists()  # nothing started


# --------------------------------------------------------------------------- the fake lab


def _track(lab: FakeLab, layout: str, tracker: dict, seconds: float) -> tuple[list, SwisTrackMapper, NmeaParser]:
    stop = threading.Event()
    th = threading.Thread(target=lab.serve, args=(stop,))
    th.start()
    parser, m = NmeaParser(layout), SwisTrackMapper(convert(tracker, TrackerSettings))
    out = []
    try:
        with socket.create_connection(("127.0.0.1", lab.camera.port), timeout=2) as c:
            c.settimeout(0.5)
            deadline = time.monotonic() + seconds
            while time.monotonic() < deadline:
                for f in parser.feed(c.recv(65536)):
                    out.append(m.map_frame(f))
    finally:
        stop.set()
        th.join(10)
    assert not th.is_alive()
    return out, m, parser


@pytest.mark.parametrize(("layout", "units"), [("2011", "mm"), ("2022", "m")])
def test_the_fake_camera_shows_the_fake_robots_true_poses(layout: str, units: str) -> None:
    truth = {"a": (0.4, -0.3, 1.0), "b": (-1.2, 0.8, -2.9)}
    s = convert(dict(robots=["a", "b"], poses=truth, swistrack_port=0, ids={"a": 8, "b": 11}, layout=layout, units=units, camera_noise=0.005,
                     heading_noise=0.02), FakeLabSettings)  # fmt: skip
    with FakeLab(s, np.random.default_rng(1)) as lab:
        frames, mapper, parser = _track(lab, layout, dict(ids={8: "a", 11: "b"}, units=units, layout=layout), 1.0)
    assert 20 <= len(frames) <= 40  # 30 steps per second
    assert parser.stats["bad_checksum"] == parser.stats["malformed"] == 0
    got = {r: np.array([p[1:] for f in frames for p in f if p[0] == r]) for r in truth}
    for r, (x, y, th) in truth.items():
        assert got[r].shape == (len(frames), 3)
        assert np.allclose(got[r][:, :2].mean(axis=0), (x, y), atol=0.004)  # 30 draws of sigma 5 mm
        assert 0.002 < got[r][:, 0].std() < 0.009  # the camera noise is there, and is what was asked
        assert np.allclose(np.angle(np.exp(1j * (got[r][:, 2] - th))), 0.0, atol=0.1)


def test_anonymous_blobs_are_associated_and_a_hidden_robot_is_lost() -> None:
    truth = {"a": (0.4, -0.3, 1.0), "b": (-1.2, 0.8, -2.9)}
    s = convert(dict(robots=["a", "b"], poses=truth, swistrack_port=0, camera_noise=0.002, hide={"b": (0.3, 5.0)}), FakeLabSettings)
    mapper = dict(associate=True, initial={"a": (0.35, -0.3), "b": (-1.15, 0.85)}, lost_after=10)
    with FakeLab(s, np.random.default_rng(2)) as lab:
        frames, m, _ = _track(lab, "2011", mapper, 1.2)
    first = {p[0]: p for p in frames[0]}
    assert first["a"][1] == pytest.approx(0.4, abs=0.01) and first["b"][1] == pytest.approx(-1.2, abs=0.01)
    assert all("b" not in {p[0] for p in f} for f in frames[15:])  # hidden from 0.3 s on
    assert m.stats["lost_robots"] == 1 and m.stats["unassociated"] == 0


# --------------------------------------------------------------------------- swarm lab, end to end


def run_lab(procs, tmp_path: Path, lab: Lab, *extra: str, timeout: float = 240.0):
    path = write_lab(tmp_path, lab)
    out = tmp_path / "out"
    p = procs.start([*SWARM, "lab", str(path), "--fake", "--out", str(out), "--quiet", *extra])
    try:
        rc = p.wait(timeout)
    except Exception:
        pytest.fail(f"swarm lab still running after {timeout:g} s:\n{p.output()}")
    p.close_streams()
    return rc, p, out


@pytest.mark.realtime
@pytest.mark.slow
def test_a_mixed_swarm_of_fake_real_and_simulated_robots_converges(procs, tmp_path: Path) -> None:
    lab = example_on_free_ports(duration=45.0)
    rc, p, out = run_lab(procs, tmp_path, lab, "--record", str(tmp_path / "lab.mcap"))
    text = p.output()
    assert rc == 0, text
    assert "run complete" in text
    # RMSE from the poses (real robots' from the camera, simulated ones' from the simulator) below 0.3 m in 60 s
    rows = np.loadtxt(out / "rmse.csv", delimiter=",", skiprows=1, usecols=(0, 2))
    t, rmse = rows[:, 0], rows[:, 1]
    assert rmse[0] > 1.0 and t[-1] > 40.0
    assert rmse[t <= 60.0].min() < 0.3 and rmse[-1] < 0.3, f"RMSE {rmse[0]:.2f} -> {rmse[-1]:.2f}\n{text}"
    # the real robots were driven through their gateways, from their agents' twists, and tracked
    for r in ("r0", "r1"):
        gw = last_counters(out / "logs" / f"gateway-{r}.log", "gateway counters:")
        assert gw["twists"] > 200 and gw["missing_replies"] == 0 and gw["odometry"] > 500, gw
        # the agents ask 0.3 m/s from standstill at once: the drive model's acceleration limit ramps it
        assert gw["limited_commands"] >= 3 and gw["deadman_stops"] == 0, gw
    tracker = (out / "logs" / "tracker.log").read_text()
    assert "unknown_ids 0" in tracker and "nmea_bad_checksum 0" in tracker
    # every agent saw readings of its three neighbours, made by swarm sense from the poses
    for r in ("r0", "r1", "r2", "r3"):
        agent = last_counters(out / "logs" / f"{r}.log", ": final")
        assert agent["readings"] > 20 and agent["missed periods"] < agent["periods"] * 0.05, agent
    # recorded: swarm analyze gives the same kind of curve from the recording
    import subprocess

    an = subprocess.run([*SWARM, "analyze", str(tmp_path / "lab.mcap"), "--out", str(tmp_path / "an")], capture_output=True, text=True, timeout=120)
    assert an.returncode == 0, an.stderr
    assert "poses from sim, tracker: aligned on the recorder's receive times" in an.stdout
    rec = np.loadtxt(tmp_path / "an" / "rmse.csv", delimiter=",", skiprows=1, usecols=(0, 2))
    assert rec[0, 1] > 1.0 and rec[-1, 1] < 0.3
    sources = {}
    from services.record.mcap_io import read_records

    for r in read_records(tmp_path / "lab.mcap"):
        if r.topic.endswith("/pose"):
            sources[r.data["robot"]] = r.data["source"]
    assert sources == {"r0": "tracker", "r1": "tracker", "r2": "sim", "r3": "sim"}


@pytest.mark.realtime
@pytest.mark.slow
def test_basic_robots_stop_on_readings_lost_with_probability_0_7_and_start_again(procs, tmp_path: Path) -> None:
    """A board that misses readings: Basic robots stop once every estimate is older than 2 s, and go on at the next reading."""
    lab = example_on_free_ports(duration=25.0, controller="basic")
    lab = msgspec.structs.replace(lab, sensing=msgspec.structs.replace(lab.sensing, drop_prob=0.7))
    rc, p, out = run_lab(procs, tmp_path, lab)
    assert rc == 0, p.output()
    for r in ("r0", "r1", "r2", "r3"):
        c = last_counters(out / "logs" / f"{r}.log", ": final")
        # counted by each agent: it stood still on stale estimates, and started again on a fresh reading
        assert c["stale stops"] >= 1 and c["restarts"] >= 1 and c["stopped steps"] > 0, (r, c)
    sense = last_counters(out / "logs" / "sense.log", "sense counters:")
    assert sense["dropped"] > sense["readings"], sense
    assert last_counters(out / "logs" / "tracker.log", "tracker counters:")["lost_robots"] == 0


@pytest.mark.realtime
@pytest.mark.slow
def test_a_tracked_robot_hidden_for_3_s_stops_and_starts_again(procs, tmp_path: Path) -> None:
    """The camera loses r0 for 3 s: no pose, so no reading by or of it (stale poses); its Basic agent's every
    estimate is older than 2 s before the 3 s are over, so it stops, and a reading after the robot is seen again
    starts it (the others keep two fresh neighbours: not asserted, a reading may be 2 s apart)."""
    lab = example_on_free_ports(duration=30.0, controller="basic")
    lab = msgspec.structs.replace(lab, fake=msgspec.structs.replace(lab.fake, hide={"r0": (15.0, 3.0)}))
    rc, p, out = run_lab(procs, tmp_path, lab)
    assert rc == 0, p.output()
    c = last_counters(out / "logs" / "r0.log", ": final")
    assert c["stale stops"] >= 1 and c["restarts"] >= 1 and c["stopped steps"] > 0, c
    tracker = last_counters(out / "logs" / "tracker.log", "tracker counters:")
    assert tracker["lost_robots"] == 1, tracker  # r0, unseen for 90 frames
    sense = last_counters(out / "logs" / "sense.log", "sense counters:")
    assert sense["stale_poses"] > 0 and sense["dropped"] == 0, sense


def test_a_lab_process_that_dies_ends_the_run_incomplete(procs, tmp_path: Path) -> None:
    lab = example_on_free_ports(duration=120.0)
    path = write_lab(tmp_path, lab)
    out = tmp_path / "out"
    p = procs.start([*SWARM, "lab", str(path), "--fake", "--out", str(out), "--quiet", "--log-level", "info"])
    deadline = time.monotonic() + 90
    log = out / "logs" / "gateway-r1.log"
    while time.monotonic() < deadline and not (log.exists() and "gateway r1:" in log.read_text()):
        time.sleep(0.2)
    pid = _pid_of("gateway-r1.toml")  # r1's gateway: `swarm gateway --settings <the run's private folder>/gateway-r1.toml`
    assert pid is not None
    args = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    private = Path(args[args.index(b"--settings") + 1].decode()).parent  # every process of this lab reads a file in it
    os.kill(pid, signal.SIGKILL)
    rc = p.wait(60)
    p.close_streams()
    text = p.output()
    assert rc == 1, text
    assert "run INCOMPLETE: exited during the run: gateway-r1 (status -9)" in text
    assert _pid_of(str(private), missing_ok=True) is None  # every process of the lab is gone


def _pid_of(needle: str, missing_ok: bool = False) -> int | None:
    for line in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            args = line.read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if needle in args and "pytest" not in args:
            return int(line.parent.name)
    if missing_ok:
        return None
    pytest.fail(f"no process with {needle!r}")



def test_a_real_robot_sets_its_own_gateway_fields_and_board_and_every_child_gets_them_whole(tmp_path: Path) -> None:
    """Once a lab file could not set a robot's wheel signs, motor units or range-and-bearing board (the launcher
    rendered a few fields into flags); now a robot's own `gateway` table goes over `[gateway]`, its `rab` is its
    board, and the settings file its gateway reads back is the whole of it."""
    from services.config.settings import load_settings
    from services.real.gateways.khepera import GatewaySettings

    text = EXAMPLE.read_text().replace(
        'khepera = "127.0.0.1:4001"',
        'khepera = "127.0.0.1:4001"\nfirmware3 = true\ngateway = { left_sign = -1, reply_timeout = 0.5 }\nrab = { endpoint = "127.0.0.1:4100", ids = { 3 = "r0" } }',
    ).replace("[gateway]\n", "[gateway]\nmax_accel = 0.5\n")
    lab = decode_lab(text, "lab.toml")
    r0, r1 = lab.real()
    g0, g1 = lab.gateway_settings(r0), lab.gateway_settings(r1)
    assert (g0.left_sign, g0.reply_timeout, g0.units_per_mms, g0.rab) == (1, 0.2, 144.01, None)
    assert (g1.left_sign, g1.reply_timeout, g1.units_per_mms, g1.max_accel) == (-1, 0.5, 218.72, 0.5) and g0.max_accel == 0.5
    assert g1.rab is not None and (g1.rab.endpoint, g1.rab.ids) == ("127.0.0.1:4100", {3: "r0"})
    from services.config.settings import write_settings

    assert load_settings(write_settings(g1, tmp_path / "gw.toml"), GatewaySettings) == g1
    with pytest.raises(LabError, match=re.escape("robots[1].gateway") + ".*cmd_timeout"):
        decode_lab(text.replace("left_sign = -1", "cmd_timeout = 9.0"), "lab.toml")
    with pytest.raises(LabError, match=re.escape("robots[1].gateway") + ".*unknown field `wheel_sign`"):
        decode_lab(text.replace("left_sign = -1", "wheel_sign = -1"), "lab.toml")
