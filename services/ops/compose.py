"""``swarm compose``: a docker compose file for a simulated swarm of N robots, with its configs.

One service per process, as deployed: a router (``swarm router`` or ``zenohd``), the simulator, one
agent per robot (``r0`` .. ``rN-1``, unique ids, each its own container) or, with ``agents_per_process``
K > 1, one agent host per K robots (``agent-r0-r2`` runs ``swarm agent --robots r0,r1,r2``; its health
check expects every hosted robot's token), and optionally the recorder writing MCAP into a bind-mounted folder. Every client connects to the router by its service name.
Health checks are ``swarm status --expect ROBOT/ROLE`` (the router's: that it answers); restart
policies follow the supervision semantics: the router and the agents come back after a crash (a
restarted agent rejoins; the simulator rides out a router outage), the simulator is the bounded job
(its exit ends the run), the recorder is not restarted over its file. ``run.sh`` beside the file runs it:
``up --detach``, the logs followed, until the simulator exits, then every container stopped, with the
simulator's exit status. Not ``up --exit-code-from simulator``: it implies ``--abort-on-container-exit``,
which stops the whole swarm when any container exits, before its restart policy can bring it back.

The file works with ``docker compose`` (v2) and ``docker-compose`` (1.27 and later): the Compose
Specification without a ``version`` key, long-form ``depends_on`` with conditions.

``secure``: every process is an identity (services.ops.acl) and its container bind-mounts only that
identity's files (and the read-only ``status`` identity of the health checks). The keys, the password
dictionary and the client configs are mode 0600 in folders of mode 0700, for any user; the CA signs and is
discarded (no key that signs is in the deployment). Who may read them: written by root, they are given to
the images' user (uid 10001) as before; written by anyone else, they stay that user's and every container
runs as that user (``user: UID:GID``), so nothing needs to be readable by a second account. The images
run under any uid: nothing writes under their home; the recorder writes the bind-mounted ``recordings/``,
owned by the same user.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import yaml

from agents.settings import host_groups as agent_groups
from services.config.scenario import Scenario, encode_scenario

ROUTER_PORT = 7447
CONFIG_DIR = "compose-config"  # beside compose.yaml: the scenario and the router's configuration
RECORDINGS = "recordings"
IMAGE = "bayesian-rendezvous/swarm:latest"
RUN_SCRIPT = "run.sh"
# POSIX sh: docker compose (v2) or docker-compose (v1), whichever is installed (COMPOSE= chooses); the project
# name from COMPOSE_PROJECT_NAME as compose itself reads it. `wait` on a background `docker wait` so that
# Ctrl-C (or SIGTERM) is handled at once, not when the simulator ends.
RUN_SH = """#!/bin/sh
# Runs this swarm until its simulator (the bounded job) exits, and exits with the simulator's status
# (0 run complete, 1 run INCOMPLETE, 2 an error, 130 interrupted). Detached, with the logs followed, so
# that a container which crashes is brought back by its restart policy: `up --exit-code-from simulator`
# would stop every container as soon as any one exits. At the end, or on Ctrl-C, every container is
# stopped (SIGTERM: the recorder closes its file); `docker compose down` removes them.
#   COMPOSE="docker-compose" ./run.sh    chooses the tool (default: docker compose if installed)
#   COMPOSE_PROJECT_NAME=NAME ./run.sh   the project's name (default: this folder's)
set -u
cd "$(dirname "$0")"
if [ -z "${COMPOSE:-}" ]; then
    if docker compose version >/dev/null 2>&1; then COMPOSE="docker compose"; else COMPOSE="docker-compose"; fi
fi
$COMPOSE up --detach "$@" || exit $?
$COMPOSE logs --follow --no-color & logs=$!
waiter=""
stop() {
    [ -n "$waiter" ] && kill $waiter 2>/dev/null
    $COMPOSE stop >/dev/null 2>&1  # each service's stop_grace_period
    # the log follower ends with the last container; 10 s at most, and nothing of this script outlives it
    i=0
    while kill -0 $logs 2>/dev/null && [ $i -lt 10 ]; do sleep 1; i=$((i + 1)); done
    kill $logs 2>/dev/null
    wait $logs 2>/dev/null
}
trap 'trap - INT TERM; echo "run.sh: interrupted: stopping the swarm" >&2; stop; exit 130' INT TERM
sim=$($COMPOSE ps -q simulator)
if [ -z "$sim" ]; then
    echo "run.sh: no simulator container in this project" >&2; stop; exit 2
