"""Refusals, from the outside: runs that share a folder, a router or a robot; unusable paths and recordings;
durations and names that cannot work. Every refusal is one ``swarm <command>: error:`` line on stderr
(a usage block before it for a flag error), exit status 2, no traceback, nothing started and nothing
left behind. Real processes and real Zenoh on 127.0.0.1; in-process ``main`` where no process is needed."""

from __future__ import annotations

import logging
import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import msgspec
import pytest
import zenoh

from services.cli import main
from services.config.runtime import STOP_SIGNALS, free_tcp_port
from services.config.scenario import PROFILES
from services.config.zenoh_config import ZenohOptions, make_config
from services.record.mcap_io import read_records
from services.launch import context
from services.launch import sim as launch_sim
from waiting import wait_until_matched

SWARM = [sys.executable, "-m", "services.cli"]
REFUSE_WITHIN = 3.0  # [s] a run refused before it starts anything returns this fast
SHORT = "8"  # [s] simulated: a lockstep run of ~125 steps, well under a second of stepping
SIDE_BY_SIDE = "20"  # [s] simulated: long enough for two runs started together to step at the same time


ATTEMPTS = 4  # second agents / simulators tried one after the other: the liveliness check may race the session's start


def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_tcp_port()}"


# ------------------------------------------------------------------ in-process commands


@dataclass
class Result:
    argv: list[str]
    rc: int
    out: str
    err: str
    seconds: float

    @property
    def err_lines(self) -> list[str]:
        return [ln for ln in self.err.splitlines() if ln.strip()]  # splitlines: a progress bar's \r ends a line too


@contextmanager
def process_logging() -> Iterator[None]:
    """Logging as in a fresh ``swarm`` process: no handler on the root logger, so the command's
    ``setup_logging`` (basicConfig) writes to this stderr (capsys) as it would to a terminal."""
    root = logging.getLogger()
    saved, level = root.handlers[:], root.level
    root.handlers = []
    try:
        yield
    finally:
        root.handlers = saved
        root.setLevel(level)


def swarm(capsys: pytest.CaptureFixture[str], *argv: str) -> Result:
    """``swarm ARGV`` in this process: exit status (argparse's SystemExit included), stdout, stderr, seconds."""
    capsys.readouterr()
    t0 = time.monotonic()
    with process_logging():
        try:
            rc = main(list(argv))
        except SystemExit as exc:
            rc = 0 if exc.code is None else exc.code if isinstance(exc.code, int) else 2
    seconds = time.monotonic() - t0
    out, err = capsys.readouterr()
    res = Result(list(argv), rc, out, err, seconds)
    with capsys.disabled():
        lines = res.err_lines
        shown = "(nothing)" if not lines else lines[-1] if len(lines) == 1 or lines[0].startswith("usage:") else f"{len(lines)} lines {lines!r}"
        print(f"\nswarm {' '.join(argv)}\n  -> exit {rc} in {seconds:.2f} s; stderr: {shown}")
    return res


def assert_refused(res: Result, command: str, *needles: str, flag_error: bool = False) -> str:
    """Exit 2, no traceback, one ``swarm <command>: error:`` line (after argparse's usage block for a flag error)."""
    assert res.rc == 2, f"exit {res.rc}, expected 2\nstdout: {res.out}\nstderr: {res.err}"
    assert "Traceback" not in res.err and "Traceback" not in res.out, res.err
    lines = res.err_lines
    prefix = f"swarm {command}: error:"
    if flag_error:
        assert lines and lines[0].startswith(f"usage: swarm {command}"), res.err
        assert lines[-1].startswith(prefix), res.err
        assert sum(ln.startswith("swarm ") for ln in lines) == 1, res.err  # the usage block, then one error line
    else:
        assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}:\n{res.err}"
        assert lines[0].startswith(prefix), res.err
    for needle in needles:
        assert needle in lines[-1], f"{needle!r} not in {lines[-1]!r}"
    return lines[-1]


def tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) + ("/" if p.is_dir() else "") for p in root.rglob("*")}


