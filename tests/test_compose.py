"""``swarm compose``: the generated compose file's shape, and the shipped deploy/compose.yaml kept equal to it."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from processes import as_user
from services.config.scenario import decode_scenario

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
SWARM = [sys.executable, "-m", "services.cli"]
USER_UID = 1000  # the unprivileged user a root-run suite becomes for `swarm compose` (setpriv: no account needed)
IMAGE_UID = 10001  # the images' user (deploy/Dockerfile)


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
    for rel in ("compose.yaml", "run.sh", "compose-config/scenario.toml", "compose-config/router.json5"):
        assert (DEPLOY / rel).read_text() == (tmp_path / rel).read_text(), f"deploy/{rel} is stale: run swarm compose --robots 4 --out deploy"


def test_the_run_script_is_executable_sh_and_never_aborts_on_a_container_exit(tmp_path: Path) -> None:
    generate(tmp_path, "--robots", "2")
    script = tmp_path / "run.sh"
    assert script.stat().st_mode & 0o111 == 0o111
    assert subprocess.run(["sh", "-n", str(script)], capture_output=True).returncode == 0  # it parses as POSIX sh
    code = "\n".join(ln for ln in script.read_text().splitlines() if not ln.lstrip().startswith("#"))
    # --exit-code-from and --abort-on-container-exit stop the swarm when a crashed container exits (its restart lost)
    assert "up --detach" in code and "--exit-code-from" not in code and "--abort-on-container-exit" not in code
    assert 'exit "$status"' in code and "docker wait" in code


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


# ---------------------------------------------------------------- --secure: whose files, which modes


@pytest.fixture(params=["root", "user"])
def secure_run(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[Path, int, str | None]]:
    """``swarm compose --secure --record --robots 3`` run by root or by an unprivileged user: (its output, the uid
    that must own the secrets, the compose file's ``user``). A root-run suite drops to uid 1000 for "user" (in a
    folder of /tmp that uid owns); a user-run suite is "user" itself, and cannot be root."""
    as_root = os.geteuid() == 0
    if request.param == "root":
        if not as_root:
            pytest.skip(f"the root case needs root; this suite runs as uid {os.geteuid()}")
        head, base, owner, user = [], tmp_path, IMAGE_UID, None
    elif as_root:
        base = Path(tempfile.mkdtemp(prefix="swarm-compose-user-"))
        os.chown(base, USER_UID, USER_UID)
        head, owner, user = as_user(USER_UID), USER_UID, f"{USER_UID}:{USER_UID}"
    else:
        head, base, owner, user = [], tmp_path, os.geteuid(), f"{os.geteuid()}:{os.getegid()}"
    out = base / "run"
    try:
        p = subprocess.run([*head, *SWARM, "compose", "--out", str(out), "--robots", "3", "--secure", "--record"],
                           capture_output=True, text=True, timeout=60, cwd=REPO)  # fmt: skip
        assert p.returncode == 0, p.stderr
        yield out, owner, user
    finally:
        if base != tmp_path:
            shutil.rmtree(base)


def holders_of_the_key_of(cert_file: Path, folder: Path) -> list[Path]:
    """Every file under ``folder`` holding the private key of the certificate in ``cert_file``, whatever its name."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    spki = (serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
    want = x509.load_pem_x509_certificate(cert_file.read_bytes()).public_key().public_bytes(*spki)
    return [f for f in folder.rglob("*") if f.is_file() and b"PRIVATE KEY" in f.read_bytes()
            and serialization.load_pem_private_key(f.read_bytes(), password=None).public_key().public_bytes(*spki) == want]  # fmt: skip


def test_secure_secrets_are_0600_in_0700_folders_owned_by_the_containers_user(secure_run: tuple[Path, int, str | None]) -> None:
    out, owner, user = secure_run
    secure = out / "compose-config" / "secure"
    identities = ["router", "simulator", "recorder", "status", "r0", "r1", "r2"]
    secrets = [secure / "usrpwd.txt", *(secure / "keys" / f"{n}-key.pem" for n in identities),
               *(secure / "clients" / f"{n}.json5" for n in identities if n != "router")]  # fmt: skip
    assert sorted(p.name for p in (secure / "keys").iterdir()) == sorted(f"{n}-key.pem" for n in identities)
    for f in secrets:
        st = f.stat()
        assert (stat.S_IMODE(st.st_mode), st.st_uid) == (0o600, owner), (f, oct(st.st_mode), st.st_uid)
    for d in (secure, secure / "keys", secure / "clients"):
        st = d.stat()
        assert (stat.S_IMODE(st.st_mode), st.st_uid) == (0o700, owner), (d, oct(st.st_mode), st.st_uid)
    # nothing else is readable by another user but what is public: certificates, configs without a password, the compose file
    public = {"compose.yaml", "run.sh", "compose-config/scenario.toml", "compose-config/router.json5", "compose-config/secure/router.json5",
              *(f"compose-config/secure/certs/{n}.pem" for n in ["ca", *identities])}  # fmt: skip
    shared = {str(f.relative_to(out)) for f in out.rglob("*") if f.is_file() and f.stat().st_mode & 0o044}
    assert shared == public, sorted(shared ^ public)
    assert holders_of_the_key_of(secure / "certs" / "ca.pem", out) == [], "the CA's private key is in the deployment"
    rec = (out / "recordings").stat()
    assert (stat.S_IMODE(rec.st_mode), rec.st_uid) == (0o755, owner)  # the recorder's, written by no one else
    # the containers run as the owner (a user's run) or as the images' user (root's run), and mount their own secrets only
    services = yaml.safe_load((out / "compose.yaml").read_text())["services"]
    assert {name: svc.get("user") for name, svc in services.items()} == dict.fromkeys(services, user)
    for name, svc in services.items():
        identity = {"router": "router", "simulator": "simulator", "recorder": "recorder"}.get(name, name.removeprefix("agent-"))
        mounted = {m["target"].removeprefix("/config/secure/") for m in svc["volumes"] if "/secure/" in m["target"]}
        own = {f"keys/{identity}-key.pem", f"certs/{identity}.pem", "usrpwd.txt" if identity == "router" else f"clients/{identity}.json5"}
        status = {"keys/status-key.pem", "certs/status.pem", "clients/status.json5"}
        assert mounted == own | status | {"certs/ca.pem"} | ({"router.json5"} if identity == "router" else set()), (name, sorted(mounted))
        for m in svc["volumes"]:
            assert (out / m["source"]).exists(), (name, m["source"])
