"""A generated compose swarm on the real Docker engine: it converges, and it survives the faults it should.

Each test writes a compose file with ``swarm compose``, runs ``docker compose up --exit-code-from
simulator`` (or ``docker-compose``) as a user would, injects its fault by killing a container's
process from the host (a crash: the restart policy applies, as it does not to ``docker kill``), reads
the recording back on the host, and takes the project down; no container is left behind. Without a
Docker engine the tests skip, except under CI=true, where that fails.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from services.record.mcap_io import read_records
from tests.docker_env import IMAGE, docker, in_ci

pytestmark = pytest.mark.docker  # builds and runs the project's images: needs the Docker engine

SWARM = [sys.executable, "-m", "services.cli"]


def compose_cli() -> list[str]:
    """``docker compose`` where the plugin exists, else ``docker-compose``: the file works with both."""
    if docker("compose", "version").returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    if in_ci():
        pytest.fail("CI=true and neither `docker compose` nor `docker-compose` is installed", pytrace=False)
    pytest.skip("neither `docker compose` nor `docker-compose` is installed")


class Project:
    """One compose project of a test: generated, brought up in the background, taken down at the end."""

    def __init__(self, tmp_path: Path, *flags: str) -> None:
        self.dir = tmp_path / "swarm"
        self.name = f"swarmtest{uuid.uuid4().hex[:8]}"
        self.cli = compose_cli()
        p = subprocess.run([*SWARM, "compose", "--out", str(self.dir), "--swarm", self.name, *flags], capture_output=True, text=True, timeout=60)
        assert p.returncode == 0, p.stderr
        self.log = self.dir / "up.log"
        self.proc: subprocess.Popen | None = None

    def compose(self, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
        return subprocess.run([*self.cli, "-p", self.name, *args], cwd=self.dir, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)

    def up(self) -> float:
        """Start ``up --exit-code-from simulator``; the wall time [s, Unix] it was started."""
        t = time.time()
        self._out = open(self.log, "w")
        self.proc = subprocess.Popen([*self.cli, "-p", self.name, "up", "--exit-code-from", "simulator"], cwd=self.dir,
                                     stdout=self._out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)  # fmt: skip
        return t

    def wait(self, timeout: float) -> int:
        assert self.proc is not None
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            pytest.fail(f"compose up still running after {timeout:g} s:\n{self.text()[-6000:]}")

    def text(self) -> str:
        return self.log.read_text() if self.log.exists() else ""

    def wait_for(self, needle: str, timeout: float) -> float:
        """Wait until ``needle`` appears in the compose output; the wall time it was seen."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if needle in self.text():
                return time.time()
            if self.proc is not None and self.proc.poll() is not None:
                break
            time.sleep(0.2)
        pytest.fail(f"no {needle!r} in the compose output within {timeout:g} s:\n{self.text()[-6000:]}")

    def containers(self, service: str | None = None) -> list[str]:
        args = ["ps", "--all", "--quiet", "--filter", f"label=com.docker.compose.project={self.name}"]
        if service:
            args += ["--filter", f"label=com.docker.compose.service={service}"]
        return docker(*args).stdout.split()

    def host_pid(self, service: str) -> int:
        (cid,) = self.containers(service)
        return int(docker("inspect", "--format", "{{.State.Pid}}", cid).stdout.strip())

    def exit_codes(self) -> dict[str, int]:
        out = {}
        for cid in self.containers():
            svc, code = docker("inspect", "--format", '{{index .Config.Labels "com.docker.compose.service"}} {{.State.ExitCode}}', cid).stdout.split()
            out[svc] = int(code)
        return out

    def down(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc is not None:
            self._out.close()
        self.compose("down", "--volumes", "--remove-orphans", "--timeout", "10", timeout=180)
        left = self.containers()
        assert left == [], f"containers left behind: {left}"


@pytest.fixture
def project(image, tmp_path: Path):
    made: list[Project] = []

    def make(*flags: str) -> Project:
        made.append(Project(tmp_path, *flags))
        return made[-1]

    try:
        yield make
    finally:
        for p in made:
            p.down()


def poses(path: Path) -> dict[str, np.ndarray]:
    """Per robot, rows of (receive time [s, Unix], x, y) from a recording."""
    rows: dict[str, list] = {}
    for r in read_records(path):
        if r.topic.endswith("/pose"):
            rows.setdefault(r.data["robot"], []).append((r.log_time * 1e-9, r.data["x"], r.data["y"]))
    return {k: np.array(v) for k, v in rows.items()}


def analyze(path: Path, out: Path) -> np.ndarray:
    an = subprocess.run([*SWARM, "analyze", str(path), "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert an.returncode == 0, an.stderr
    return np.loadtxt(out / "rmse.csv", delimiter=",", skiprows=1, usecols=(0, 2))


def test_a_compose_swarm_converges_and_every_container_stops_cleanly(project, tmp_path: Path, capsys) -> None:
    p = project("--robots", "4", "--record", "--duration", "30")
    t_up = p.up()
    rc = p.wait(400)
    t_end = time.time()
    assert rc == 0, p.text()[-6000:]
    assert "run complete" in p.text()
    recording = p.dir / "recordings" / "run.mcap"
    twists = [r.log_time * 1e-9 for r in read_records(recording) if r.topic.endswith("/cmd_vel")]
    assert len(twists) >= 4 * 469  # every step of every agent
    rmse = analyze(recording, tmp_path / "analysis")
    assert rmse[0, 1] > 0.5 and rmse[-1, 1] < 0.3, f"RMSE {rmse[0, 1]:.2f} -> {rmse[-1, 1]:.2f}"
    codes = p.exit_codes()
    assert set(codes) == {"router", "simulator", "recorder", "agent-r0", "agent-r1", "agent-r2", "agent-r3"}
    assert all(c == 0 for c in codes.values()), codes  # agents on the stop tick; router and recorder on SIGTERM
    with capsys.disabled():
        print(f"\ncompose swarm of 4: up -> first twist {min(twists) - t_up:.1f} s; up -> end {t_end - t_up:.1f} s; RMSE {rmse[0, 1]:.2f} -> {rmse[-1, 1]:.3f} m")


def test_the_router_killed_mid_run_comes_back_and_the_run_resumes(project, capsys) -> None:
    p = project("--robots", "4", "--duration", "200")
    p.up()
    p.wait_for("all 4 agents are up", 180)
    time.sleep(3.0)
    os.kill(p.host_pid("router"), signal.SIGKILL)  # a crash: the restart policy brings it back
    killed = time.time()
    rc = p.wait(400)
    text = p.text()
    assert rc == 0, text[-6000:]  # an outage is not the agents' death: the run is complete
    assert "lost the route to the swarm" in text and "resumed" in text, text[-6000:]
    line = next(ln for ln in text.splitlines() if "resumed" in ln and "after the route was lost" in ln)
    with capsys.disabled():
        print(f"\nrouter SIGKILLed at {time.strftime('%H:%M:%S', time.localtime(killed))}: {line.split('WARNING', 1)[-1].strip()}")
    assert "agents dropped" not in text


def test_an_agent_killed_stops_its_robot_and_its_restarted_container_rejoins(project, capsys) -> None:
    p = project("--robots", "4", "--record", "--duration", "200")
    p.up()
    p.wait_for("all 4 agents are up", 180)
    time.sleep(3.0)
    os.kill(p.host_pid("agent-r2"), signal.SIGKILL)
    killed = time.time()
    back = p.wait_for("agent r2 rejoined", 120)
    rc = p.wait(400)
    text = p.text()
    assert rc == 1, text[-6000:]  # the run lost an agent: it says so
    assert "agent r2 left" in text and "run INCOMPLETE: agents dropped: r2" in text
    path = p.dir / "recordings" / "run.mcap"
    per = poses(path)
    gap = lambda rows: rows[(rows[:, 0] > killed + 0.5) & (rows[:, 0] < back - 0.5)]  # noqa: E731
    still, moving = gap(per["r2"]), gap(per["r0"])
    assert len(still) > 5 and np.ptp(still[:, 1:], axis=0).max() < 1e-9, "r2's robot moved without its agent"
    assert len(moving) > 5 and np.ptp(moving[:, 1:], axis=0).max() > 1e-4, "the others stopped too"
    after = [r for r in read_records(path) if r.topic.endswith("/r2/cmd_vel") and r.log_time * 1e-9 > back]
    assert len(after) > 50, "the restarted agent does not drive its robot"
    with capsys.disabled():
        print(f"\nagent r2 SIGKILLed: its container was restarted and rejoined {back - killed:.1f} s later; {len(after)} twists after")


@pytest.mark.parametrize("router", ["swarm", "zenohd"])
def test_two_hosts_cut_apart_for_5_s_converge_after_the_heal(project, request, tmp_path: Path, capsys, router: str) -> None:
    """Two Docker networks, a linked router on each (swarm router, or zenohd), agents split (r1, r3 behind the
    second router); the second router is cut off the routers' link for 5 s, in real time."""
    if router == "zenohd":
        request.getfixturevalue("zenohd_image")
    p = project("--robots", "4", "--hosts", "2", "--realtime", "--record", "--duration", "30", "--router", router)
    p.up()
    p.wait_for("all 4 agents are up", 180)
    time.sleep(2.0)
    (router1,) = p.containers("router-1")
    link = f"{p.name}_link"  # compose names a project's networks <project>_<network>, v1 and v2 alike
    cut = time.time()
    out = docker("network", "disconnect", link, router1)
    assert out.returncode == 0, out.stderr
    time.sleep(5.0)
    healed = time.time()
    out = docker("network", "connect", link, router1)
    assert out.returncode == 0, out.stderr
    rc = p.wait(400)
    assert rc == 0, p.text()[-6000:]
    path = p.dir / "recordings" / "run.mcap"
    twists: dict[str, list[float]] = {}
    for r in read_records(path):
        if r.topic.endswith("/cmd_vel"):
            twists.setdefault(r.data["robot"], []).append(r.log_time * 1e-9)
    for robot in ("r1", "r3"):  # behind the cut router: nothing of theirs reached host 0 while cut
        t = np.array(twists[robot])
        assert not ((t > cut + 0.5) & (t < healed - 0.5)).any(), f"{robot}'s twists crossed the cut"
    back = min(min(t for t in twists[robot] if t > healed) for robot in ("r1", "r3"))
    for robot in ("r0", "r2"):  # on the simulator's host: they went on
        t = np.array(twists[robot])
        assert ((t > cut + 0.5) & (t < healed - 0.5)).sum() > 30
    rmse = analyze(path, tmp_path / "analysis")
    assert rmse[-1, 1] < 0.3, f"final RMSE {rmse[-1, 1]:.2f} m"
    with capsys.disabled():
        print(f"\n{router} routers, two hosts cut apart for {healed - cut:.1f} s: twists from the far host back {back - healed:.1f} s after the heal; "
              f"RMSE {rmse[0, 1]:.2f} -> {rmse[-1, 1]:.3f} m")


def test_a_secure_compose_swarm_converges_and_a_stranger_cannot_join(project, image, tmp_path: Path, capsys) -> None:
    """--secure: mutual TLS, a password per identity and the generated access rules; the swarm still
    converges, and a container without the swarm's credentials on the same network gets nowhere."""
    p = project("--robots", "4", "--record", "--duration", "200", "--secure")
    p.up()
    p.wait_for("all 4 agents are up", 180)
    network = f"{p.name}_default"
    stranger = f"{p.name}-stranger"
    try:
        plain = docker("run", "--rm", "--name", stranger, "--network", network, IMAGE, "status", "--connect", "tcp/router:7447", "--window", "0", timeout=120)
    finally:
        docker("rm", "--force", stranger)
    assert plain.returncode == 1 and "cannot open a zenoh client session" in plain.stdout, plain.stdout + plain.stderr
    # inside robot r0's container: its own key and the read-only status identity's, nobody else's
    (agent0,) = p.containers("agent-r0")
    for folder, own in (("keys", ["r0-key.pem", "status-key.pem"]), ("clients", ["r0.json5", "status.json5"])):
        seen = docker("exec", agent0, "ls", f"/config/secure/{folder}")
        assert seen.returncode == 0 and sorted(seen.stdout.split()) == own, seen.stdout + seen.stderr
    rc = p.wait(400)
    assert rc == 0, p.text()[-6000:]
    rmse = analyze(p.dir / "recordings" / "run.mcap", tmp_path / "analysis")
    assert rmse[-1, 1] < 0.3, f"final RMSE {rmse[-1, 1]:.2f} m"
    with capsys.disabled():
        print(f"\nsecure compose swarm of 4: RMSE {rmse[0, 1]:.2f} -> {rmse[-1, 1]:.3f} m; a plain-tcp stranger refused")
