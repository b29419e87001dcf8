"""The secure bus on real sessions: TLS with mutual authentication, user/password, access control (default deny).

Each test runs against both routers, ``swarm router --zenoh-config router.json5`` and ``zenohd -c router.json5``
(subprocesses on a free loopback port), with configurations made by ``write_secure_configs`` for swarm ``S`` and
robots r0..r2; the clients are in-process sessions opened from the generated client files. zenohd: ``$SWARM_ZENOHD``
or the ``make zenohd`` build; missing, its cases skip (fail with CI=true).
"""

from __future__ import annotations

import json
import socket
import stat
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import msgspec
import pytest
import zenoh

from services.config.runtime import free_tcp_port
from services.config.scenario import PROFILES, encode_scenario
from services.ops import acl as A
from services.ops import certs as C
from tests.zenohd import zenohd_or_skip

SWARM = [sys.executable, "-m", "services.cli"]
REPO = Path(__file__).resolve().parent.parent
S = "S"
ROBOTS = ("r0", "r1", "r2")
SERVICES = ("simulator", "recorder", "status")
SETTLE = 0.3  # [s] for declarations to reach the router and back
DEADLINE = 5.0  # [s] for something that must arrive


def wait_port(port: int, proc: subprocess.Popen, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"the router exited ({proc.returncode}) before listening:\n{proc.output()}")  # type: ignore[attr-defined]
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    pytest.fail(f"nothing listens on 127.0.0.1:{port} after {timeout:g} s")


class Secure:
    """A generated deployment and its running router."""

    def __init__(self, out: Path, port: int, kind: str) -> None:
        self.out, self.port, self.kind = out, port, kind
        self.endpoint = f"tls/127.0.0.1:{port}"

    def client_file(self, name: str) -> Path:
        return self.out / A.CLIENTS / f"{name}.json5"

    def client_doc(self, name: str) -> dict:
        return json5_doc(self.client_file(name))

    def config(self, name: str, change=None) -> zenoh.Config:  # type: ignore[no-untyped-def]
        if change is None:
            return zenoh.Config.from_file(str(self.client_file(name)))
        doc = self.client_doc(name)
        change(doc)
        return zenoh.Config.from_json5(json.dumps(doc))


def json5_doc(path: Path) -> dict:
    """The generated files are JSON under ``//`` comment lines."""
    return json.loads("".join(ln for ln in path.read_text().splitlines(keepends=True) if not ln.startswith("//")))


@pytest.fixture(scope="module", params=["swarm-router", "zenohd"])
def secure(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory, module_procs) -> Iterator[Secure]:  # type: ignore[no-untyped-def]
    kind = request.param
    if kind == "zenohd":
        cmd_head = [str(zenohd_or_skip()), "-c"]
    else:
        cmd_head = [*SWARM, "router", "--zenoh-config"]
    out = tmp_path_factory.mktemp(f"secure-{kind}")
    port = free_tcp_port()
    endpoint = f"tls/127.0.0.1:{port}"
    # also on 127.0.0.2 (loopback too), an address the router's certificate does not name
    A.write_secure_configs(out, S, ROBOTS, endpoint, services=SERVICES, listen=[endpoint, f"tls/127.0.0.2:{port}"])
    router = module_procs.start([*cmd_head, str(out / A.ROUTER_FILE)])
    wait_port(port, router)
    yield Secure(out, port, kind)
    router.terminate()
    router.wait(timeout=10)


@contextmanager
def sessions(sec: Secure, *names: str) -> Iterator[list[zenoh.Session]]:
    with ExitStack() as stack:
        out = []
        for n in names:
            s = zenoh.open(sec.config(n))
            stack.callback(s.close)
            out.append(s)
        yield out


def refused(config: zenoh.Config) -> str | None:
    """The error opening a session with ``config``, or None when it opened (then closed)."""
    try:
        s = zenoh.open(config)
    except zenoh.ZError as exc:
        return str(exc)
    s.close()
    return None


class Inbox:
    def __init__(self) -> None:
        self.keys: Counter[str] = Counter()
        self.lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.keys[str(sample.key_expr)] += 1

    def count(self, key: str | None = None) -> int:
        with self.lock:
            return sum(self.keys.values()) if key is None else self.keys[key]


