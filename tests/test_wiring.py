"""One home for the scenario -> agent wiring: the CLI, the launcher and refilter build an agent the same way;
commands refuse what they cannot honour; the condition checker uses the configured control law."""

from __future__ import annotations

import threading
import zlib
from pathlib import Path

import msgspec
import numpy as np
import pytest

from agents.core.agent_step import AgentConfig
from agents.core.range_bearing import RangeBearingNoise
from agents.settings import AgentSettings
from services.cli import main
from services.config.scenario import PROFILES, ScenarioError
from services.offline.check_condition import check_condition


@pytest.mark.parametrize("cmd", [["sim"], ["agent", "--robot", "r0"], ["simulator"]])
def test_a_list_of_controllers_is_refused_where_one_is_run(cmd: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main([*cmd, "--controller", "basic,motion"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "expected one controller" in err and "basic,motion" in err


def test_agent_wiring_from_the_scenario() -> None:
    square = PROFILES["square"]
    s = AgentSettings.from_scenario(square, "r1")
    assert s.neighbors == ["r0", "r2", "r3"]  # the complete graph's slot order, as the simulator's
    assert s.agent.law == "formation" and s.agent.controller == "bayesian"
    side = 0.6 / np.sqrt(2)  # a square of diagonal 0.6 m
    assert s.formation_distance is not None
    np.testing.assert_allclose([s.formation_distance[n] for n in ("r0", "r2", "r3")], [side, side, 0.6], rtol=1e-12)
    # the same stream as the in-process reference run gives robot 1 (seeding.agent_generator)
    ref = np.random.Generator(np.random.PCG64(np.random.SeedSequence(square.seed, spawn_key=(0, 1 + 2, 1, 1))))
    assert s.generator.random() == ref.random()
    # a robot the scenario does not simulate: neighbours as first seen, a stream from its name
    real = AgentSettings.from_scenario(PROFILES["fig6b"], "kh3-07", controller="motion", seed=5)
    assert real.neighbors is None and real.formation_distance is None and real.agent.controller == "motion"
    ref = np.random.Generator(np.random.PCG64(np.random.SeedSequence(5, spawn_key=(0, 1 + 1, 1, 1_000_000 + zlib.crc32(b"kh3-07")))))
    assert real.generator.random() == ref.random()
    with pytest.raises(ScenarioError, match="formation law"):
        AgentSettings.from_scenario(square, "kh3-07")


def test_condition_checker_uses_the_configured_law(rng: np.random.Generator) -> None:
    noise = RangeBearingNoise.diagonal(0.05, 0.05)
    beta = 0.7
    pursuit = AgentConfig(noise=noise, controller="basic", law="pursuit", pursuit_beta=beta)
    rep = check_condition(pursuit, rng, n_neighbors=2, geometries=50, draws=8)
    e, alpha = rep.neighbors[..., 0], rep.neighbors[..., 1]
    np.testing.assert_allclose(rep.u, pursuit.gains.k_u * (e * np.cos(alpha)).sum(-1), atol=1e-12)
    np.testing.assert_allclose(rep.omega, pursuit.gains.k_omega * np.sin(alpha - beta).sum(-1), atol=1e-12)
    formation = AgentConfig(noise=noise, controller="basic", law="formation")
    rep = check_condition(formation, rng, n_neighbors=1, geometries=50, draws=8, formation_distance=0.5)
    e, alpha = rep.neighbors[:, 0, 0], rep.neighbors[:, 0, 1]
    np.testing.assert_allclose(rep.u, formation.gains.k_u * (e - 0.5) * np.cos(alpha), atol=1e-12)
    with pytest.raises(ValueError, match="formation_distance"):
        check_condition(formation, rng, n_neighbors=1, geometries=5, draws=2)


def test_refilter_reproduces_a_formation_recording(tmp_path: Path) -> None:
    """refilter wires its agents as the live ones (formation distances included): the same commands, exactly."""
    from services.offline.refilter import load_recording, run_variant
    from services.launch.sim import LaunchSettings, launch

    scn = msgspec.structs.replace(PROFILES["square"], runs=1, duration=6.0)
    res = launch(LaunchSettings(scenario=scn, out=tmp_path, record=tmp_path / "square.mcap"), threading.Event())
    assert res.stats["missing_twists"] == 0 and res.recording is not None
    same = run_variant(load_recording(tmp_path / "square.mcap"), "bayesian", scn.agent.particles, seed=scn.seed)
    recorded = np.isfinite(same.du)
    assert recorded.sum() >= scn.steps - 1
    assert np.abs(same.du[recorded]).max() == 0.0 and np.abs(same.dw[recorded]).max() == 0.0


def test_a_sequence_number_far_ahead_is_a_jump_not_lost_messages() -> None:
    """A forged Tick with seq = 10**18 once made an agent count 7.5e20 lost messages."""
    from agents.slot import AgentSlot
    from schemas.codec import CODECS
    from schemas.messages import Tick

    slot = AgentSlot(AgentSettings.from_scenario(PROFILES["fig6b"], "r0", controller="basic"))
    key = "swarm/demo/clock"
    for seq in (0, 1, 3, 10**18, 4):
        assert slot.decode("clock", key, CODECS["clock"].encode(Tick(t=0.0, seq=seq, step=seq, dt=0.064))) is not None
    assert slot.stats["seq_gaps"] == 1  # 1 -> 3: one message lost
    assert slot.stats["seq_jumps"] == 1  # 3 -> 10**18: not 10**18 lost messages


def test_recover_refuses_to_write_over_its_own_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "broken.mcap"
    f.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 64)
    before = f.read_bytes()
    assert main(["record", "--recover", str(f), str(tmp_path / "." / "broken.mcap")]) == 2
    assert "must be another file" in capsys.readouterr().err
    assert f.read_bytes() == before


def test_a_board_noise_from_the_command_line_replaces_the_files_matrix() -> None:
    square = PROFILES["square"]  # the paper's measured covariance
    scn = square.with_diagonal_noise(sigma_range=0.2)
    n = scn.noise_model()
    assert (n.sigma_range, n.sigma_bearing) == pytest.approx((0.2, square.noise.sigma_bearing))
    assert np.asarray(n.covariance)[0, 1] == 0.0 and not scn.noise.measured
    assert square.with_diagonal_noise().noise_model().sigma_range == pytest.approx(square.noise.sigma_range)


def test_the_launchers_agents_are_peers_of_a_small_swarm_and_clients_of_a_large_one(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """swarm sim's agents: peers (one hop to the simulator) up to 16 processes, the router's clients beyond (peers'
    gossip links grow as N^2); an explicit mode stands; a wrong one is refused."""
    import pytest

    from services.config.scenario import PROFILES
    from services.launch.sim import PEER_AGENT_PROCESSES, LaunchSettings, agent_command, agent_mode_for

    s = LaunchSettings(scenario=PROFILES["fig6b"])
    assert agent_mode_for(s, 4) == "peer" and agent_mode_for(s, PEER_AGENT_PROCESSES) == "peer"
    assert agent_mode_for(s, PEER_AGENT_PROCESSES + 1) == "client"
    assert agent_mode_for(LaunchSettings(scenario=PROFILES["fig6b"], agent_mode="client"), 2) == "client"
    cmd = agent_command(s, ["r0", "r1"], "tcp/127.0.0.1:1", tmp_path / "s.toml", "client")
    assert cmd[cmd.index("--mode") + 1] == "client" and cmd[cmd.index("--robots") + 1] == "r0,r1"
    with pytest.raises(ValueError, match="agent mode"):
        LaunchSettings(scenario=PROFILES["fig6b"], agent_mode="router")