fi
docker wait "$sim" >/dev/null & waiter=$!
wait $waiter
status=$(docker inspect --format '{{.State.ExitCode}}' "$sim")
echo "run.sh: the simulator exited with status $status: stopping the swarm" >&2
stop
exit "$status"
"""
ZENOHD_IMAGE = "bayesian-rendezvous/zenohd:1.10.2"
ROUTERS = ("swarm", "zenohd")
CONTAINER_UID = 10001  # the images' user (deploy/Dockerfile, deploy/zenohd.Dockerfile)


@dataclass
class ComposeSettings:
    scenario: Scenario  # its robots, seed, duration, noise: the simulator's and the agents' file
    controller: str = "bayesian"
    realtime: bool = False
    record: bool = False
    secure: bool = False
    router: str = "swarm"  # "swarm" (swarm router) | "zenohd"
    swarm: str = "compose"
    image: str = IMAGE
    zenohd_image: str = ZENOHD_IMAGE
    wait_agents: float = 120.0  # [s] containers of N fresh interpreters start slower than processes
    log_level: str = "info"
    extra_env: dict[str, str] = field(default_factory=dict)
    # hosts > 1: a router per host on its own network, linked to host 0's router over a network of the
    # routers ("link"); agents alternate between hosts, the simulator and recorder are on host 0
    hosts: int = 1
    # K > 1: one agent container per K robots (an agent host: their agents in one process)
    agents_per_process: int = 1
    # "UID:GID" every container runs as; None: the images' own user (uid 10001). write_compose sets it for a
    # --secure swarm written by a user other than root: the 0600 secrets are that user's, and stay so
    user: str | None = None

    def __post_init__(self) -> None:
        if self.agents_per_process < 1:
            raise ValueError(f"agents per process must be >= 1, not {self.agents_per_process}")
        groups = len(agent_groups(self.scenario.robot_names(), self.agents_per_process))
        if self.hosts < 1 or self.hosts > groups:
            what = "the number of robots" if self.agents_per_process == 1 else f"the number of agent containers ({groups})"
            raise ValueError(f"hosts must be between 1 and {what}, not {self.hosts}")
        if self.secure and self.agents_per_process > 1:
            raise ValueError("--secure gives each robot's identity its own keys only: an agent host's identity is not generated yet (use --agents-per-process 1)")
        if self.router not in ROUTERS:
            raise ValueError(f"router must be one of {', '.join(ROUTERS)}, not {self.router!r}")
        if self.secure and self.hosts > 1:
            raise ValueError("--secure spans one host for now: the linked routers' credentials and rules are not generated")
        if self.user is not None and not re.fullmatch(r"\d+:\d+", self.user):
            raise ValueError(f"user must be UID:GID (numbers), not {self.user!r}")

    def owner(self) -> tuple[int, int]:
        """(uid, gid) the containers run as: ``user``, or the images' own."""
        if self.user is None:
            return CONTAINER_UID, CONTAINER_UID
        uid, gid = self.user.split(":")
        return int(uid), int(gid)


def router_config(connect: str | None = None) -> str:
    """A router's json5: every interface in its container, no multicast (the compose network is explicit);
    ``connect``: the router it links to (another host's)."""
    link = f'  connect: {{ endpoints: ["{connect}"] }},   // the first host\'s router: the swarm spans both\n' if connect else ""
    return (
        "// The swarm's router in its container: clients reach it as tcp/<service>:7447 on its network.\n"
        "// Generated by swarm compose; zenohd and swarm router read it alike.\n"
        "{\n"
        '  mode: "router",\n'
        f'  listen: {{ endpoints: ["tcp/0.0.0.0:{ROUTER_PORT}"] }},\n'
        f"{link}"
        "  scouting: { multicast: { enabled: false } },\n"
        "}\n"
    )


def router_names(s: "ComposeSettings") -> list[str]:
    return ["router"] if s.hosts == 1 else [f"router-{k}" for k in range(s.hosts)]


def host_of(s: "ComposeSettings", robot_index: int) -> int:
    """The host an agent runs on: robots (agent containers, with ``agents_per_process`` > 1) alternate between hosts."""
    return robot_index % s.hosts


class _Dumper(yaml.SafeDumper):
    """Every service spelled out in full: no YAML anchors and aliases for the configs they share."""

    def ignore_aliases(self, data: object) -> bool:
        return True


SECURE = "secure"  # under compose-config/: the CA, certificates, keys, passwords, router and client configs


def _identity_config(name: str) -> str:
    return f"/config/{SECURE}/clients/{name}.json5"


def _status_check(*expect: str, interval: str = "15s", router: str = "router", secure: bool = False, swarm: str | None = None) -> dict:
    where = ["--zenoh-config", _identity_config("status")] if secure else ["--connect", f"tcp/{router}:{ROUTER_PORT}"]
    # in its own swarm: another swarm's r0 on the same router must not make this one's r0 healthy
    cmd = ["CMD", "swarm", "status", *where, *(["--swarm", swarm] if swarm else []), "--window", "0", "--quiet"]
    for e in expect:
        cmd += ["--expect", e]
    # each check is a fresh interpreter (about 0.3 s of CPU): every 15 s, but every 5 s where a service waits on it
    return {"test": cmd, "interval": interval, "timeout": "10s", "retries": 6, "start_period": "60s"}


