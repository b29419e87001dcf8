"""``swarm compose``: the generated compose file's shape, and the shipped deploy/compose.yaml kept equal to it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import yaml

from services.config.scenario import decode_scenario

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
SWARM = [sys.executable, "-m", "services.cli"]


def generate(tmp_path: Path, *flags: str) -> dict:
    p = subprocess.run([*SWARM, "compose", "--out", str(tmp_path), *flags], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    return yaml.safe_load((tmp_path / "compose.yaml").read_text())


def test_one_service_per_process_with_unique_robots_health_checks_and_restart_policies(tmp_path: Path) -> None:
    doc = generate(tmp_path, "--robots", "6", "--record", "--realtime", "--seed", "3")
    services = doc["services"]
    agents = sorted(k for k in services if k.startswith("agent-"))
    assert agents == [f"agent-r{i}" for i in range(6)]
    robots = [services[a]["command"][services[a]["command"].index("--robot") + 1] for a in agents]
    assert len(set(robots)) == 6
    assert set(services) == {"router", "simulator", "recorder", *agents}
    for name, svc in services.items():
        assert svc["image"] == "bayesian-rendezvous/swarm:latest"
        test = svc["healthcheck"]["test"]
        assert test[:3] == ["CMD", "swarm", "status"] and ("tcp/router:7447" if name != "router" else "tcp/127.0.0.1:7447") in test
        if name != "router":
            cmd = svc["command"]
            assert cmd[cmd.index("--connect") + 1] == "tcp/router:7447" and cmd[cmd.index("--mode") + 1] == "client"
            assert svc["depends_on"]["router"]["condition"] == "service_healthy"
    assert services["agent-r4"]["healthcheck"]["test"][-2:] == ["--expect", "r4/agent"]
    assert services["router"]["restart"] == "unless-stopped"
    assert services["agent-r0"]["restart"] == "on-failure"
    assert services["simulator"]["restart"] == "no" and services["recorder"]["restart"] == "no"  # a YAML 'no', quoted
    assert "--realtime" in services["simulator"]["command"] and "--clock realtime" in " ".join(services["agent-r0"]["command"])
    assert services["simulator"]["depends_on"]["recorder"]["condition"] == "service_healthy"
    scn = decode_scenario((tmp_path / "compose-config" / "scenario.toml").read_text())
    assert scn.world.robots == 6 and scn.seed == 3 and scn.runs == 1
    assert (tmp_path / "recordings").stat().st_mode & 0o777 == 0o777
    assert "tcp/0.0.0.0:7447" in (tmp_path / "compose-config" / "router.json5").read_text()


def test_the_zenohd_router_variant(tmp_path: Path) -> None:
    doc = generate(tmp_path, "--robots", "2", "--router", "zenohd")
    router = doc["services"]["router"]
    assert router["image"].startswith("bayesian-rendezvous/zenohd:") and router["command"] == ["-c", "/config/router.json5"]
    assert doc["services"]["agent-r0"]["depends_on"]["router"]["condition"] == "service_started"


def test_the_shipped_compose_file_is_what_the_generator_writes(tmp_path: Path) -> None:
    generate(tmp_path, "--robots", "4")
    for rel in ("compose.yaml", "compose-config/scenario.toml", "compose-config/router.json5"):
        assert (DEPLOY / rel).read_text() == (tmp_path / rel).read_text(), f"deploy/{rel} is stale: run swarm compose --robots 4 --out deploy"


def test_two_hosts_a_router_each_linked_agents_alternate(tmp_path: Path) -> None:
    doc = generate(tmp_path, "--robots", "4", "--hosts", "2", "--realtime")
    s = doc["services"]
    assert set(doc["networks"]) == {"host0", "host1", "link"}
    assert s["router-0"]["networks"] == ["host0", "link"] and s["router-1"]["networks"] == ["host1", "link"]
    assert s["simulator"]["networks"] == ["host0"]
    for i in range(4):
        agent = s[f"agent-r{i}"]
        assert agent["networks"] == [f"host{i % 2}"]
        assert agent["command"][agent["command"].index("--connect") + 1] == f"tcp/router-{i % 2}:7447"
    linked = (tmp_path / "compose-config" / "router-1.json5").read_text()
    assert 'connect: { endpoints: ["tcp/router-0:7447"] }' in linked
    assert "connect" not in (tmp_path / "compose-config" / "router-0.json5").read_text().replace("clients reach", "")


def test_secure_every_process_is_an_identity_of_its_own(tmp_path: Path) -> None:
    doc = generate(tmp_path, "--robots", "3", "--secure", "--record")
    s = doc["services"]
    assert s["router"]["command"][:3] == ["router", "--zenoh-config", "/config/secure/router.json5"]
    for name, identity in [("simulator", "simulator"), ("recorder", "recorder"), ("agent-r0", "r0"), ("agent-r2", "r2")]:
        cmd = s[name]["command"]
        assert cmd[cmd.index("--zenoh-config") + 1] == f"/config/secure/clients/{identity}.json5", cmd
        assert "--connect" not in cmd and "--mode" not in cmd  # TLS endpoint and client mode come from the identity's file
        assert "/config/secure/clients/status.json5" in s[name]["healthcheck"]["test"]
    # each container holds its own identity's secrets (and the read-only status identity of its health check), no other's
    for name, identity in [("agent-r0", "r0"), ("agent-r1", "r1"), ("simulator", "simulator"), ("router", "router")]:
        seen = {m["target"] for m in s[name]["volumes"]}
        assert f"/config/secure/keys/{identity}-key.pem" in seen and "/config/secure/keys/status-key.pem" in seen, seen
        others = [p for p in seen if "/keys/" in p or "/clients/" in p or "usrpwd" in p]
        allowed = {f"/config/secure/keys/{identity}-key.pem", "/config/secure/keys/status-key.pem", "/config/secure/clients/status.json5",
                   f"/config/secure/clients/{identity}.json5", "/config/secure/usrpwd.txt" if identity == "router" else ""}  # fmt: skip
        assert set(others) <= allowed, (name, sorted(set(others) - allowed))
        assert all(m["read_only"] for m in s[name]["volumes"] if m["target"].startswith("/config"))
    secure = tmp_path / "compose-config" / "secure"
    router = (secure / "router.json5").read_text()
    assert '"default_permission": "deny"' in router and "swarm/compose/r2/cmd_vel" in router and "tls/0.0.0.0:7447" in router
    assert (secure / "keys" / "r1-key.pem").is_file() and (secure / "clients" / "r1.json5").is_file()
    r1 = (secure / "clients" / "r1.json5").read_text()
    assert "tls/router:7447" in r1 and '"user": "r1"' in r1


def test_compose_refuses_what_it_cannot_write(tmp_path: Path) -> None:
    p = subprocess.run([*SWARM, "compose", "--robots", "1", "--out", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "robots" in p.stderr and p.stderr.count("\n") == 1, p.stderr


def test_agents_per_process_one_container_per_group_of_robots_checked_robot_by_robot(tmp_path: Path) -> None:
    doc = generate(tmp_path, "--robots", "5", "--agents-per-process", "2", "--hosts", "2")
    s = doc["services"]
    agents = {k: v for k, v in s.items() if k.startswith("agent-")}
    assert list(agents) == ["agent-r0-r1", "agent-r2-r3", "agent-r4"]
    hosted = {"agent-r0-r1": ["r0", "r1"], "agent-r2-r3": ["r2", "r3"], "agent-r4": ["r4"]}
    for i, (name, robots) in enumerate(hosted.items()):
        cmd = agents[name]["command"]
        if len(robots) > 1:
            assert cmd[1:3] == ["--robots", ",".join(robots)] and "--robot" not in cmd
        else:
            assert cmd[1:3] == ["--robot", robots[0]]  # a group of one is an ordinary agent
        test = agents[name]["healthcheck"]["test"]
        assert [test[j + 1] for j, a in enumerate(test) if a == "--expect"] == [f"{r}/agent" for r in robots]
        assert agents[name]["networks"] == [f"host{i % 2}"]  # the containers alternate between hosts
        assert cmd[cmd.index("--connect") + 1] == f"tcp/router-{i % 2}:7447"
        assert agents[name]["restart"] == "on-failure"
    assert "2 robots' agents per container" in (tmp_path / "compose.yaml").read_text().splitlines()[0]
    for flags, needle in ((["--agents-per-process", "2", "--secure"], "--secure"), (["--agents-per-process", "3", "--hosts", "3"], "agent containers (2)")):
        p = subprocess.run([*SWARM, "compose", "--robots", "5", "--out", str(tmp_path / "x"), *flags], capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and needle in p.stderr and p.stderr.count("\n") == 1, p.stderr