@pytest.fixture(autouse=True)
def in_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Every test runs in its tmp folder (default outputs such as out/sim land there, never in the clone),
    and in-process commands' signal handlers (stop_on_signals) are undone afterwards."""
    monkeypatch.chdir(tmp_path)
    handlers = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    yield
    for s, h in handlers.items():
        signal.signal(s, h)


@pytest.fixture
def nothing_starts(monkeypatch: pytest.MonkeyPatch) -> None:
    """A refused ``swarm sim`` must refuse before it opens a Zenoh session, a recorder or an agent process."""

    def started(what: str):
        def boom(*a: object, **k: object) -> None:
            raise AssertionError(f"a refused run started {what}")

        return boom

    monkeypatch.setattr(context, "session", started("a zenoh session"))
    monkeypatch.setattr(context, "ChildProcesses", started("child processes"))
    monkeypatch.setattr(context, "RecorderThread", started("a recorder"))


# ------------------------------------------------------------------ 1. concurrent runs


def test_a_second_run_on_the_same_folder_is_refused_unless_forced(tmp_path: Path, procs, capsys: pytest.CaptureFixture[str], monkeypatch) -> None:
    same = tmp_path / "same"
    first = procs.start([*SWARM, "sim", "--out", str(same), "--duration", "3000", "--seed", "5"])
    first.wait_for_line("RMSE=", stream="stderr", timeout=90)  # stepping: the folder's lock is held

    with monkeypatch.context() as m:  # the refused run starts nothing
        m.setattr(context, "session", lambda *a, **k: pytest.fail("the refused run opened a zenoh session"))
        m.setattr(context, "ChildProcesses", lambda *a, **k: pytest.fail("the refused run started agents"))
        refused = swarm(capsys, "sim", "--out", str(same), "--duration", SHORT, "--seed", "1")
    # exit status and message first; the one-line form is checked last, so the --force case runs either way
    assert refused.rc == 2 and "Traceback" not in refused.err, refused.err
    assert f"output folder {same} is in use by another run (pid {first.pid})" in refused.err, refused.err
    assert refused.seconds < REFUSE_WITHIN
    assert first.poll() is None, first.output()

    forced = swarm(capsys, "sim", "--out", str(same), "--force", "--duration", SHORT, "--seed", "1", "--quiet")
    assert forced.rc == 0 and "run complete" in forced.out, forced.out + forced.err
    still_running = first.poll() is None
    first.send_signal(signal.SIGINT)
    rc_first = first.wait(timeout=30)
    with capsys.disabled():
        print(f"first run pid {first.pid} stepping; second run: exit {refused.rc}, stderr lines {refused.err_lines!r}")
        print(f"with --force: exit {forced.rc}, last line {forced.out.strip().splitlines()[-1]!r}; "
              f"first run still running then: {still_running}; first run after SIGINT: exit {rc_first}")  # fmt: skip
    assert still_running
    assert_refused(refused, "sim", str(same), "in use by another run", f"pid {first.pid}")


@pytest.mark.slow
def test_two_runs_side_by_side_each_give_their_solo_numbers(tmp_path: Path, procs) -> None:
    seeds = (11, 12)

    def sim(out: Path, seed: int):  # type: ignore[no-untyped-def]
        return procs.start([*SWARM, "sim", "--out", str(out), "--duration", SIDE_BY_SIDE, "--seed", str(seed)])

    together = {s: sim(tmp_path / f"together-{s}", s) for s in seeds}
    ended: dict[int, float] = {}
    waiters = [threading.Thread(target=lambda s=s, p=p: (p.wait(), ended.__setitem__(s, time.monotonic()))) for s, p in together.items()]
    for w in waiters:
        w.start()
    stepping = {}
    for s, p in together.items():
        p.wait_for_line("RMSE=", stream="stderr", timeout=90)
        stepping[s] = time.monotonic()  # at or after this run's first progress line
    for w in waiters:
        w.join(timeout=120)
    for s, p in together.items():
        assert p.returncode == 0 and "run complete" in p.output(), p.output()
    a, b = seeds
    overlapped = stepping[a] < ended[b] and stepping[b] < ended[a]

    solo = {}
    for s in seeds:  # one at a time
        p = sim(tmp_path / f"solo-{s}", s)
        assert p.wait(timeout=120) == 0, p.output()
        solo[s] = (tmp_path / f"solo-{s}" / "rmse.csv").read_text()
    print(f"\nside by side: both stepping at once: {overlapped}; exits {[p.returncode for p in together.values()]}")
    for s in seeds:
        mine = (tmp_path / f"together-{s}" / "rmse.csv").read_text()
        print(f"seed {s}: rmse.csv side by side {len(mine.splitlines())} rows, identical to its solo run: {mine == solo[s]}")
        assert mine == solo[s], f"seed {s}: the side-by-side run's rmse.csv differs from its solo run"
    assert solo[a] != solo[b], "two seeds, two different runs"
    assert overlapped, "the two runs did not step at the same time (machine too slow for SIDE_BY_SIDE?)"


