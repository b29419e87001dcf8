import numpy as np
import pytest

from agents.core.agent_step import AgentConfig
from agents.core.range_bearing import RangeBearingNoise
from services.offline.check_condition import check_condition, format_report
from services.cli import main


def test_basic_expected_control_matches_closed_form(rng: np.random.Generator) -> None:
    """For Gaussian bearing noise, E[e~ cos a~] = e cos a exp(-s_a^2 / 2) (far from the robot, the range fold
    is negligible): the checker's Monte Carlo mean must find that shrinkage factor."""
    s_a = 0.6
    cfg = AgentConfig(noise=RangeBearingNoise.diagonal(0.05, s_a), controller="basic")
    rep = check_condition(cfg, rng, n_neighbors=1, geometries=400, draws=2000, arena=6.0)
    far = rep.neighbors[:, 0, 0] > 1.0
    ratio = rep.mean_u[far] / rep.u[far]
    big = np.abs(rep.u[far]) > 0.2
    np.testing.assert_allclose(np.median(ratio[big]), np.exp(-(s_a**2) / 2), rtol=0.02)
    assert rep.fraction_violated == 0.0


def test_detects_a_violation_when_the_model_is_wrong(rng: np.random.Generator) -> None:
    """A biased sensor (bearing offset by pi, the robot thinks neighbours are behind it) must be flagged."""
    cfg = AgentConfig(noise=RangeBearingNoise.diagonal(0.05, 0.05), controller="basic")
    rep = check_condition(cfg, rng, n_neighbors=1, geometries=200, draws=50)
    assert rep.fraction_violated == 0.0
    flipped = check_condition(
        AgentConfig(noise=_FlippedNoise(((0.05**2, 0.0), (0.0, 0.05**2))), controller="basic"), rng, n_neighbors=1, geometries=200, draws=50
    )
    assert flipped.fraction_violated > 0.9
    assert "violated in" in format_report(flipped)


class _FlippedNoise(RangeBearingNoise):
    def observe(self, e, alpha, rng):  # type: ignore[override]
        z = super().observe(e, alpha, rng)
        z[..., 1] = np.pi - np.mod(np.pi - (z[..., 1] + np.pi), 2 * np.pi)
        return z


def test_cli_runs_every_controller(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["check-condition", "--sigma-range", "0.5", "--sigma-bearing", "0.14", "--controller", "basic,bayesian",
               "--geometries", "20", "--draws", "8", "--particles", "64"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "controller basic" in out and "controller bayesian" in out and "worst case" in out
