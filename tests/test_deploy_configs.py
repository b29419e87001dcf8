"""Every router configuration in deploy/ loads and routes, in the real zenohd and in ``swarm router``."""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from services.config.runtime import free_tcp_port
from services.config.zenoh_config import ZenohOptions, make_config
from tests.zenohd import zenohd_or_skip

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
# deploy/secure/ holds configs that need a deployment's own certificates and passwords: tests/test_security.py
CONFIGS = sorted(p for p in DEPLOY.rglob("*.json5") if "secure" not in p.parts)
SWARM = [sys.executable, "-m", "services.cli"]


def routes(endpoint: str, timeout: float = 20.0) -> bool:
    """Does a router at ``endpoint`` carry a put from one client session to another's subscriber?"""
    got = threading.Event()
    conf = make_config(ZenohOptions(mode="client", connect=(endpoint,)))
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            a, b = zenoh.open(conf), zenoh.open(conf)
        except Exception:
            time.sleep(0.2)
            continue
        try:
            b.declare_subscriber("deploy/check", lambda s: got.set())
            while time.monotonic() < deadline and not got.is_set():
                a.put("deploy/check", b"1")
                got.wait(0.2)
            return got.is_set()
        finally:
            a.close()
            b.close()
    return False


def test_there_are_configs_to_check() -> None:
    names = {p.relative_to(DEPLOY).as_posix() for p in CONFIGS}
    assert {"zenoh/router.json5", "zenoh/router-linked.json5", "zenoh/agent-client.json5", "compose-config/router.json5"} <= names, names


@pytest.mark.parametrize("config", CONFIGS, ids=lambda p: p.relative_to(DEPLOY).as_posix())
@pytest.mark.parametrize("router", ["zenohd", "swarm router"])
def test_a_deploy_config_loads_and_routes(procs, config: Path, router: str) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    if router == "zenohd":
        # the file's own listen endpoints are replaced by a free loopback port (the test's); a client's file
        # (an agent's) is loaded as a router's, which is what zenohd runs: every key of it is still validated
        cmd = [str(zenohd_or_skip()), "-c", str(config), f"--cfg=listen/endpoints:[\"{endpoint}\"]", '--cfg=mode:"router"']
    else:
        cmd = [*SWARM, "router", "--zenoh-config", str(config), "--listen", endpoint]
    p = procs.start(cmd)
    assert routes(endpoint), p.output()  # retried until the router listens
    assert p.poll() is None, p.output()