# ------------------------------------------------------------------ 2. two swarms on one router


@pytest.mark.slow
def test_two_swarms_share_one_router_and_a_swarm_has_one_simulator(tmp_path: Path, procs) -> None:
    ep = endpoint()
    router = procs.start([*SWARM, "router", "--listen", ep])
    router.wait_for_line("listening")

    def sim(*extra: str):  # type: ignore[no-untyped-def]
        return procs.start([*SWARM, "sim", "--duration", SHORT, "--quiet", *extra])

    swarms = {name: sim("--connect", ep, "--swarm", name, "--out", str(tmp_path / name)) for name in ("a", "b")}
    firsts = {name: p.wait_for_line("swarm sim:") for name, p in swarms.items()}
    for name, p in swarms.items():
        rc = p.wait(timeout=120)
        print(f"\nswarm {name} on {ep}: exit {rc}; first line {firsts[name].strip()!r}; last {p.lines['stdout'][-1].strip()!r}")
        assert rc == 0 and "run complete" in p.output(), p.output()
        assert f"swarm {name}" in firsts[name] and f"joining {ep}" in firsts[name]

    # default names: a fresh one with the embedded router, demo when joining one
    fresh = sim("--out", str(tmp_path / "fresh"))
    demo = sim("--connect", ep, "--out", str(tmp_path / "demo"))
    first_fresh, first_demo = fresh.wait_for_line("swarm sim:"), demo.wait_for_line("swarm sim:")
    rc_fresh, rc_demo = fresh.wait(timeout=120), demo.wait(timeout=120)
    print(f"no --swarm, embedded router (pid {fresh.pid}): exit {rc_fresh}: {first_fresh.strip()!r}")
    print(f"no --swarm, --connect: exit {rc_demo}: {first_demo.strip()!r}")
    assert rc_fresh == 0 and f"swarm sim-{fresh.pid}," in first_fresh and "embedded router" in first_fresh, fresh.output()
    assert rc_demo == 0 and "swarm demo," in first_demo, demo.output()

    # one simulator per swarm
    simulator = [*SWARM, "simulator", "--connect", ep, "--swarm", "a", "--duration", SHORT]
    holder = procs.start(simulator)
    holder.wait_for_line("simulator up", stream="stderr")
    for attempt in range(1, ATTEMPTS + 1):  # a uniqueness check must hold every time
        second = procs.start(simulator)
        rc = second.wait(timeout=30)
        err = [ln.strip() for ln in second.lines["stderr"] if ln.strip()]
        print(f"second simulator of swarm a, attempt {attempt}: exit {rc}; stderr {err}")
        assert rc == 2 and len(err) == 1, second.output()
        assert err[0].startswith("swarm simulator: error:") and "already running" in err[0], second.output()
    other = procs.start([*SWARM, "simulator", "--connect", ep, "--swarm", "b", "--duration", SHORT])
    other.wait_for_line("simulator up", stream="stderr")  # swarm b has no simulator: accepted
    print("a simulator of swarm b: up")
    assert holder.poll() is None, holder.output()
    for p in (holder, other):
        p.send_signal(signal.SIGINT)
        print(f"simulator pid {p.pid} after SIGINT: exit {p.wait(timeout=30)}")


# ------------------------------------------------------------------ 3. two agents for one robot