def publish_until(arrived, *puts, deadline: float = DEADLINE, extra: int = 10) -> None:  # type: ignore[no-untyped-def]
    """Call every ``puts`` callable in turn until ``arrived()``, then ``extra`` rounds more (the forbidden ones had
    as many chances as the allowed one after it got through); fails at ``deadline``."""
    end = time.monotonic() + deadline
    while not arrived():
        if time.monotonic() > end:
            pytest.fail("the allowed message never arrived: the test cannot tell a denial from a broken bus")
        for put in puts:
            put()
        time.sleep(0.02)
    for _ in range(extra):
        for put in puts:
            put()
        time.sleep(0.01)
    time.sleep(SETTLE)


# ---------------------------------------------------------------- authentication


def test_the_right_credentials_open_a_session(secure: Secure) -> None:
    with sessions(secure, "r1") as (s,):
        assert list(s.info.routers_zid()), "r1's own credentials must reach the router"


def test_a_wrong_password_is_refused(secure: Secure) -> None:
    def wrong(doc: dict) -> None:
        doc["transport"]["auth"]["usrpwd"]["password"] = "not-the-password"

    assert refused(secure.config("r1", wrong)) is not None
    assert refused(secure.config("r1")) is None  # the same file with its own password opens


def test_another_identitys_password_is_refused(secure: Secure) -> None:
    """r1's user name with r2's password: the dictionary holds one password per user."""
    pw2 = secure.client_doc("r2")["transport"]["auth"]["usrpwd"]["password"]

    def swapped(doc: dict) -> None:
        doc["transport"]["auth"]["usrpwd"]["password"] = pw2

    assert refused(secure.config("r1", swapped)) is not None


def test_no_client_certificate_under_mutual_tls_is_refused(secure: Secure) -> None:
    def no_cert(doc: dict) -> None:
        tls = doc["transport"]["link"]["tls"]
        del tls["connect_certificate"], tls["connect_private_key"]
        tls["enable_mtls"] = False

    assert refused(secure.config("r1", no_cert)) is not None


def test_a_certificate_from_another_ca_is_refused(secure: Secure, tmp_path: Path) -> None:
    C.write_certs(C.CertSettings(out=tmp_path, names=("r1",)))

    def foreign(doc: dict) -> None:
        tls = doc["transport"]["link"]["tls"]
        tls["connect_certificate"] = str(C.cert_path(tmp_path, "r1"))
        tls["connect_private_key"] = str(C.key_path(tmp_path, "r1"))

    assert refused(secure.config("r1", foreign)) is not None


def test_no_credentials_cannot_even_open_a_session(secure: Secure) -> None:
    """Only the CA (it trusts the router): no certificate, no user. And plain TCP to the TLS port."""

    def bare(doc: dict) -> None:
        doc["transport"] = {"link": {"tls": {"root_ca_certificate": doc["transport"]["link"]["tls"]["root_ca_certificate"]}}}

    assert refused(secure.config("r1", bare)) is not None
    plain = zenoh.Config()
    plain.insert_json5("mode", '"client"')
    plain.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{secure.port}"]))
    plain.insert_json5("scouting/multicast/enabled", "false")
    assert refused(plain) is not None


def test_the_router_name_is_checked(secure: Secure) -> None:
    """The router's certificate names 127.0.0.1 and localhost, not 127.0.0.2 (a loopback address all the same)."""

    def elsewhere(doc: dict) -> None:
        doc["connect"]["endpoints"] = [f"tls/127.0.0.2:{secure.port}"]

    assert refused(secure.config("r1", elsewhere)) is not None

    def unchecked(doc: dict) -> None:
        elsewhere(doc)
        doc["transport"]["link"]["tls"]["verify_name_on_connect"] = False

    assert refused(secure.config("r1", unchecked)) is None  # the control: 127.0.0.2 answers, only its name was wrong

    def by_name(doc: dict) -> None:
        doc["connect"]["endpoints"] = [f"tls/localhost:{secure.port}"]

    assert refused(secure.config("r1", by_name)) is None


# ---------------------------------------------------------------- access control


