"""Where the ROS 2 tests find the implementations we did not write, built once per machine outside the clone:
the hiroz test robot (``make ros2-robot``) and zenoh-plugin-ros2dds (``make ros2dds``)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

TARGET = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "bayesian-rendezvous" / "zenoh-target" / "release"


def _built_or_skip(env: str, default: Path, how: str) -> Path:
    path = Path(os.environ.get(env) or default)
    if path.is_file():
        return path
    reason = f"no {path.name} at {path}: `{how}` builds it once"
    if os.environ.get("CI", "").strip().lower() in ("true", "1", "yes"):
        pytest.fail(f"CI=true and {reason}", pytrace=False)
    pytest.skip(reason)


def ros2_robot_or_skip() -> Path:
    """The hiroz test robot (tests/ros2_rs): ``SWARM_ROS2_ROBOT``, else the cache's."""
    return _built_or_skip("SWARM_ROS2_ROBOT", TARGET / "swarm-ros2-robot", "make ros2-robot")


def ros2dds_or_skip() -> Path:
    """zenoh-plugin-ros2dds, the shared library zenohd loads: ``SWARM_ROS2DDS``, else the cache's."""
    return _built_or_skip("SWARM_ROS2DDS", TARGET / "libzenoh_plugin_ros2dds.so", "make ros2dds")


def events(p, kind: str) -> list[dict]:  # type: ignore[no-untyped-def]  (p: conftest.Proc)
    """The JSON lines of ``kind`` the hiroz program printed so far (what the robot itself received)."""
    out = []
    for line in list(p.lines["stdout"]):
        if line.startswith("{"):
            e = json.loads(line)
            if e.get("event") == kind:
                out.append(e)
    return out


def start_bridge(procs, tmp_path: Path, monkeypatch) -> tuple[str, int]:  # type: ignore[no-untyped-def]
    """zenohd on a free loopback port loading zenoh-plugin-ros2dds on a DDS domain of its own, DDS discovery by
    unicast on loopback for this process and its children (CYCLONEDDS_URI): (endpoint, domain)."""
    import random

    from dds_robot import loopback_config
    from services.config.runtime import free_tcp_port
    from waiting import wait_port
    from zenohd import zenohd_or_skip

    monkeypatch.setenv("CYCLONEDDS_URI", loopback_config(tmp_path))
    monkeypatch.setenv("ROS_DISTRO", "jazzy")  # the bridge's graph format (16-byte GIDs from Iron on)
    port = free_tcp_port()
    domain = random.Random(port).randint(1, 200)  # two tests at once (xdist) do not share a domain
    endpoint = f"tcp/127.0.0.1:{port}"
    plugin = ros2dds_or_skip()
    router = procs.start([str(zenohd_or_skip()), "--no-multicast-scouting", "-l", endpoint, "--plugin-search-dir", str(plugin.parent),
                          "-P", "ros2dds", "--cfg", f"plugins/ros2dds/domain:{domain}"], env={**os.environ, "RUST_LOG": "info"})  # fmt: skip
    wait_port(port, router)
    router.wait_for_line("Successfully started plugin ros2dds", timeout=20)
    return endpoint, domain
