"""swarm sweep on Dask distributed: a cell's numbers are swarm experiment's, on a LocalCluster and on a
scheduler with two worker processes started here (loopback); a worker killed mid-sweep changes nothing;
an interrupted sweep resumes with only the missing cells; bad grids and resumes are one line."""

from __future__ import annotations

import csv
import os
import shutil
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import pytest

from services.cli import main
from services.config.runtime import free_tcp_port
from services.config.scenario import PROFILES, encode_scenario

DASK = [sys.executable, "-m", "dask"]  # the dask CLI of this interpreter: `dask scheduler`, `dask worker`
SWARM = [sys.executable, "-m", "services.cli"]
WALK = ["0.05", "0.2"]
RATE = ["0.5", "1.0"]
GRID = ["--grid", f"agent.walk_sigma={','.join(WALK)}", "--grid", f"world.obs_rate={','.join(RATE)}"]
CELLS = [(w, r) for w in WALK for r in RATE]  # the grid's order: the first key outermost
# small: 4 runs of 10 s, 64 particles, one block per controller and cell
SMALL = ["fig6b", *GRID, "--controller", "motion,bayesian", "--runs", "4", "--duration", "10", "--particles", "64", "--seed", "3", "--quiet"]
# slow enough to kill a worker or interrupt while blocks run: 30 s runs, 512 particles, 2 runs per block
SLOW = ["fig6b", *GRID, "--controller", "motion,bayesian", "--runs", "4", "--duration", "30", "--block-runs", "2", "--quiet"]
OUTPUTS = ("sweep.csv", "summary.csv")


def cell_scenario(walk: str, rate: str, runs: int = 4, duration: float = 10.0, particles: int = 64, seed: int = 3) -> str:
    """The cell's scenario, built from the profile without the sweep's code."""
    base = PROFILES["fig6b"]
    scn = msgspec.structs.replace(
        base,
        runs=runs,
        duration=duration,
        seed=seed,
        controllers=["motion", "bayesian"],
        agent=msgspec.structs.replace(base.agent, particles=particles, walk_sigma=float(walk)),
        world=msgspec.structs.replace(base.world, obs_rate=float(rate)),
    )
    return encode_scenario(scn)


def rows(path: Path) -> list[list[str]]:
    with open(path, newline="") as f:
        return list(csv.reader(f))


@pytest.fixture(scope="module")
def experiments(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[str, str], Path]:
    """swarm experiment (in this process, one job) for every cell of the small grid."""
    root = tmp_path_factory.mktemp("experiments")
    out: dict[tuple[str, str], Path] = {}
    for w, r in CELLS:
        d = root / f"{w}-{r}"
        d.mkdir()
        (d / "in.toml").write_text(cell_scenario(w, r))
        assert main(["experiment", "--scenario", str(d / "in.toml"), "--out", str(d), "--jobs", "1", "--quiet"]) == 0
        out[(w, r)] = d
    return out


def assert_cells_equal_experiments(out: Path, experiments: dict[tuple[str, str], Path]) -> None:
    sweep = rows(out / "sweep.csv")
    summary = rows(out / "summary.csv")
    assert sweep[0] == ["agent.walk_sigma", "world.obs_rate", "controller", "time", "mean", "std"]
    assert summary[0][:3] == ["agent.walk_sigma", "world.obs_rate", "controller"]
    for i, (w, r) in enumerate(CELLS):
        exp = experiments[(w, r)]
        cell = out / "cells" / f"{i:04d}"
        for f in ("rmse.csv", "summary.csv", "scenario.toml"):
            assert (cell / f).read_bytes() == (exp / f).read_bytes(), f"cell {w},{r}: {f} differs from swarm experiment's"
        # the tidy file: this cell's rows are rmse.csv's (time,controller,mean,std) as controller,time,mean,std
        mine = [x[2:] for x in sweep[1:] if x[:2] == [w, r]]
        assert mine == [[c, t, m, s] for t, c, m, s in rows(exp / "rmse.csv")[1:]]
        assert [x[2:] for x in summary[1:] if x[:2] == [w, r]] == rows(exp / "summary.csv")[1:]
    assert len(sweep) == 1 + len(CELLS) * 2 * (int(round(10 / 0.064)) + 1)