def test_an_agent_commands_only_its_own_robot(secure: Secure) -> None:
    with sessions(secure, "simulator", "r1") as (sim, r1):
        inbox = Inbox()
        subs = [sim.declare_subscriber(f"swarm/{S}/{r}/cmd_vel", inbox) for r in ROBOTS]  # as the simulator does
        own, other = r1.declare_publisher(f"swarm/{S}/r1/cmd_vel"), r1.declare_publisher(f"swarm/{S}/r2/cmd_vel")
        time.sleep(SETTLE)
        publish_until(
            lambda: inbox.count(f"swarm/{S}/r1/cmd_vel") >= 3,
            lambda: own.put(b"mine"),
            lambda: other.put(b"forged"),
            lambda: r1.put(f"swarm/{S}/r0/cmd_vel", b"forged"),  # without a publisher, too
        )
        assert inbox.count(f"swarm/{S}/r1/cmd_vel") >= 3
        assert inbox.count(f"swarm/{S}/r2/cmd_vel") == 0 and inbox.count(f"swarm/{S}/r0/cmd_vel") == 0, inbox.keys
        for s in subs:
            s.undeclare()


def test_an_agent_reads_only_its_own_readings(secure: Secure) -> None:
    with sessions(secure, "simulator", "r1", "r2") as (sim, r1, r2):
        own2, spy_exact, spy_wild, spy_all = Inbox(), Inbox(), Inbox(), Inbox()
        subs = [
            r2.declare_subscriber(f"swarm/{S}/r2/obs", own2),
            r1.declare_subscriber(f"swarm/{S}/r2/obs", spy_exact),
            r1.declare_subscriber(f"swarm/{S}/*/obs", spy_wild),
            r1.declare_subscriber("**", spy_all),
        ]
        pub = sim.declare_publisher(f"swarm/{S}/r2/obs")
        time.sleep(SETTLE)
        publish_until(lambda: own2.count() >= 3, lambda: pub.put(b"reading"))
        assert own2.count() >= 3
        assert spy_exact.count() == spy_wild.count() == spy_all.count() == 0, (spy_exact.keys, spy_wild.keys, spy_all.keys)
        for s in subs:
            s.undeclare()


def test_mixed_credentials_match_no_identity(secure: Secure) -> None:
    """r1's certificate with r2's user and password: both are valid, so the session opens, but the subject is
    the certificate's CN AND the user name, so this matches no identity: default deny, it gets and sends nothing."""
    pw2 = secure.client_doc("r2")["transport"]["auth"]["usrpwd"]["password"]

    def mixed(doc: dict) -> None:
        doc["transport"]["auth"]["usrpwd"] = {"user": "r2", "password": pw2}

    with ExitStack() as stack:
        (sim,) = stack.enter_context(sessions(secure, "simulator"))
        chimera = zenoh.open(secure.config("r1", mixed))
        stack.callback(chimera.close)
        got, sim_in = Inbox(), Inbox()
        subs = [chimera.declare_subscriber(f"swarm/{S}/r2/obs", got), sim.declare_subscriber(f"swarm/{S}/r2/cmd_vel", sim_in)]
        obs = sim.declare_publisher(f"swarm/{S}/r2/obs")
        cmd = chimera.declare_publisher(f"swarm/{S}/r2/cmd_vel")
        time.sleep(SETTLE)
        for _ in range(20):
            obs.put(b"reading")
            cmd.put(b"twist")
            time.sleep(0.02)
        time.sleep(SETTLE)
        assert got.count() == 0 and sim_in.count() == 0, (got.keys, sim_in.keys)
        for s in subs:
            s.undeclare()


def test_the_recorder_hears_every_publisher(secure: Secure) -> None:
    """A regression: a client publisher sends only when it knows of a subscriber, so every publisher must be told of
    the recorder's swarm/S/** subscription (egress declare_subscriber) or a belief, which only the recorder
    subscribes to, never leaves the agent."""
    with sessions(secure, "recorder", "r1", "simulator") as (rec, r1, sim):
        inbox = Inbox()
        sub = rec.declare_subscriber(f"swarm/{S}/**", inbox)
        belief, pose = r1.declare_publisher(f"swarm/{S}/r1/belief"), sim.declare_publisher(f"swarm/{S}/r0/pose")
        time.sleep(SETTLE)
        publish_until(
            lambda: inbox.count(f"swarm/{S}/r1/belief") >= 1 and inbox.count(f"swarm/{S}/r0/pose") >= 1,
            lambda: belief.put(b"b"),
            lambda: pose.put(b"p"),
            extra=0,
        )
        forged = r1.declare_publisher(f"swarm/{S}/r1/pose")  # a robot may not fake its pose, even for the recorder
        for _ in range(10):
            forged.put(b"fake")
            time.sleep(0.01)
        time.sleep(SETTLE)
        assert inbox.count(f"swarm/{S}/r1/pose") == 0, inbox.keys
        sub.undeclare()