def compose_document(s: ComposeSettings) -> dict:
    """The compose file as a dict (``yaml.dump`` of it is the file)."""
    names = s.scenario.robot_names()
    routers = router_names(s)
    config = {"type": "bind", "source": f"./{CONFIG_DIR}", "target": "/config", "read_only": True}

    def mounts(identity: str) -> list[dict]:
        """What a service's container sees under /config: everything, or (secure) the scenario and its own
        identity's secrets only, plus the read-only ``status`` identity its health check uses; never another
        identity's key or password."""
        if not s.secure:
            return [config]
        files = ["scenario.toml", f"{SECURE}/certs/ca.pem"]
        for who in dict.fromkeys([identity, "status"]):
            if who == "router":
                files += [f"{SECURE}/router.json5", f"{SECURE}/usrpwd.txt"]
            else:
                files.append(f"{SECURE}/clients/{who}.json5")
            files += [f"{SECURE}/certs/{who}.pem", f"{SECURE}/keys/{who}-key.pem"]
        return [{"type": "bind", "source": f"./{CONFIG_DIR}/{f}", "target": f"/config/{f}", "read_only": True} for f in files]
    env = {"PYTHONUNBUFFERED": "1", **s.extra_env}
    multi = s.hosts > 1

    def client(host: int, identity: str) -> list[str]:
        if s.secure:  # TLS with the identity's certificate, its password, client mode: all in its file
            return ["--zenoh-config", _identity_config(identity), "--swarm", s.swarm, "--log-level", s.log_level]
        return ["--mode", "client", "--connect", f"tcp/{routers[host]}:{ROUTER_PORT}", "--swarm", s.swarm, "--log-level", s.log_level]

    def check(*expect: str, interval: str = "15s", host: int = 0) -> dict:
        return _status_check(*expect, interval=interval, router=routers[host], secure=s.secure, swarm=s.swarm)

    def placed(svc: dict, host: int, router_ready: str) -> dict:
        svc["depends_on"] = {routers[host]: {"condition": router_ready}}
        if multi:
            svc["networks"] = [f"host{host}"]
        return svc

    services: dict[str, dict] = {}
    router_ready = "service_started" if s.router == "zenohd" else "service_healthy"  # the zenohd image has no swarm status
    for k, name in enumerate(routers):
        cfg_file = f"/config/{SECURE}/router.json5" if s.secure else f"/config/{name}.json5"
        if s.router == "zenohd":
            router: dict = {"image": s.zenohd_image, "command": ["-c", cfg_file], "volumes": mounts("router")}
        else:
            router = {
                "image": s.image,
                "command": ["router", "--zenoh-config", cfg_file, "--log-level", s.log_level],
                "volumes": mounts("router"),
                "environment": env,
                "healthcheck": _status_check(interval="5s", router="127.0.0.1") if not s.secure else check(interval="5s"),
            }
        router["restart"] = "unless-stopped"
        router["stop_grace_period"] = "10s"
        if multi:
            router["networks"] = [f"host{k}", "link"]
        services[name] = router
    clock = ["--realtime"] if s.realtime else []
    # the bounded job: its exit is the run's end (run.sh waits for it)
    services["simulator"] = placed({
        "image": s.image,
        "command": ["simulator", "--scenario", "/config/scenario.toml", "--controller", s.controller, *clock,
                    "--wait-agents", f"{s.wait_agents:g}", *client(0, "simulator")],
        "volumes": mounts("simulator"),
        "environment": env,
        "restart": "no",
        "healthcheck": check("world/simulator"),
        "stop_grace_period": "10s",
    }, 0, router_ready)  # fmt: skip
    if s.record:
        services["recorder"] = placed({
            "image": s.image,
            "command": ["record", "/recordings/run.mcap", *client(0, "recorder")],
            "volumes": [*mounts("recorder"), {"type": "bind", "source": f"./{RECORDINGS}", "target": "/recordings"}],
            "environment": env,
            "restart": "no",  # a restarted recorder would start its file again: a lost recorder is a lost recording, said by its exit
            "healthcheck": check("world/recorder", interval="5s"),
            "stop_grace_period": "20s",  # it closes the file (summary and index) on SIGTERM
        }, 0, router_ready)  # fmt: skip
        services["simulator"]["depends_on"]["recorder"] = {"condition": "service_healthy"}
    for i, (label, robots) in enumerate(agent_groups(names, s.agents_per_process).items()):
        h = host_of(s, i)
        who = ["--robot", robots[0]] if len(robots) == 1 else ["--robots", ",".join(robots)]
        services[f"agent-{label}"] = placed({
            "image": s.image,
            "command": ["agent", *who, "--scenario", "/config/scenario.toml", "--controller", s.controller,
                        "--clock", "realtime" if s.realtime else "lockstep", *client(h, robots[0])],
            "volumes": mounts(robots[0]),
            "environment": env,
            "restart": "on-failure",  # a crashed agent comes back and rejoins; one stopped by the run's end does not
            "healthcheck": check(*(f"{r}/agent" for r in robots), host=h),
            "stop_grace_period": "10s",
        }, h, router_ready)  # fmt: skip
    if s.user is not None:
        for svc in services.values():
            svc["user"] = s.user
    doc: dict = {"services": services}  # no top-level name: docker-compose 1.x refuses it (the project is the folder, or -p)
    if multi:
        doc["networks"] = {**{f"host{k}": {} for k in range(s.hosts)}, "link": {}}
    return doc


