"""A generated compose swarm on the real Docker engine: it converges, and it survives the faults it should.

Each test writes a compose file with ``swarm compose``, runs it with the ``run.sh`` written beside it
(``up --detach`` under ``docker compose`` or ``docker-compose``, until the simulator exits) as a user would, injects its fault by killing a container's
process from the host (a crash: the restart policy applies, as it does not to ``docker kill``), reads
the recording back on the host, and takes the project down; no container is left behind. Without a
Docker engine the tests skip, except under CI=true, where that fails.

A fault is injected once the run is under way, seen on the bus (``swarm status`` in the simulator's
container shows the robots' twists flowing through the router), never after a guessed sleep; the only
sleep left is a partition's length, which is the fault itself.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from processes import as_user
from services.record.mcap_io import read_records
from tests.docker_env import IMAGE, ROOT, docker, in_ci

pytestmark = pytest.mark.docker  # builds and runs the project's images: needs the Docker engine

SWARM = [sys.executable, "-m", "services.cli"]
USER_UID = 1000  # the unprivileged author of a compose file when the suite runs as root (setpriv: no account needed)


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
    """One compose project of a test: generated, brought up in the background, taken down at the end.

    ``author``: the uid that runs ``swarm compose`` (None: this process). Another uid (a root-run suite
    becoming an unprivileged user) writes into a folder of /tmp it owns; ``docker compose`` itself runs as
    this process, as a user in the docker group would."""

    def __init__(self, tmp_path: Path, *flags: str, author: int | None = None) -> None:
        self.base = tmp_path
        head: list[str] = []
        if author is not None and author != os.geteuid():
            self.base = Path(tempfile.mkdtemp(prefix="swarm-compose-user-"))
            os.chown(self.base, author, author)
            head = as_user(author)
        self.dir = self.base / "swarm"
        self.name = f"swarmtest{uuid.uuid4().hex[:8]}"
        self.cli = compose_cli()
        self.secure = "--secure" in flags
        p = subprocess.run([*head, *SWARM, "compose", "--out", str(self.dir), "--swarm", self.name, *flags],
                           capture_output=True, text=True, timeout=60, cwd=ROOT)  # fmt: skip
        if p.returncode != 0 and self.base != tmp_path:
            shutil.rmtree(self.base)  # never brought up, so down() will not remove it
        assert p.returncode == 0, p.stderr
        self.log = self.dir / "up.log"
        self.proc: subprocess.Popen | None = None

    def compose(self, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
        return subprocess.run([*self.cli, "-p", self.name, *args], cwd=self.dir, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)

    def up(self) -> float:
        """Start ``run.sh`` (as this test's compose tool, under its project name); the wall time [s, Unix] it was started."""
        t = time.time()
        self._out = open(self.log, "w")
        env = {**os.environ, "COMPOSE": " ".join(self.cli), "COMPOSE_PROJECT_NAME": self.name}
        self.proc = subprocess.Popen(["sh", str(self.dir / "run.sh")], cwd=self.dir, env=env,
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

    def twists(self, router: str = "router") -> dict[str, float]:
        """Each robot's cmd_vel rate [Hz] through ``router`` over 1 s, as ``swarm status`` in the simulator's
        container sees it (its image has the command, zenohd's does not; with --secure, as the status identity)."""
        (sim,) = self.containers("simulator")
        where = ["--zenoh-config", "/config/secure/clients/status.json5"] if self.secure else ["--connect", f"tcp/{router}:7447"]
        out = docker("exec", sim, "swarm", "status", *where, "--swarm", self.name, "--window", "1", timeout=60).stdout
        lines = out.splitlines()
        head = next((re.split(r"\s{2,}", ln.strip()) for ln in lines if ln.startswith("swarm ")), None)
        if head is None or "cmd_vel" not in head:
            return {}
        col, robot = head.index("cmd_vel"), head.index("robot")
        rows = [re.split(r"\s{2,}", ln.strip()) for ln in lines if ln.startswith(f"{self.name} ")]
        return {r[robot]: float(r[col].split()[0]) for r in rows if len(r) == len(head) and r[col] != "-"}

    def wait_twists(self, robots: list[str], timeout: float, router: str = "router") -> dict[str, float]:
        """Until every robot's twists flow through ``router`` (the run is under way there); their rates."""
        deadline = time.monotonic() + timeout
        rates: dict[str, float] = {}
        while time.monotonic() < deadline:
            if self.proc is not None and self.proc.poll() is not None:
                break
            rates = self.twists(router)  # each look listens 1 s on the bus: the poll's own pace
            if all(rates.get(r, 0.0) > 0 for r in robots):
                return rates
        pytest.fail(f"twists of {', '.join(robots)} not flowing through {router} within {timeout:g} s (last seen {rates}):\n{self.text()[-6000:]}")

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
        if self.base.name.startswith("swarm-compose-user-"):  # the unprivileged author's folder in /tmp, not pytest's
            shutil.rmtree(self.base)
        assert left == [], f"containers left behind: {left}"


@pytest.fixture
def project(image, tmp_path: Path):
    made: list[Project] = []

    def make(*flags: str, author: int | None = None) -> Project:
        made.append(Project(tmp_path, *flags, author=author))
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
    p.wait_twists(["r0", "r1", "r2", "r3"], 120)  # mid-run: the agents' twists flow through the router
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
    p.wait_twists(["r0", "r1", "r2", "r3"], 120)  # mid-run: r2 drives, and so do the others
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
    second router); the second router is cut off the routers' link for 5 s, in real time. The swarm rides through
    and converges, and the run says what the cut cost: r1's and r3's deadman onsets and lengths in the simulator's
    log, and, their robots held for more than 5 % of the robot-steps, `run INCOMPLETE` with the share (exit 1; once
    it said `run complete`, exit 0, whatever the cut)."""
    if router == "zenohd":
        request.getfixturevalue("zenohd_image")
    p = project("--robots", "4", "--hosts", "2", "--realtime", "--record", "--duration", "30", "--router", router)
    p.up()
    p.wait_for("all 4 agents are up", 180)
    p.wait_twists(["r0", "r1", "r2", "r3"], 120, router="router-0")  # r1's and r3's cross the link to the simulator's host
    (router1,) = p.containers("router-1")
    link = f"{p.name}_link"  # compose names a project's networks <project>_<network>, v1 and v2 alike
    cut = time.time()
    out = docker("network", "disconnect", link, router1)
    assert out.returncode == 0, out.stderr
    time.sleep(5.0)  # the fault itself: the partition lasts 5 s
    healed = time.time()
    out = docker("network", "connect", "--alias", "router-1", link, router1)  # under its name again, as compose attached it
    assert out.returncode == 0, out.stderr
    rc = p.wait(400)
    text = p.text()
    assert rc == 1, text[-6000:]
    share = re.search(r"run INCOMPLETE: robots held by the deadman \(no fresh twist\) for ([\d.]+) % of their steps \(at most 5 %\)", text)
    assert share and 5.0 < float(share.group(1)) < 15.0, text[-6000:]  # two robots of four, about 5 s of 30
    for robot in ("r1", "r3"):
        assert re.search(rf"{robot}: no twist for [\d.]+ s at step \d+: stopped \(deadman\)", text), text[-6000:]
        assert re.search(rf"{robot}: twists again at step \d+, after [\d.]+ s in deadman", text), text[-6000:]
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
              f"RMSE {rmse[0, 1]:.2f} -> {rmse[-1, 1]:.3f} m; robots held by the deadman {share.group(1)} % of their steps")


@pytest.mark.parametrize("author", ["root", "user"])
def test_a_secure_compose_swarm_converges_and_a_stranger_cannot_join(project, image, tmp_path: Path, capsys, author: str) -> None:
    """--secure: mutual TLS, a password per identity and the generated access rules; the swarm still
    converges, and a container without the swarm's credentials on the same network gets nowhere. Written
    by root, the secrets are the images' user's (uid 10001); written by an unprivileged user (uid 1000 from
    a root-run suite), they stay that user's, mode 0600 in 0700 folders, and every container runs as that
    user: the agent reads its own key, the recorder writes the recording as that user."""
    if author == "root" and os.geteuid() != 0:
        pytest.skip(f"the root case needs root; this suite runs as uid {os.geteuid()}")
    uid = 10001 if author == "root" else (USER_UID if os.geteuid() == 0 else os.geteuid())
    p = project("--robots", "4", "--record", "--duration", "200", "--secure", author=None if author == "root" else uid)
    p.up()
    p.wait_for("all 4 agents are up", 180)
    network = f"{p.name}_default"
    stranger = f"{p.name}-stranger"
    try:
        plain = docker("run", "--rm", "--name", stranger, "--network", network, IMAGE, "status", "--connect", "tcp/router:7447", "--window", "0", timeout=120)
    finally:
        docker("rm", "--force", stranger)
    assert plain.returncode == 1 and "cannot open a zenoh client session" in plain.stdout, plain.stdout + plain.stderr
    # inside robot r0's container: its own key and the read-only status identity's, nobody else's, as the containers' user
    (agent0,) = p.containers("agent-r0")
    for folder, own in (("keys", ["r0-key.pem", "status-key.pem"]), ("clients", ["r0.json5", "status.json5"])):
        seen = docker("exec", agent0, "ls", f"/config/secure/{folder}")
        assert seen.returncode == 0 and sorted(seen.stdout.split()) == own, seen.stdout + seen.stderr
    who = docker("exec", agent0, "stat", "-c", "%a %u", "/config/secure/keys/r0-key.pem", "/config/secure/clients/r0.json5")
    me = docker("exec", agent0, "id", "-u")
    assert who.stdout.split("\n")[:2] == [f"600 {uid}"] * 2 and me.stdout.strip() == str(uid), who.stdout + who.stderr + me.stdout
    rc = p.wait(400)
    assert rc == 0, p.text()[-6000:]
    recording = p.dir / "recordings" / "run.mcap"
    assert recording.stat().st_uid == uid  # the recorder ran as the secrets' owner
    key = p.dir / "compose-config" / "secure" / "keys" / "r0-key.pem"
    assert (stat.S_IMODE(key.stat().st_mode), key.stat().st_uid) == (0o600, uid)
    rmse = analyze(recording, tmp_path / "analysis")
    assert rmse[-1, 1] < 0.3, f"final RMSE {rmse[-1, 1]:.2f} m"
    with capsys.disabled():
        print(f"\nsecure compose swarm of 4 written by {author} (containers as uid {uid}): RMSE {rmse[0, 1]:.2f} -> {rmse[-1, 1]:.3f} m; "
              "a plain-tcp stranger refused")


def test_a_compose_swarm_under_seeded_chaos_says_so_converges_and_leaves_nothing(project, tmp_path: Path, capsys) -> None:
    """bench/chaos.py's Docker twin: a real-time compose swarm of 4, recorded, under 45 s of seeded faults, one every
    3-7 s: an agent's container or the router's disconnected from the network for 2-4 s, or its process SIGKILLed
    from the host (a crash: its restart policy brings it back; run.sh does not abort the swarm on the exit, as
    `up --exit-code-from simulator` did). Each kind comes once in a seeded order, then at random. Then 30 s without.
    Every fault shows: in the simulator's log (its robots held by their deadman) and as a gap in the recording; the
    run ends INCOMPLETE (exit 1); the swarm converges after the last fault; `down` leaves no container and no network.
    A container is connected again under its service's name (`--alias`, as compose attached it): without it the
    name `router` resolves no more, so the clients' links survive the cut but no client reconnects after the
    router's next crash, and a restarted agent cannot open its session (seen: a partition does not do that)."""
    import random

    rng = random.Random(5)
    robots = ["r0", "r1", "r2", "r3"]
    kinds = ["disconnect agent", "disconnect router", "crash agent", "crash router"]
    order = rng.sample(kinds, len(kinds))
    p = project("--robots", "4", "--realtime", "--record", "--duration", "100")
    p.up()
    p.wait_for("all 4 agents are up", 180)
    p.wait_twists(robots, 120)
    net = f"{p.name}_default"
    faults: list[tuple[str, str, float, float]] = []  # (kind, robot, start, end) [s, Unix]
    end = time.monotonic() + 45.0
    while time.monotonic() < end:
        time.sleep(rng.uniform(3.0, 7.0))
        kind = order.pop(0) if order else rng.choice(kinds)
        robot = rng.choice(robots)
        service = "router" if kind.endswith("router") else f"agent-{robot}"
        pid = 0
        for _ in range(300):  # a crashed container may still be restarting: its process is the fault's target
            pid = p.host_pid(service)
            if pid > 0:
                break
            time.sleep(0.1)
        assert pid > 0, f"{service} not running again 30 s after its crash"
        t = time.time()
        if kind.startswith("crash"):
            os.kill(pid, signal.SIGKILL)
        else:
            (cid,) = p.containers(service)
            assert docker("network", "disconnect", net, cid).returncode == 0
            time.sleep(rng.uniform(2.0, 4.0))
            assert docker("network", "connect", "--alias", service, net, cid).returncode == 0
        faults.append((kind, robot, t, time.time()))
    rc = p.wait(400)
    text = p.text()
    assert rc == 1 and "run INCOMPLETE" in text, text[-6000:]
    assert len(faults) >= 6 and {k for k, *_ in faults} == set(kinds), faults
    path = p.dir / "recordings" / "run.mcap"
    raw: dict[str, list[float]] = {}
    for r in read_records(path):
        if r.topic.endswith("/cmd_vel"):
            raw.setdefault(r.data["robot"], []).append(r.log_time * 1e-9)
    twists = {r: np.array(sorted(t)) for r, t in raw.items()}
    hits = lambda r: [f for f in faults if f[0].endswith("router") or f[1] == r]  # noqa: E731  # the faults that silence r

    def resumed(r: str, t0: float, t1: float) -> float:
        """When r's twists came back [s, Unix] after the hole that the fault (t0, t1) made in them (there must be one)."""
        t = twists[r]
        holes = np.nonzero((t[1:] > t0) & (t[:-1] < t1 + 5.0) & (np.diff(t) > 0.4))[0]
        assert len(holes), f"fault at {t0:.1f} (to {t1:.1f}): no gap in {r}'s twists\n{faults}"
        return float(t[holes[0] + 1])

    # every fault is a hole in what was recorded of its robot's twists (all robots': the router), and held its robot
    # in deadman (the router's: every robot; a cut does not break its TCP links, so the simulator may hear of no lost
    # route, only of silent robots); a fault that came while its robot was still held by the one before adds no onset
    onsets = {r: len(re.findall(rf"{r}: no twist for [\d.]+ s at step \d+: stopped \(deadman\)", text)) for r in robots}
    recovery: dict[str, list[float]] = {}  # kind -> fault's end to its robots' twists all back [s]
    for kind, robot, t0, t1 in faults:
        recovery.setdefault(kind, []).append(max(resumed(r, t0, t1) for r in (robots if kind.endswith("router") else [robot])) - t1)
    for r in robots:
        episodes, back = 0, -np.inf
        for _, _, t0, t1 in hits(r):
            episodes += t0 > back
            back = max(back, resumed(r, t0, t1))
        assert onsets[r] >= episodes, (r, onsets, episodes, faults)
    for kind, robot, *_ in faults:  # a crashed agent's container came back: the simulator saw it leave and rejoin
        if kind == "crash agent":
            assert f"agent {robot} left" in text and f"agent {robot} rejoined" in text, (kind, robot, text[-6000:])
    rmse = analyze(path, tmp_path / "analysis")
    assert rmse[-1, 1] < 0.3, f"final RMSE {rmse[-1, 1]:.2f} m"
    p.down()
    assert docker("network", "ls", "--quiet", "--filter", f"name={p.name}").stdout.split() == [], "networks left behind"
    with capsys.disabled():
        print(f"\ncompose chaos: {len(faults)} faults ({', '.join(f'{k} {r}' for k, r, *_ in faults)}); twists back after (fault's end ->) "
              + "; ".join(f"{k} p50 {np.median(v):.2f} max {max(v):.2f} s" for k, v in sorted(recovery.items())) + "; "
              f"RMSE {rmse[0, 1]:.2f} -> {rmse[-1, 1]:.3f} m; {next((ln for ln in text.splitlines() if 'run INCOMPLETE' in ln), '')[-200:]}")