def test_liveliness_follows_the_acl(secure: Secure) -> None:
    """The simulator sees the agents' tokens, an agent the simulator's; a token on another robot's key goes nowhere;
    status sees every token (read-only)."""
    with sessions(secure, "simulator", "r1", "status") as (sim, r1, st):
        seen = Inbox()
        watch = sim.liveliness().declare_subscriber(f"swarm/{S}/*/alive/agent", seen, history=True)
        tokens = [r1.liveliness().declare_token(f"swarm/{S}/r1/alive/agent"), r1.liveliness().declare_token(f"swarm/{S}/r2/alive/agent")]
        sim_token = sim.liveliness().declare_token(f"swarm/{S}/world/alive/simulator")
        end = time.monotonic() + DEADLINE
        while seen.count(f"swarm/{S}/r1/alive/agent") == 0 and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(SETTLE)
        assert seen.count(f"swarm/{S}/r1/alive/agent") == 1 and seen.count(f"swarm/{S}/r2/alive/agent") == 0, seen.keys
        replies = {str(r.ok.key_expr) for r in r1.liveliness().get(f"swarm/{S}/world/alive/simulator", timeout=2.0) if r.ok}
        assert replies == {f"swarm/{S}/world/alive/simulator"}
        listed = {str(r.ok.key_expr) for r in st.liveliness().get("swarm/*/*/alive/*", timeout=2.0) if r.ok}
        assert listed == {f"swarm/{S}/r1/alive/agent", f"swarm/{S}/world/alive/simulator"}, listed
        for t in (*tokens, sim_token):
            t.undeclare()
        watch.undeclare()


# ---------------------------------------------------------------- the swarm still runs


def test_a_secure_lockstep_run_completes(secure: Secure, tmp_path: Path, procs) -> None:  # type: ignore[no-untyped-def]
    """The simulator and 2 agent processes, each with its own identity, through the secure router: 5 s of a
    2-robot scenario in lockstep."""
    fig = PROFILES["fig6b"]
    scn = msgspec.structs.replace(fig, runs=1, duration=5.0, controllers=["bayesian"], world=msgspec.structs.replace(fig.world, robots=2))
    scenario = tmp_path / "s.toml"
    scenario.write_text(encode_scenario(scn))
    common = ["--scenario", str(scenario), "--controller", "bayesian", "--swarm", S, "--mode", "client"]
    sim = procs.start([*SWARM, "simulator", *common, "--wait-agents", "60", "--zenoh-config", str(secure.client_file("simulator"))])
    agents = [
        procs.start([*SWARM, "agent", "--robot", r, *common, "--clock", "lockstep", "--zenoh-config", str(secure.client_file(r))])
        for r in ("r0", "r1")
    ]
    try:
        code = sim.wait(timeout=60)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the secure run did not end:\n{sim.output()}")
    assert code == 0, sim.output()
    sim.wait_for_line("run complete", timeout=5)
    for a in agents:
        assert a.wait(timeout=30) == 0, a.output()


# ---------------------------------------------------------------- the files


def test_certificates_name_their_identity(tmp_path: Path) -> None:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    files = C.write_certs(C.CertSettings(out=tmp_path, names=("router", "r0"), hosts={"router": ("router.lab", "10.0.0.2")}))
    ca = x509.load_pem_x509_certificate(C.ca_paths(tmp_path)[0].read_bytes())
    for name in ("router", "r0"):
        cert = x509.load_pem_x509_certificate(C.cert_path(tmp_path, name).read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        cert.verify_directly_issued_by(ca)
    router = x509.load_pem_x509_certificate(C.cert_path(tmp_path, "router").read_bytes())
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert set(san.get_values_for_type(x509.DNSName)) == {"router", "localhost", "router.lab"}
    assert {str(a) for a in san.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "10.0.0.2"}
    for f in files:
        mode = stat.S_IMODE(f.stat().st_mode)
        assert mode == (0o600 if f.name.endswith("-key.pem") else 0o644), (f, oct(mode))
    with pytest.raises(C.CertError, match="already has a CA"):
        C.write_certs(C.CertSettings(out=tmp_path, names=("r1",)))
    C.write_certs(C.CertSettings(out=tmp_path, names=("r1",), force=True))
    assert ca.fingerprint(ca.signature_hash_algorithm) != x509.load_pem_x509_certificate(C.ca_paths(tmp_path)[0].read_bytes()).fingerprint(
        ca.signature_hash_algorithm
    )


def test_the_certs_command(tmp_path: Path) -> None:
    run = lambda *a: subprocess.run([*SWARM, "certs", "--out", str(tmp_path), *a], capture_output=True, text=True, timeout=60)  # noqa: E731
    r = run("--names", "router,simulator,r0", "--hosts", "router=router.lab")
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (tmp_path / "keys").iterdir()) == ["ca-key.pem", "r0-key.pem", "router-key.pem", "simulator-key.pem"]
    r = run("--names", "r1")
    assert r.returncode == 2 and "already has a CA" in r.stderr and "--force" in r.stderr
    assert run("--names", "r/1").returncode == 2