def _write_secure(s: ComposeSettings, where: Path) -> list[Path]:
    """A fresh CA (discarded once it has signed), a certificate and a password per identity, the router's rules
    (from the robot list) and client configs, as the containers see them under /config/secure; secrets 0600 in
    0700 folders, owned by the user the containers run as."""
    from services.ops.acl import write_secure_configs

    names = s.scenario.robot_names()
    services = ("simulator", "status", *(("recorder",) if s.record else ()))
    written = write_secure_configs(where, s.swarm, names, f"tls/router:{ROUTER_PORT}", services=services, root=f"/config/{SECURE}", force=True)
    if os.geteuid() == 0:  # root reads them anyway; the containers' user must own them (uid 10001 unless told)
        uid, gid = s.owner()
        for path in [where, *where.rglob("*")]:
            os.chown(path, uid, gid)
    return list(written.files)


def write_compose(s: ComposeSettings, out: Path) -> list[Path]:
    """Write ``compose.yaml``, ``compose-config/`` (and ``recordings/``) into ``out``; the files written."""
    if s.secure and os.geteuid() != 0:
        # a user cannot give files to uid 10001, and must not make them readable by all: the containers run as that user
        if s.user is None:
            s = replace(s, user=f"{os.geteuid()}:{os.getegid()}")
        elif s.owner()[0] != os.geteuid():
            raise ValueError(f"--secure written by uid {os.geteuid()}: the containers must run as that uid to read its 0600 secrets, not as {s.user}")
    out.mkdir(parents=True, exist_ok=True)
    cfg = out / CONFIG_DIR
    cfg.mkdir(exist_ok=True)
    written = []
    scenario = cfg / "scenario.toml"
    scenario.write_text(encode_scenario(s.scenario))
    written.append(scenario)
    for k, name in enumerate(router_names(s)):
        router = cfg / f"{name}.json5"
        router.write_text(router_config(None if k == 0 else f"tcp/{router_names(s)[0]}:{ROUTER_PORT}"))
        written.append(router)
    if s.record:
        rec = out / RECORDINGS
        rec.mkdir(exist_ok=True)
        if not s.secure:
            rec.chmod(0o777)  # the containers' user (uid 10001) writes here, whoever owns the folder on the host
        else:  # the recorder's user owns the folder (by root: given to it; by a user: it runs as that user), nobody else writes
            rec.chmod(0o755)
            if os.geteuid() == 0:
                os.chown(rec, *s.owner())
        written.append(rec)
    if s.secure:
        written += _write_secure(s, cfg / SECURE)
    doc = compose_document(s)
    header = (
        f"# A simulated swarm of {len(s.scenario.robot_names())} robots ({s.controller}, "
        f"{'real time' if s.realtime else 'lockstep'}"
        + (f", {s.agents_per_process} robots' agents per container" if s.agents_per_process > 1 else "")
        + (f", {s.hosts} hosts: a router per host's network, linked over 'link'" if s.hosts > 1 else "")
        + "), generated by swarm compose.\n"
        + f"#   ./{RUN_SCRIPT}    (up --detach, the logs, until the simulator exits; its exit status; see the script)\n"
        + f"# The image: make image (tags {s.image}).\n"
        + (f"# Every container runs as {s.user}: the owner of compose-config/secure (keys and passwords mode 0600).\n" if s.user else "")
    )
    path = out / "compose.yaml"
    path.write_text(header + yaml.dump(doc, Dumper=_Dumper, sort_keys=False, default_flow_style=None, width=120))
    script = out / RUN_SCRIPT
    script.write_text(RUN_SH)
    script.chmod(0o755)
    return [path, script, *written]