def test_a_second_agent_for_one_robot_is_refused(procs) -> None:
    ep = endpoint()
    router = procs.start([*SWARM, "router", "--listen", ep])
    router.wait_for_line("listening")

    def agent(robot: str):  # type: ignore[no-untyped-def]
        return procs.start([*SWARM, "agent", "--robot", robot, "--connect", ep])

    first = agent("r2")
    first.wait_for_line("agent up", stream="stderr")
    third = agent("r3")  # another robot: accepted
    up = third.wait_for_line("agent up", stream="stderr").strip()
    third.send_signal(signal.SIGINT)
    rc3 = third.wait(timeout=30)
    print(f"\nagent for r3 while r2 runs: {up!r}; after SIGINT exit {rc3}")
    assert rc3 == 0, third.output()
    for attempt in range(1, ATTEMPTS + 1):  # a uniqueness check must hold every time, not on a lucky start
        second = agent("r2")
        said = second.wait_for_line("", stream="stderr", timeout=30).strip()  # its first line: a refusal, or "agent up"
        print(f"\nsecond agent for r2, attempt {attempt}: first stderr line {said!r}")
        assert "agent up" not in said, f"attempt {attempt}: a second agent for r2 started while the first runs:\n{second.output()}"
        rc = second.wait(timeout=30)
        err = [ln.strip() for ln in second.lines["stderr"] if ln.strip()]
        print(f"second agent for r2, attempt {attempt}: exit {rc}; stderr {err}")
        assert rc == 2 and len(err) == 1 and err[0].startswith("swarm agent: error:") and "already running" in err[0], second.output()
    assert first.poll() is None, first.output()


# ------------------------------------------------------------------ 4. bad paths


def _file(tmp: Path) -> Path:
    f = tmp / "a-file"
    f.write_text("not a folder\n")
    return f


BAD_PATHS = {
    # name: (argv from tmp, command, needle in the line)
    "record-to-a-folder": (lambda t: ["sim", "--out", str(t / "out"), "--record", str((t / "dir").mkdir() or t / "dir")], "sim", "a folder"),
    "record-to-dev-full": (lambda t: ["sim", "--out", str(t / "out"), "--record", "/dev/full"], "sim", "not a regular file"),
    "record-through-a-file": (lambda t: ["sim", "--out", str(t / "out"), "--record", str(_file(t) / "run.mcap")], "sim", "a file is in the way"),
    "record-deeper-through-a-file": (lambda t: ["sim", "--out", str(t / "out"), "--record", str(_file(t) / "sub" / "run.mcap")], "sim", "Not a directory"),
    "out-to-dev-full": (lambda t: ["sim", "--out", "/dev/full"], "sim", "/dev/full"),
    "out-through-a-file": (lambda t: ["sim", "--out", str(_file(t) / "sub")], "sim", "Not a directory"),
    "out-is-a-file": (lambda t: ["sim", "--out", str(_file(t))], "sim", "a file is in the way"),
    "swarm-record-to-a-folder": (lambda t: ["record", str((t / "dir").mkdir() or t / "dir")], "record", "a folder"),
    "recover-a-missing-file": (lambda t: ["record", "--recover", str(t / "missing.mcap"), str(t / "fixed.mcap")], "record", "no such file"),
}


@pytest.mark.parametrize("case", list(BAD_PATHS))
def test_unusable_paths_are_refused_before_anything_starts(case: str, tmp_path: Path, capsys, nothing_starts) -> None:
    build, command, needle = BAD_PATHS[case]
    argv = build(tmp_path)
    before = tree(tmp_path)
    res = swarm(capsys, *argv)
    line = assert_refused(res, command, needle)
    assert res.seconds < REFUSE_WITHIN
    after = tree(tmp_path)
    new = sorted(after - before)
    with capsys.disabled():
        print(f"  {case}: {line}\n  new paths under the tmp folder: {new or 'none'}")
    assert not [p for p in new if not p.endswith("/")], f"files left behind: {new}"
    assert not (tmp_path / "fixed.mcap").exists()
    assert not any(any((tmp_path / p).iterdir()) for p in new if p.endswith("/")), f"a created folder is not empty: {new}"