def test_local_cluster_cells_equal_swarm_experiment(tmp_path: Path, experiments: dict, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sweep"
    assert main(["sweep", *SMALL, "--workers", "2", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "Dask LocalCluster (127.0.0.1), 2 workers" in text and "computed 4 cell(s)" in text
    assert_cells_equal_experiments(out, experiments)
    # the printed table's digits are the curve's at 10 s (6 decimals) rounded once, not summary.csv's 4 rounded again
    table = text.split("mean RMSE [m] per cell\n", 1)[1].splitlines()
    assert table[0].split()[:4] == ["agent.walk_sigma", "world.obs_rate", "controller", "10"]
    k = int(round(10 / 0.064))
    for line in table[1:]:
        if not line or line.startswith("wrote"):
            break
        w, r, controller, v10 = line.split()[:4]
        curve = [x for x in rows(experiments[(w, r)] / "rmse.csv")[1:] if x[1] == controller]
        assert v10 == f"{float(curve[k][2]):.3f}", line
    png = out / "heatmap-10s.png"  # 10 s runs: the heat map at the end of the run (30 and 60 s need runs that long)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # --resume: only the missing cells are computed, the files come out the same
    before = {f: (out / f).read_bytes() for f in OUTPUTS}
    shutil.rmtree(out / "cells" / "0001")
    shutil.rmtree(out / "cells" / "0002")
    assert main(["sweep", *SMALL, "--workers", "1", "--out", str(out), "--resume"]) == 0  # the worker count is not an argument of the numbers
    text = capsys.readouterr().out
    assert "resuming: 2 of 4 cells on disk, computing 2" in text and "computed 2 cell(s)" in text
    assert {f: (out / f).read_bytes() for f in OUTPUTS} == before
    # nothing missing: nothing computed, no cluster started
    assert main(["sweep", *SMALL, "--out", str(out), "--resume"]) == 0
    text = capsys.readouterr().out
    assert "computing 0" in text and "LocalCluster" not in text
    assert {f: (out / f).read_bytes() for f in OUTPUTS} == before

    # other arguments: --resume refuses, naming what differs, before any work
    bad = [*SMALL, "--out", str(out), "--resume"]
    bad[bad.index("--runs") + 1] = "5"
    bad[bad.index("world.obs_rate=0.5,1.0")] = "world.obs_rate=0.5,2"
    assert main(["sweep", *bad]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "runs 4 (now 5)" in err and "grid world.obs_rate 0.5,1.0 (now 0.5,2.0)" in err, err
    assert {f: (out / f).read_bytes() for f in OUTPUTS} == before


# --- a scheduler and two worker processes on loopback -------------------------------------------


SCHEDULER_PROC: list = []  # the scheduler's process (its log says when it removes a worker)


@pytest.fixture(scope="module")
def scheduler(module_procs) -> Iterator[str]:  # type: ignore[no-untyped-def]
    from distributed import Client

    port = free_tcp_port()
    address = f"tcp://127.0.0.1:{port}"
    sched = module_procs.start([*DASK, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"])
    sched.wait_for_line("Scheduler at:", stream="stderr", timeout=60)
    SCHEDULER_PROC[:] = [sched]
    workers = [
        module_procs.start([*DASK, "worker", address, "--nworkers", "1", "--nthreads", "1", "--no-dashboard", "--host", "127.0.0.1"])
        for _ in range(2)
    ]
    with Client(address, timeout=30) as client:
        client.wait_for_workers(2, timeout=60)
    yield address
    with Client(address, timeout=30) as client:
        client.shutdown()  # the scheduler and its workers stop (a worker in about 2.5 s) ...
    for proc in [sched, *workers]:
        proc.wait(timeout=30)  # ... on their own, not signalled in the middle of it by module_procs


@pytest.fixture(scope="module")
def slow_reference(scheduler: str, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The slow sweep, undisturbed, on the scheduler."""
    out = tmp_path_factory.mktemp("reference")
    assert main(["sweep", *SLOW, "--scheduler", scheduler, "--out", str(out)]) == 0
    return out


def same_results(a: Path, b: Path) -> None:
    for f in OUTPUTS:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    for i in range(len(CELLS)):
        for f in ("rmse.csv", "summary.csv"):
            assert (a / "cells" / f"{i:04d}" / f).read_bytes() == (b / "cells" / f"{i:04d}" / f).read_bytes()


def test_scheduler_cells_equal_swarm_experiment(scheduler: str, tmp_path: Path, experiments: dict, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sweep"
    assert main(["sweep", *SMALL, "--scheduler", scheduler, "--out", str(out)]) == 0
    assert f"Dask scheduler {scheduler}, 2 workers" in capsys.readouterr().out
    assert_cells_equal_experiments(out, experiments)
    # swarm experiment --scheduler: the same path, the same files as on local processes
    w, r = CELLS[3]
    exp = experiments[(w, r)]
    there = tmp_path / "experiment"
    assert main(["experiment", "--scenario", str(exp / "in.toml"), "--scheduler", scheduler, "--out", str(there), "--quiet"]) == 0
    for f in ("rmse.csv", "summary.csv", "scenario.toml"):
        assert (there / f).read_bytes() == (exp / f).read_bytes(), f


def test_a_worker_killed_mid_sweep_changes_nothing(scheduler: str, slow_reference: Path, procs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from distributed import Client

    out = tmp_path / "sweep"
    sweep = procs.start([*SWARM, "sweep", *SLOW, "--scheduler", scheduler, "--out", str(out)])
    with Client(scheduler, timeout=30) as client:
        deadline = time.monotonic() + 60
        while True:  # both workers busy with the sweep's blocks: kill one
            busy = [w for w, keys in client.processing().items() if keys]
            if len(busy) == 2 or time.monotonic() > deadline:
                break
            time.sleep(0.02)
        assert len(busy) == 2, f"the workers never both ran a block:\n{sweep.output()}"
        pids = client.run(os.getpid)
        victim = busy[0]
        os.kill(pids[victim], signal.SIGKILL)
        assert sweep.poll() is None, "the sweep ended before the kill"
        SCHEDULER_PROC[0].wait_for_line(f"Remove worker addr: {victim}", stream="stderr", timeout=30)  # its blocks are rescheduled
        assert sweep.wait(timeout=120) == 0, sweep.output()
        # the victim is gone (its nanny started a new worker process in its place)
        assert victim not in client.run(os.getpid)
    assert not (out / "cells" / ".0000.partial").exists()
    same_results(out, slow_reference)


def test_an_interrupted_sweep_resumes_with_the_missing_cells(scheduler: str, slow_reference: Path, procs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "sweep"
    sweep = procs.start([*SWARM, "sweep", *SLOW, "--scheduler", scheduler, "--out", str(out)])
    deadline = time.monotonic() + 60
    while not (out / "cells" / "0000").is_dir() and sweep.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    sweep.send_signal(signal.SIGTERM)
    assert sweep.wait(timeout=60) == 130, sweep.output()
    sweep.wait_for_line("interrupted", stream="stderr", timeout=5)
    finished = sorted(d.name for d in (out / "cells").iterdir() if not d.name.startswith("."))
    assert 1 <= len(finished) < len(CELLS), finished
    assert not (out / "sweep.csv").exists()
    again = procs.start([*SWARM, "sweep", *SLOW, "--scheduler", scheduler, "--out", str(out), "--resume"])
    assert again.wait(timeout=120) == 0, again.output()
    again.wait_for_line(f"resuming: {len(finished)} of 4 cells on disk, computing {4 - len(finished)}")
    again.wait_for_line(f"computed {4 - len(finished)} cell(s)")
    same_results(out, slow_reference)


# --- the grid on the command line ----------------------------------------------------------------


@pytest.mark.parametrize(
    "grid, needle",
    [
        ("agent.walk_sigm=0.1", "unknown scenario key 'agent.walk_sigm': agent has law, k_u"),
        ("agent.particles=0.5", "--grid agent.particles=0.5: Expected `int`, got '0.5'"),
        ("agent.particles=0", "--grid agent.particles=0: Expected `int` >= 1"),
        ("noise.sigma_bearing=-1", "--grid noise.sigma_bearing=-1: Expected `float` > 0.0"),
        ("world=1", "scenario key 'world' is a section; give one of its keys: world.robots"),
        ("controllers=basic", "give --controller"),
        ("world.graph=edges", "world.edges: graph = 'edges' needs a list"),
        ("agent.walk_sigma=0.1,0.10", "the value 0.1 appears twice"),
        ("nonsense", "expected KEY=V1,V2,..."),
    ],
)
def test_bad_grids_are_one_line(grid: str, needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    try:
        rc = main(["sweep", "fig6b", "--grid", grid, "--out", str(tmp_path)])
    except SystemExit as exc:  # argparse's refusal: usage, then the error line
        rc = int(exc.code)  # type: ignore[arg-type]
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert needle in err[-1], err
    assert not (tmp_path / "sweep.json").exists(), "nothing is written for a bad grid"


def test_grid_values_take_the_fields_types() -> None:
    from services.offline.sweep import Sweep

    sweep = Sweep.build(PROFILES["fig6b"], [("agent.particles", ["64", "128"]), ("world.max_range", ["none", "2"]), ("duration", ["45"])])
    assert sweep.values == [[64, 128], [None, 2.0], [45.0]]
    assert type(sweep.cells[0].scenario.agent.particles) is int
    assert [c.texts for c in sweep.cells[:2]] == [("64", "none", "45.0"), ("64", "2.0", "45.0")]
    assert sweep.cells[1].scenario.world.max_range == 2.0 and sweep.cells[1].scenario.duration == 45.0