def test_secrets_are_private_and_the_acl_has_no_cross_robot_wildcard(tmp_path: Path) -> None:
    w = A.write_secure_configs(tmp_path, "demo", ("r0", "r1"), services=A.WORLD_SERVICES, gateways=("r1",))
    for f in w.files:
        secret = f.name.endswith("-key.pem") or f.name == A.DICTIONARY or f.parent.name == A.CLIENTS
        assert stat.S_IMODE(f.stat().st_mode) == (0o600 if secret else 0o644), f
    lines = (tmp_path / A.DICTIONARY).read_text().splitlines()
    users = dict(line.split(":", 1) for line in lines)
    assert set(users) == set(w.identities) and len(set(users.values())) == len(users)
    acl = json5_doc(tmp_path / A.ROUTER_FILE)["access_control"]
    assert acl["default_permission"] == "deny"
    subjects = {s["id"]: s for s in acl["subjects"]}
    for name in w.identities:
        assert subjects[name]["cert_common_names"] == [name] and subjects[name]["usernames"] == [name]
    rules = {r["id"]: r for r in acl["rules"]}
    for robot, other in (("r0", "r1"), ("r1", "r0")):
        for suffix in ("publish", "subscribe", "receive", "token", "watch", "see"):
            for ke in rules[f"{robot}/{suffix}"]["key_exprs"]:
                assert "*" not in ke and f"/{other}/" not in ke, (robot, suffix, ke)
    assert rules["gateway-r1/subscribe"]["key_exprs"] == ["swarm/demo/r1/cmd_vel"]


def test_the_generated_configs_load(tmp_path: Path) -> None:
    """zenoh.Config.from_file reads every file (the routers load the router's in the tests above)."""
    w = A.write_secure_configs(tmp_path, S, ROBOTS, services=A.WORLD_SERVICES, gateways=("r0",))
    zenoh.Config.from_file(str(tmp_path / A.ROUTER_FILE))
    for name in w.identities:
        zenoh.Config.from_file(str(tmp_path / A.CLIENTS / f"{name}.json5"))


def test_shipped_deploy_secure_is_generated_and_holds_no_secret(tmp_path: Path) -> None:
    shipped = REPO / "deploy" / "secure"
    A.write_secure_configs(tmp_path, "compose", ("r0", "r1", "r2", "r3"), "tls/router:7447",
                           services=("simulator", "recorder", "viewer", "status"), root="/config/secure", secrets_too=False)  # fmt: skip
    made = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
    assert made == sorted(p.relative_to(shipped) for p in shipped.rglob("*.json5")), "deploy/secure is out of date: see its README"
    for rel in made:
        assert (shipped / rel).read_text() == (tmp_path / rel).read_text(), f"deploy/secure/{rel} differs from what swarm secure-config makes"
        zenoh.Config.from_file(str(shipped / rel))
    for f in shipped.rglob("*.json5"):
        if f.parent.name == A.CLIENTS:
            assert json5_doc(f)["transport"]["auth"]["usrpwd"]["password"] == A.PASSWORD_PLACEHOLDER, f
    assert not list(shipped.rglob("*.pem")) and not (shipped / A.DICTIONARY).exists()
    ignored = (shipped / ".gitignore").read_text().split()
    assert {"keys/", "certs/", "usrpwd.txt"} <= set(ignored)
