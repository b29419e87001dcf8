"""Your own controller on the same swarm: estimators and control laws from installed packages (entry points).

The example package (``examples/swarm-example-plugins``: a centroid law with a minimum separation, a last-k
estimator) and a package of failing plugin code (``tests/data/plugins/faulty``) are installed here as real
distributions (``pip install --target``, their metadata and entry points as pip writes them) and found through
``importlib.metadata`` alone; then they run in the core, in `swarm sim`, `swarm experiment`, `swarm refilter`
and a lab dry run, and the failing ones must never hurt a robot.
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from agents.core import plugins

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "swarm-example-plugins"
FAULTY = ROOT / "tests" / "data" / "plugins" / "faulty"
SWARM = [sys.executable, "-m", "services.cli"]


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    """Both packages pip-installed into a folder of their own; this process sees them (sys.path) and so do the
    commands a test starts (the environment returned, with PYTHONPATH)."""
    target = tmp_path_factory.mktemp("site")
    for pkg in (EXAMPLE, FAULTY):
        p = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), str(pkg)],
                           capture_output=True, text=True, timeout=300)  # fmt: skip
        assert p.returncode == 0, p.stdout + p.stderr
    sys.path.insert(0, str(target))
    importlib.invalidate_caches()
    plugins.rediscover()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(target), *filter(None, [os.environ.get("PYTHONPATH")])]))
    try:
        yield env
    finally:
        sys.path.remove(str(target))
        importlib.invalidate_caches()
        plugins.rediscover()


def scenario(tmp_path: Path, law: str = "rendezvous", duration: float = 30.0, **world: object) -> Path:
    from services.config.scenario import PROFILES, encode_scenario

    import msgspec

    base = PROFILES["fig6b"]
    scn = msgspec.structs.replace(base, runs=1, duration=duration, agent=msgspec.structs.replace(base.agent, law=law),
                                  world=msgspec.structs.replace(base.world, **world))  # fmt: skip
    path = tmp_path / f"{law.replace(':', '-')}.toml"
    path.write_text(encode_scenario(scn))
    return path


# ------------------------------------------------------------------ the tables


def test_the_built_ins_are_registered_through_the_same_tables() -> None:
    from agents.core.agent_step import AgentConfig
    from agents.core.latest_observation import BasicEstimator, MotionEstimator
    from agents.core.particle_belief import ParticleBelief
    from agents.core.range_bearing import RangeBearingNoise
    from agents.core.ukf_belief import UnscentedBelief

    noise = RangeBearingNoise.diagonal(0.5, 0.14)
    made = {c: type(plugins.make_estimator(AgentConfig(noise=noise, controller=c))) for c in ("basic", "motion", "bayesian", "ukf")}
    assert made == {"basic": BasicEstimator, "motion": MotionEstimator, "bayesian": ParticleBelief, "ukf": UnscentedBelief}
    assert all(e.source == plugins.BUILTIN for e in [*plugins.estimators().values(), *plugins.laws().values()] if ":" not in e.name)
    with pytest.raises(ValueError, match="unknown controller 'nope'"):
        AgentConfig(noise=noise, controller="nope")


def test_installed_plugins_are_listed_with_their_source_and_form(installed: dict[str, str]) -> None:
    p = subprocess.run([*SWARM, "controllers"], capture_output=True, text=True, env=installed, timeout=60)
    assert p.returncode == 0, p.stderr
    rows = {line.split()[1]: line for line in p.stdout.splitlines()}
    print(p.stdout)
    assert "per-robot" in rows["example:last-k"] and "swarm-example-plugins 0.1.0" in rows["example:last-k"]
    assert "batched" in rows["example:centroid"] and rows["example:centroid"].startswith("law")
    assert "built-in" in rows["bayesian"] and "batched" in rows["bayesian"]
    assert list(rows)[:4] == ["basic", "motion", "bayesian", "ukf"]  # the built-ins first; a plugin cannot take their names


def test_the_example_laws_two_forms_agree(installed: dict[str, str]) -> None:
    from agents.core.agent_step import AgentConfig
    from agents.core.belief import Moments
    from agents.core.range_bearing import RangeBearingNoise
    from swarm_example_plugins.laws import Centroid

    rng = np.random.default_rng(3)
    px, py = rng.normal(0, 1, (20, 5)), rng.normal(0, 1, (20, 5))
    e = np.hypot(px, py)
    m = Moments(px=px, py=py, cos_a=px / e, sin_a=py / e, valid=rng.random((20, 5)) < 0.7)
    cfg = AgentConfig(noise=RangeBearingNoise.diagonal(0.5, 0.14), law="example:centroid")
    batched = plugins.law("example:centroid")(m, plugins.LawContext(cfg.gains, cfg.pursuit_beta, None, cfg))
    per_robot = plugins.per_robot_law(Centroid)(m, plugins.LawContext(cfg.gains, cfg.pursuit_beta, None, cfg))
    np.testing.assert_allclose(batched, per_robot, rtol=1e-12, atol=1e-12)
    assert (batched[0][~m.valid.any(axis=1)] == 0).all()


def test_a_per_robot_estimator_runs_in_the_batched_core_and_in_a_host_alike(installed: dict[str, str]) -> None:
    """One core of 3 robots (one generator per row, as an agent host) and three cores of one: the same twists."""
    from agents.core.agent_step import AgentConfig, AgentCore
    from agents.core.belief import Observations
    from agents.core.range_bearing import RangeBearingNoise

    cfg = AgentConfig(noise=RangeBearingNoise.diagonal(0.5, 0.14), controller="example:last-k")
    batch = AgentCore(cfg, np.ones((3, 2), bool))
    alone = [AgentCore(cfg, np.ones((1, 2), bool)) for _ in range(3)]
    world = np.random.default_rng(7)
    odom = np.zeros((3, 3))
    moved = 0
    for n in range(40):
        t = 0.064 * n
        odom += world.normal(0, 0.01, (3, 3))
        events = [(a, k, world.uniform(0.3, 2.0), world.uniform(-3, 3)) for a in range(3) for k in range(2) if world.random() < 0.3]
        obs = Observations(np.array([e[0] for e in events], np.intp), np.array([e[1] for e in events], np.intp), np.array([e[2:] for e in events]).reshape(-1, 2))
        out = batch.step(t, odom, obs, [np.random.default_rng(i) for i in range(3)])
        for i, core in enumerate(alone):
            own = [e for e in events if e[0] == i]
            o = core.step(t, odom[i : i + 1], Observations(np.zeros(len(own), np.intp), np.array([e[1] for e in own], np.intp),
                                                           np.array([e[2:] for e in own]).reshape(-1, 2)), np.random.default_rng(i))  # fmt: skip
            assert (out.u[i], out.omega[i]) == (o.u[0], o.omega[0]), (n, i)
            moved += o.u[0] != 0.0
    assert moved > 20
    b = batch.belief(1.0, odom)
    assert b.valid.any() and np.isfinite(b.mean[b.valid]).all() and (b.ess[b.valid] >= 1).all()


# ------------------------------------------------------------------ the commands


@pytest.mark.slow
def test_the_example_plugin_converges_in_swarm_sim(installed: dict[str, str], tmp_path: Path) -> None:
    """4 agent processes (lockstep) with the example estimator and the example law: the swarm gathers."""
    p = subprocess.run([*SWARM, "sim", "--scenario", str(scenario(tmp_path, "example:centroid")), "--controller", "example:last-k",
                        "--out", str(tmp_path / "sim"), "--quiet"], capture_output=True, text=True, env=installed, timeout=300)  # fmt: skip
    print(p.stdout)
    assert p.returncode == 0 and "run complete" in p.stdout, p.stdout + p.stderr
    rows = np.loadtxt(tmp_path / "sim" / "rmse.csv", delimiter=",", skiprows=1, usecols=(0, 2))
    assert rows[0, 1] > 1.0 and rows[-1, 1] < 0.3, rows[[0, -1]]


@pytest.mark.slow
def test_a_plugin_in_swarm_experiment_is_reproducible_from_the_seed_and_refilters(installed: dict[str, str], tmp_path: Path) -> None:
    """The Monte Carlo engine runs a per-robot plugin beside Bayesian; the same seed gives the same file; a
    recording of a Bayesian run goes through the plugin estimator with swarm refilter."""
    scn = scenario(tmp_path, duration=20.0)
    outs = []
    for k in range(2):
        out = tmp_path / f"exp{k}"
        p = subprocess.run([*SWARM, "experiment", "--scenario", str(scn), "--controller", "example:last-k,bayesian", "--runs", "8",
                            "--out", str(out), "--quiet"], capture_output=True, text=True, env=installed, timeout=600)  # fmt: skip
        assert p.returncode == 0, p.stdout + p.stderr
        outs.append((out / "rmse.csv").read_bytes())
    print(p.stdout)
    assert outs[0] == outs[1]
    assert "example:last-k" in outs[0].decode() and "bayesian" in outs[0].decode()
    mcap = tmp_path / "run.mcap"
    p = subprocess.run([*SWARM, "sim", "--scenario", str(scn), "--out", str(tmp_path / "sim"), "--record", str(mcap), "--quiet"],
                       capture_output=True, text=True, env=installed, timeout=300)  # fmt: skip
    assert p.returncode == 0, p.stderr
    p = subprocess.run([*SWARM, "refilter", str(mcap), "--controller", "bayesian,example:last-k", "--out", str(tmp_path / "re")],
                       capture_output=True, text=True, env=installed, timeout=300)  # fmt: skip
    print(p.stdout)
    assert p.returncode == 0 and "example:last-k" in p.stdout, p.stdout + p.stderr


@pytest.mark.slow
def test_a_sweep_over_a_plugin_law_gives_swarm_experiments_numbers_in_its_cells(installed: dict[str, str], tmp_path: Path) -> None:
    """`swarm sweep --grid agent.law=rendezvous,example:centroid` on Dask workers (which find the plugins as the
    command does): each cell's rmse.csv is `swarm experiment`'s for that law, byte for byte."""
    scn = scenario(tmp_path, duration=10.0)
    common = ["--controller", "example:last-k,bayesian", "--runs", "4", "--quiet"]
    p = subprocess.run([*SWARM, "sweep", "--scenario", str(scn), "--grid", "agent.law=rendezvous,example:centroid", *common,
                        "--workers", "1", "--out", str(tmp_path / "sweep")], capture_output=True, text=True, env=installed, timeout=600)  # fmt: skip
    assert p.returncode == 0, p.stdout + p.stderr
    for cell, law in (("0000", "rendezvous"), ("0001", "example:centroid")):
        out = tmp_path / f"exp-{cell}"
        p = subprocess.run([*SWARM, "experiment", "--scenario", str(scenario(tmp_path, law, duration=10.0)), *common, "--out", str(out)],
                           capture_output=True, text=True, env=installed, timeout=600)  # fmt: skip
        assert p.returncode == 0, p.stdout + p.stderr
        assert (tmp_path / "sweep" / "cells" / cell / "rmse.csv").read_bytes() == (out / "rmse.csv").read_bytes(), law


@pytest.mark.slow
@pytest.mark.realtime
def test_a_lab_dry_run_with_the_plugin(installed: dict[str, str], tmp_path: Path) -> None:
    from labs import example_lab, write_lab

    import msgspec

    lab = example_lab(duration=15.0, controller="example:last-k")
    lab = msgspec.structs.replace(lab, agent=msgspec.structs.replace(lab.agent, law="example:centroid"))
    p = subprocess.run([*SWARM, "lab", "--fake", str(write_lab(tmp_path, lab)), "--out", str(tmp_path / "lab"), "--quiet"],
                       capture_output=True, text=True, env=installed, timeout=240)  # fmt: skip
    print(p.stdout)
    assert p.returncode == 0 and "run complete" in p.stdout, p.stdout + p.stderr
    log = (tmp_path / "lab" / "logs" / "r0.log").read_text()
    assert "controller faults 0" in log and "agent up (example:last-k" in log


# ------------------------------------------------------------------ plugin code cannot hurt a robot


@pytest.mark.parametrize("law, what", [("faulty:raise", "an exception (ZeroDivisionError: a bug in the plugin)"), ("faulty:nan", "a non-finite twist"),
                                        ("faulty:huge", "a twist out of range (u 1000 m/s")])  # fmt: skip
def test_a_failing_law_gives_a_zero_twist_counted_and_ends_the_agent_after_100_in_a_row(installed: dict[str, str], law: str, what: str,
                                                                                       caplog: pytest.LogCaptureFixture) -> None:  # fmt: skip
    """Sans-IO, through the runtime's own step: every step of the failing law answers with a zero twist (stamped
    with its tick), the fault is counted and reported, and after MAX_FAULTS_IN_A_ROW in a row the process fails."""
    import logging

    import msgspec

    from agents import runtime as rt_module
    from agents.runtime import AgentRuntime
    from agents.settings import AgentSettings
    from schemas.messages import Odometry, Reading, Twist
    from services.config.scenario import PROFILES

    base = PROFILES["fig6b"]
    scn = msgspec.structs.replace(base, agent=msgspec.structs.replace(base.agent, law=law))
    rt = AgentRuntime(None, [AgentSettings.from_scenario(scn, "r0", clock="lockstep", belief_every=0)])  # type: ignore[arg-type]
    slot = rt.slots[0]
    sent: list[bytes] = []
    slot.cmd.put = sent.append
    caplog.set_level(logging.WARNING, logger="swarm.agent")
    odom = Odometry(robot="r0", t=0.0, seq=0, u=0.0, omega=0.0, x=0.0, y=0.0, theta=0.0)
    for step in range(rt_module.MAX_FAULTS_IN_A_ROW):
        assert not rt.failed
        rt._step(0.064 * step, [0], [(odom, [Reading(neighbor="r1", t=0.064 * step, range=1.0, bearing=0.3)])], step)
    twists = [msgspec.msgpack.decode(b, type=Twist) for b in sent]
    assert [(t.tick, t.u, t.omega) for t in twists] == [(k, 0.0, 0.0) for k in range(rt_module.MAX_FAULTS_IN_A_ROW)]
    assert slot.stats["controller_faults"] == rt_module.MAX_FAULTS_IN_A_ROW and slot.stats["steps"] == 0 and rt.failed
    warned = [r.getMessage() for r in caplog.records if "zero twist" in r.getMessage()]
    assert warned and what in warned[0] and len(warned) <= 2, warned  # reported once in a while, not per step


@pytest.mark.slow
def test_a_swarm_whose_plugin_fails_stands_still_and_ends_incomplete(installed: dict[str, str], tmp_path: Path) -> None:
    """`swarm sim` with a plugin estimator that raises once it holds a reading: every tick is answered (a zero
    twist: the robots never move, no twist goes missing), each agent exits 1 after 100 faults in a row, and the run
    says so."""
    p = subprocess.run([*SWARM, "sim", "--scenario", str(scenario(tmp_path, duration=30.0, obs_rate=5.0)), "--controller", "faulty:broken",
                        "--out", str(tmp_path / "sim"), "--quiet", "--log-level", "info"], capture_output=True, text=True, env=installed,
                       timeout=300)  # fmt: skip
    out = p.stdout + p.stderr
    print(p.stdout)
    assert p.returncode == 1 and "run INCOMPLETE" in p.stdout, out
    assert "agents dropped: r0, r1, r2, r3" in p.stdout, out
    assert out.count("steps in a row") == 4 and "missing 0" in p.stdout, out
    rmse = np.loadtxt(tmp_path / "sim" / "rmse.csv", delimiter=",", skiprows=1, usecols=(2,))
    # a robot's step with its first readings is the estimator's own twist (it has not failed yet: each robot moves in
    # one step at most, within the first 0.2 s as every pair is read at 5 Hz); from then on every step raises, every
    # answer is a zero twist, and the swarm stands where it was
    assert len(np.unique(rmse)) <= 1 + 4 and np.ptp(rmse[10:]) == 0.0, rmse[:12]
    assert "Traceback" not in out


def test_an_unknown_controller_or_law_is_refused_with_what_is_installed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from services.cli import main

    with pytest.raises(SystemExit):
        main(["experiment", "--controller", "mylab:coverage"])
    assert "unknown controller(s) ['mylab:coverage']; choose from basic,motion,bayesian,ukf" in capsys.readouterr().err
    assert main(["experiment", "--scenario", str(scenario(tmp_path, "mylab:coverage"))]) == 2
    err = capsys.readouterr().err
    assert "agent.law: unknown law 'mylab:coverage'; installed: rendezvous, formation, pursuit" in err, err


@pytest.mark.docker
def test_the_image_takes_plugin_packages_at_build_time() -> None:
    """`make image EXTRA_PACKAGES=examples/swarm-example-plugins` (the Dockerfile's EXTRA_PACKAGES build argument):
    the plugins are in the image and found by their entry points there, so a compose swarm can run them."""
    import uuid

    from tests.docker_env import docker, make_image

    image = "bayesian-rendezvous/swarm-plugins"
    built = make_image("image", f"{image}:latest", f"IMAGE={image}", "EXTRA_PACKAGES=examples/swarm-example-plugins")
    assert "extra/ 1 plugin wheels" in built["output"], built["output"]
    name = f"swarm-plugins-{uuid.uuid4().hex[:8]}"
    try:
        p = docker("run", "--rm", "--name", name, "--network", "none", f"{image}:latest", "controllers", timeout=120)
    finally:
        docker("rm", "--force", name)
    print(p.stdout)
    assert p.returncode == 0, p.stderr
    rows = {line.split()[1]: line for line in p.stdout.splitlines()}
    assert "swarm-example-plugins 0.1.0" in rows["example:last-k"] and "per-robot" in rows["example:last-k"]
    assert "batched" in rows["example:centroid"]
