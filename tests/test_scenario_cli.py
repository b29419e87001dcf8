"""Scenario files and the command line: clear errors naming the key, files written, exit codes."""

import csv
from pathlib import Path

import pytest

from services.cli import main
from services.config.scenario import PROFILES, ScenarioError, decode_scenario, encode_scenario, load_scenario


@pytest.mark.parametrize(
    "text, needle",
    [
        ("[world]\nrobts = 3\n", "unknown field `robts` - at `$.world`"),
        ("speed = 1\n", "unknown field `speed`"),
        ("[world]\ndt = -0.1\n", "`$.world.dt`"),
        ("[noise]\nsigma_range = 0\n", "`$.noise.sigma_range`"),
        ("runs = 'many'\n", "`$.runs`"),
        ("controllers = ['bayesian', 'magic']\n", "controllers[1]: unknown controller 'magic'"),
        ("[agent]\nmax_obs_age = 'sometimes'\n", "`$.agent.max_obs_age`"),
        ("[world]\ngraph = 'edges'\nedges = [[0, 1], [2, 3]]\n", "not weakly connected"),
        ("[world]\nrobots = 3\ninitial_poses = [[0, 0, 0]]\n", "world.initial_poses"),
        ("[noise]\ncovariance = [[1.0, 2.0], [2.0, 1.0]]\n", "positive definite"),
        ("[world\n", "not valid TOML"),
    ],
)
def test_bad_scenarios_name_the_problem(text: str, needle: str) -> None:
    with pytest.raises(ScenarioError) as exc:
        decode_scenario(text, "my.toml")
    assert needle in str(exc.value)
    assert str(exc.value).startswith("my.toml")


def test_profiles_round_trip_through_toml() -> None:
    for name, scn in PROFILES.items():
        assert decode_scenario(encode_scenario(scn), name) == scn


def test_experiment_cli_writes_outputs(tmp_path: Path) -> None:
    scn = tmp_path / "s.toml"
    scn.write_text("name = 'tiny'\nruns = 3\nduration = 3.0\ncontrollers = ['basic', 'ukf']\n[noise]\nsigma_range = 0.3\n")
    out = tmp_path / "out"
    rc = main(["experiment", "--scenario", str(scn), "--out", str(out), "--trajectories", "--jobs", "1", "--quiet"])
    assert rc == 0
    for f in ("rmse.csv", "summary.csv", "rmse.png", "trajectories.png", "scenario.toml"):
        assert (out / f).stat().st_size > 0, f
    rows = list(csv.DictReader(open(out / "rmse.csv")))
    assert set(rows[0]) == {"time", "controller", "mean", "std"}
    assert {r["controller"] for r in rows} == {"basic", "ukf"}
    assert len(rows) == 2 * (int(round(3.0 / 0.064)) + 1)
    summary = list(csv.DictReader(open(out / "summary.csv")))
    assert [r["controller"] for r in summary] == ["basic", "ukf"]
    assert load_scenario(out / "scenario.toml").runs == 3
    assert (out / "rmse.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_errors_are_one_line_and_nonzero(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[agent]\nparticels = 10\n")
    assert main(["experiment", "--scenario", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown field `particels`" in err
    assert main(["experiment", "nosuchprofile"]) == 2
    assert "unknown profile" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["experiment", "--runs", "0"])
    assert exc.value.code == 2


def test_experiment_help_names_the_profiles_and_scenario_flags(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    # every command's --help (exit status, usage line, flags) is checked in test_runtime_cli.py
    monkeypatch.setenv("COLUMNS", "400")
    with pytest.raises(SystemExit) as exc:
        main(["experiment", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith("usage: swarm experiment ")
    assert "--scenario" in text and "--trajectories" in text and "--dump-scenario" in text
    assert all(name in text for name in PROFILES), "every built-in profile is named"


def test_dump_scenario_is_loadable(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["experiment", "fig6c", "--runs", "7", "--dump-scenario"]) == 0
    text = capsys.readouterr().out
    p = tmp_path / "d.toml"
    p.write_text(text)
    scn = load_scenario(p)
    assert scn.runs == 7 and scn.noise.sigma_bearing == 1.0


def test_the_shipped_256_robot_scenario_is_one_connected_range_graph() -> None:
    """deploy/scenarios/grid-256.toml (the README's scale example): loads, 256 robots, every robot 3 to 8 neighbours
    within 1.6 m, and the graph connected (a swarm that can gather into one group)."""
    import numpy as np

    scn = load_scenario(Path(__file__).resolve().parents[1] / "deploy" / "scenarios" / "grid-256.toml")
    a = np.asarray(scn.world_config().adjacency, bool)
    deg = a.sum(axis=1)
    assert scn.world.robots == 256 and a.shape == (256, 256)
    assert deg.min() >= 3 and deg.max() <= 8, (deg.min(), deg.max())
    seen, frontier = {0}, [0]
    while frontier:
        frontier = [j for i in frontier for j in np.flatnonzero(a[i]) if j not in seen and not seen.add(j)]
    assert len(seen) == 256
