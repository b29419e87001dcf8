"""Runtime commands from the outside: --help, schema, clear errors for bad flags and unreachable endpoints."""

import argparse
import json
import re
import signal
import subprocess
import sys
import time

import pytest

from services.cli import COMMANDS, build_parser, command_modules, main
from services.config.runtime import free_tcp_port

SWARM = [sys.executable, "-m", "services.cli"]


def run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([*SWARM, *args], capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)


COMMAND_NAMES = [mod.NAME for mod in command_modules()]
ZENOH_FLAGS = ("--connect", "--listen", "--mode", "--zenoh-config")


def whole_word(word: str, text: str) -> bool:
    """``word`` as a token of its own: ``sim`` is not found in ``simulator``, ``--mode`` not in ``--model``."""
    return re.search(rf"(?<![\w-]){re.escape(word)}(?![\w-])", text) is not None


def help_text(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--help"])
    assert exc.value.code == 0, f"swarm {' '.join(argv)} --help exited {exc.value.code}"
    out = capsys.readouterr()
    assert out.err == ""
    return out.out


def subparsers() -> dict[str, argparse.ArgumentParser]:
    (action,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(action.choices)


def test_the_registry_and_the_parser_agree() -> None:
    assert list(subparsers()) == COMMAND_NAMES
    assert len(COMMAND_NAMES) == len(COMMANDS)
    expected = {"sim", "agent", "simulator", "router", "record", "replay", "analyze", "refilter", "experiment", "check-condition", "schema"}
    assert expected <= set(COMMAND_NAMES), expected - set(COMMAND_NAMES)


@pytest.mark.parametrize("cmd", COMMAND_NAMES)
def test_every_command_explains_its_flags(cmd: str, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "400")  # no wrapping: a flag is never cut in two
    text = help_text([cmd], capsys)
    assert text.startswith(f"usage: swarm {cmd} "), text[:200]
    for action in subparsers()[cmd]._actions:
        if action.help != argparse.SUPPRESS:
            for opt in action.option_strings:
                assert whole_word(opt, text), f"{opt} missing from swarm {cmd} --help"
    if cmd in ("agent", "simulator", "router", "record", "replay"):
        for flag in ZENOH_FLAGS:
            assert whole_word(flag, text), f"{flag} missing from swarm {cmd} --help"


def test_top_level_help_lists_every_command(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "400")
    text = help_text([], capsys)
    assert text.startswith("usage: swarm ")
    section = text.split("positional arguments:\n", 1)[1].split("\n\n", 1)[0]
    # "  COMMAND", then one line per command: four spaces, its name, its one-line help
    listed = re.findall(r"^    (\S+)", section, flags=re.MULTILINE)
    assert listed == COMMAND_NAMES, section
    flat = " ".join(section.split())
    for mod in command_modules():
        assert f"{mod.NAME} {' '.join(mod.HELP.split())}" in flat, mod.NAME


def test_the_launchers_entry_point_runs() -> None:
    """Launchers start agents as ``python -m services.cli``: that entry point must work from a fresh interpreter."""
    r = run("--help")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("usage: swarm ") and whole_word("agent", r.stdout)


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


def test_router_and_agent_run_and_stop_cleanly(procs) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = procs.start([*SWARM, "router", "--listen", endpoint])
    router.wait_for_line("listening", timeout=30)
    agent = procs.start([*SWARM, "agent", "--robot", "r0", "--connect", endpoint])
    agent.wait_for_line("agent up", stream="stderr", timeout=30)
    agent.send_signal(signal.SIGTERM)
    assert agent.wait(timeout=20) == 0, agent.output()
    agent.wait_for_line("final periods", stream="stderr", timeout=5)  # its counters, logged on the way out
    router.send_signal(signal.SIGINT)
    assert router.wait(timeout=20) == 0, router.output()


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
