"""Runtime commands from the outside: --help, schema, clear errors for bad flags and unreachable endpoints."""

import json
import subprocess
import sys
import time

import pytest

from services.config.runtime import free_tcp_port

SWARM = [sys.executable, "-m", "services.cli"]


def run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([*SWARM, *args], capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)


@pytest.mark.parametrize("cmd", ["agent", "simulator", "router", "sim", "schema", "experiment", "check-condition"])
def test_every_subcommand_explains_its_flags(cmd: str) -> None:
    r = run(cmd, "--help")
    assert r.returncode == 0, r.stderr
    assert f"usage: swarm {cmd}" in r.stdout
    if cmd in ("agent", "simulator", "router"):
        for flag in ("--connect", "--listen", "--mode", "--zenoh-config"):
            assert flag in r.stdout


def test_top_level_help_lists_commands() -> None:
    r = run("--help")
    for cmd in ("agent", "simulator", "router", "sim", "schema", "experiment", "check-condition"):
        assert cmd in r.stdout


def test_schema_prints_json_for_every_message() -> None:
    r = run("schema")
    assert r.returncode == 0
    assert set(json.loads(r.stdout)) == {"pose", "obs", "odom", "cmd_vel", "belief", "clock"}
    assert run("schema", "nope").returncode == 2


def test_unreachable_endpoint_is_a_one_line_error() -> None:
    port = free_tcp_port()
    t0 = time.monotonic()
    r = run("agent", "--robot", "r0", "--connect", f"tcp/127.0.0.1:{port}")
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.strip().splitlines() if "error" in ln]
    assert lines and f"127.0.0.1:{port}" in lines[-1], r.stderr
    assert time.monotonic() - t0 < 30
    r = run("agent", "--robot", "r0", "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}")
    assert r.returncode == 2 and "cannot open a zenoh client session" in r.stderr


@pytest.mark.parametrize(
    "args, needle",
    [
        (["agent", "--robot", "r/0"], "not a valid name"),
        (["agent", "--robot", "r0", "--clock", "sometimes"], "invalid choice"),
        (["sim", "--robots", "-3"], "positive integer"),
        (["router"], "give --listen"),
        (["agent", "--robot", "r0", "--cfg", "nonsense"], "KEY:VALUE"),
    ],
)
def test_bad_flags_fail_clearly(args: list[str], needle: str) -> None:
    r = run(*args)
    assert r.returncode == 2
    assert needle in r.stderr


def test_router_and_agent_run_and_stop_cleanly() -> None:
    import signal

    port = free_tcp_port()
    router = subprocess.Popen([*SWARM, "router", "--listen", f"tcp/127.0.0.1:{port}"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert "listening" in router.stdout.readline()
        agent = subprocess.Popen(
            [*SWARM, "agent", "--robot", "r0", "--connect", f"tcp/127.0.0.1:{port}"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        deadline = time.monotonic() + 20
        seen = ""
        while "agent up" not in seen and time.monotonic() < deadline:
            seen += agent.stderr.readline()
        assert "agent up" in seen
        agent.send_signal(signal.SIGTERM)
        assert agent.wait(timeout=20) == 0
    finally:
        router.send_signal(signal.SIGINT)
        assert router.wait(timeout=20) == 0


def test_deploy_zenoh_files_load_and_flags_override() -> None:
    from pathlib import Path

    from services.config.zenoh_config import ZenohOptions, make_config

    root = Path(__file__).resolve().parent.parent / "deploy" / "zenoh"
    for name in ("router.json5", "agent-client.json5"):
        conf = make_config(ZenohOptions(mode="peer", config_file=str(root / name), listen=("tcp/127.0.0.1:9999",)))
        assert json.loads(conf.get_json("mode")) == "peer"
        assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:9999"]
        assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    from services.config.zenoh_config import ZenohSetupError

    with pytest.raises(ZenohSetupError, match="cannot load zenoh config"):
        make_config(ZenohOptions(config_file=str(root / "missing.json5")))