def test_a_read_only_place_is_refused(tmp_path: Path, procs, capsys, nothing_starts) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    mount = procs.start(["mount", "-t", "tmpfs", "-o", "ro", "tmpfs", str(ro)])
    rc = mount.wait(timeout=30)
    if rc != 0:
        pytest.skip(f"cannot mount a read-only tmpfs here (mount exit {rc}: {mount.output()}): the read-only case is not tested")
    try:
        assert not ro.joinpath("probe").exists()
        with pytest.raises(OSError):  # as root, only the mount makes it read-only
            ro.joinpath("probe").write_text("x")
        cases = [
            (["sim", "--out", str(tmp_path / "out"), "--record", str(ro / "run.mcap")], "sim"),
            (["sim", "--out", str(ro / "out")], "sim"),
            (["sim", "--out", str(ro)], "sim"),
            (["record", str(ro / "run.mcap")], "record"),
        ]
        for argv, command in cases:
            res = swarm(capsys, *argv)
            line = assert_refused(res, command, "Read-only file system")
            assert res.seconds < REFUSE_WITHIN
            assert list(ro.iterdir()) == []
            with capsys.disabled():
                print(f"  read-only tmpfs: {line}")
    finally:
        umount = procs.start(["umount", str(ro)])
        assert umount.wait(timeout=30) == 0, umount.output()


# ------------------------------------------------------------------ 5. bad recordings


def recovered_poses(path: Path) -> int:
    try:
        return sum(1 for r in read_records(path, recover=True) if r.topic.endswith("/pose"))
    except ValueError:  # nothing readable yet
        return 0


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory, module_procs) -> dict[str, Path]:
    """A real recording and broken files: empty, a folder, not MCAP, truncated, and one whose recorder was SIGKILLed."""
    from schemas.codec import encode
    from schemas.messages import Pose

    d = tmp_path_factory.mktemp("recordings")
    scn = msgspec.structs.replace(PROFILES["fig6b"], runs=1, duration=float(SHORT))
    launch_sim.launch(launch_sim.LaunchSettings(scenario=scn, out=d / "run", record=d / "run.mcap"), threading.Event())
    files = {"real": d / "run.mcap", "empty": d / "empty.mcap", "folder": d / "folder.mcap", "not-mcap": d / "notes.mcap", "truncated": d / "half.mcap"}
    files["empty"].write_bytes(b"")
    files["folder"].mkdir()
    files["not-mcap"].write_text("time,controller,mean,std\n0.0,bayesian,1.0,0.0\n")
    data = files["real"].read_bytes()
    files["truncated"].write_bytes(data[: len(data) // 2])

    ep = endpoint()
    router = module_procs.start([*SWARM, "router", "--listen", ep])
    router.wait_for_line("listening")
    killed = files["killed"] = d / "killed.mcap"
    rec = module_procs.start([*SWARM, "record", str(killed), "--connect", ep, "--mode", "client", "--chunk-seconds", "0.2"])
    rec.wait_for_line("recording")
    with zenoh.open(make_config(ZenohOptions(mode="client", connect=(ep,)))) as s:
        pubs = {r: s.declare_publisher(f"swarm/demo/{r}/pose", congestion_control=zenoh.CongestionControl.BLOCK) for r in ("r0", "r1")}
        for pub in pubs.values():
            wait_until_matched(pub)
        seq, deadline = 0, time.monotonic() + 30
        while recovered_poses(killed) < 40:  # until some closed chunks hold poses of both robots
            assert time.monotonic() < deadline, f"the recorder wrote no complete chunk in 30 s:\n{rec.output()}"
            for i, (r, pub) in enumerate(pubs.items()):
                pub.put(encode(Pose(robot=r, t=seq * 0.064, seq=seq, x=float(i), y=0.01 * seq, theta=0.0)))
            seq += 1
            time.sleep(0.005)  # pacing: the poses span several chunk periods
        rec.send_signal(signal.SIGKILL)
        assert rec.wait(timeout=10) == -signal.SIGKILL
    router.send_signal(signal.SIGINT)
    assert router.wait(timeout=20) == 0, router.output()
    print(f"\nrecordings: real {len(data)} bytes, truncated to {len(data) // 2}; killed recorder after {seq} poses per robot, "
          f"{recovered_poses(killed)} readable, file {killed.stat().st_size} bytes")  # fmt: skip
    return files


BROKEN = {"empty": "empty file", "folder": "a folder", "not-mcap": "not an MCAP file", "truncated": "truncated", "killed": "truncated"}
HINT = {"analyze": "--recover", "refilter": "swarm record --recover", "replay": "swarm record --recover"}


@pytest.mark.parametrize("command", list(HINT))
def test_bad_recordings_are_refused_in_one_line(command: str, recordings: dict[str, Path], tmp_path: Path, capsys) -> None:
    unused = endpoint()  # nothing listens there: a replay that connected first would say so instead
    extra = {"analyze": [], "refilter": [], "replay": ["--as-fast-as-possible", "--connect", unused, "--mode", "client"]}[command]
    for kind, needle in BROKEN.items():
        path = recordings[kind]
        before = tree(tmp_path)
        res = swarm(capsys, command, str(path), *extra)
        needles = [str(path), needle] + ([HINT[command]] if kind in ("truncated", "killed") else [])
        line = assert_refused(res, command, *needles)
        assert tree(tmp_path) == before, f"{command} {kind}: left {sorted(tree(tmp_path) - before)}"
        if command == "analyze" and kind in ("truncated", "killed"):
            assert "swarm record --recover" not in line  # analyze reads such a file itself
        if command == "replay":
            assert "session" not in line and unused not in line, line


def test_analyze_recover_reads_the_killed_recorders_file(recordings: dict[str, Path], tmp_path: Path, capsys) -> None:
    res = swarm(capsys, "analyze", str(recordings["killed"]), "--recover", "--out", str(tmp_path / "a"))
    with capsys.disabled():
        print(f"  {res.out.strip()}")
    assert res.rc == 0, res.err
    assert "Traceback" not in res.err
    assert "2 robots" in res.out and (tmp_path / "a" / "rmse.csv").stat().st_size > 0


# ------------------------------------------------------------------ 6. durations and names


IMPOSSIBLE = {
    "sim-1e12": (["sim", "--duration", "1e12"], "sim", ["duration", "steps"], False),
    "sim-1e300": (["sim", "--duration", "1e300"], "sim", ["duration", "steps"], False),
    "experiment-1e300": (["experiment", "--duration", "1e300", "--runs", "2"], "experiment", ["duration", "steps"], False),
    "record-key": (["record", "out.mcap", "--key", "a//b"], "record", ["--key", "a//b"], True),
    "simulator-swarm": (["simulator", "--swarm", "a b/*"], "simulator", ["--swarm", "a b/*"], True),
    "record-swarm": (["record", "out.mcap", "--swarm", "$*"], "record", ["--swarm", "$*"], True),
    "agent-swarm": (["agent", "--robot", "r0", "--swarm", "x/y"], "agent", ["--swarm", "x/y"], True),
    "agent-belief-every": (["agent", "--robot", "r0", "--belief-every", "-1"], "agent", ["--belief-every", "-1"], True),
    "sim-two-controllers": (["sim", "--controller", "basic,motion"], "sim", ["--controller", "one controller"], True),
    "sim-connect-and-listen": (["sim", "--connect", "tcp/127.0.0.1:7", "--listen", "tcp/127.0.0.1:9"], "sim", ["--listen", "--connect"], False),
}


@pytest.mark.parametrize("case", list(IMPOSSIBLE))
def test_impossible_durations_and_names_are_refused(case: str, tmp_path: Path, capsys, nothing_starts) -> None:
    argv, command, needles, flag_error = IMPOSSIBLE[case]
    res = swarm(capsys, *argv)
    assert_refused(res, command, *needles, flag_error=flag_error)
    assert res.seconds < REFUSE_WITHIN
    assert tree(tmp_path) == set(), f"left behind: {sorted(tree(tmp_path))}"  # no out/sim, out/fig6b, out.mcap


def test_replay_of_a_key_that_matches_nothing_exits_1(recordings: dict[str, Path], procs, capsys) -> None:
    ep = endpoint()
    router = procs.start([*SWARM, "router", "--listen", ep])
    router.wait_for_line("listening")
    res = swarm(capsys, "replay", str(recordings["real"]), "--key", "swarm/**/[", "--as-fast-as-possible", "--connect", ep, "--mode", "client")
    with capsys.disabled():
        print(f"  stdout: {res.out.strip()!r}")
    assert res.rc == 1, res.out + res.err
    assert "Traceback" not in res.err
    assert "replayed 0 messages" in res.out
    assert len(res.err_lines) == 1 and "nothing replayed" in res.err_lines[0] and "swarm/**/[" in res.err_lines[0], res.err


# ------------------------------------------------------------------ the real-robot services' options


@pytest.mark.parametrize(
    "args, needle, flag_error",
    [
        (["--ids", "8=r1", "--heading-offset", "nan"], "--heading-offset: expected a finite number, got 'nan'", True),
        (["--ids", "8=r1", "--heading-offset", "inf"], "--heading-offset: expected a finite number, got 'inf'", True),
        (["--ids", "8=r1", "--origin", "nan,0"], "--origin: expected finite X,Y", True),
        (["--ids", "8=r1,8=r2"], "id 8 is given twice (r1 and r2)", True),
        (["--associate", "--initial", "r1=nan,0"], "--initial: expected finite X,Y", True),
        (["--ids", "8=r1,11=r1"], "robot r1 has two tracker ids (8, 11)", False),
        (["--associate", "--initial", "r1=0,0", "--initial", "r1=1,0"], "--initial r1 is given twice", False),
        (["--ids", "8=r1", "--pixels-per-meter", "200"], "add --pixels", False),
    ],
)
def test_the_tracker_refuses_impossible_options_before_it_connects(capsys, args: list[str], needle: str, flag_error: bool) -> None:  # type: ignore[no-untyped-def]
    """Once accepted, --heading-offset nan made the first frame raise (a traceback, exit 1, no reconnect), and a
    robot with two ids or an id given twice were silently kept half: every one is refused up front now."""
    assert_refused(swarm(capsys, "tracker", "--swistrack", "127.0.0.1:9", *args), "tracker", needle, flag_error=flag_error)


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--odom-rate", "1e-9", "--cmd-timeout", "1e9"], "cmd_timeout"),  # the deadman off, in effect
        (["--cmd-timeout", "6"], "cmd_timeout"),  # a deadman longer than 5 s
        (["--odom-rate", "2"], "odom_rate 2 Hz looks at the 0.5 s deadman less than twice within it"),
        (["--odom-rate", "1000"], "odom_rate"),
        (["--reply-timeout", "3"], "reply_timeout"),
        (["--min-period", "0.1"], "min_period 0.1 s is longer than the command period of 0.05 s"),
        (["--max-accel", "100"], "max_accel"),
        (["--firmware3", "--units-per-mms", "144"], "--firmware3 or --units-per-mms"),
    ],
)
def test_the_gateway_refuses_limits_that_would_leave_a_robot_unsafe(capsys, args: list[str], needle: str) -> None:  # type: ignore[no-untyped-def]
    """`swarm gateway --odom-rate 1e-9 --cmd-timeout 1e9` was accepted: a deadman that never fires."""
    assert_refused(swarm(capsys, "gateway", "--robot", "r0", "--khepera", "127.0.0.1:9", *args), "gateway", needle)


@pytest.mark.parametrize(("expect", "needle"), [("r0/agnet", "r0's roles are agent, gateway, not 'agnet'"), ("world/agent", "world's roles are simulator")])
def test_a_health_check_for_a_role_nobody_declares_is_refused(capsys, expect: str, needle: str) -> None:  # type: ignore[no-untyped-def]
    """`swarm status --expect` takes its roles from the one roles table (schemas.keys): a misspelt compose health
    check would be unhealthy forever."""
    assert_refused(swarm(capsys, "status", "--expect", expect), "status", needle, flag_error=True)
