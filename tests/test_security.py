"""The secure bus on real sessions: TLS with mutual authentication, user/password, access control (default deny).

Each test runs against both routers, ``swarm router --zenoh-config router.json5`` and ``zenohd -c router.json5``
(subprocesses on a free loopback port), with configurations made by ``write_secure_configs`` for swarm ``S`` and
robots r0..r2; the clients are in-process sessions opened from the generated client files. zenohd: ``$SWARM_ZENOHD``
or the ``make zenohd`` build; missing, its cases skip (fail with CI=true).

No test sleeps for the bus to settle: a publisher first waits until the router has told it of the subscriber
(``wait_until_matched``), and a test that shows a forbidden message goes nowhere ends on an event that a forbidden
message let through would have preceded: the *allowed* message sent after every forbidden one arriving along the
same path (one client's session to the router to one subscriber's session: Zenoh keeps a reliable priority's
messages in order along it), or a round trip of the forbidden party's own session through the router (a refused
query's final: see ``data_round_trip``).
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import threading
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import msgspec
import pytest
import zenoh

from services.config.runtime import free_tcp_port
from services.config.scenario import PROFILES, encode_scenario
from services.ops import acl as A
from services.ops import certs as C
from waiting import wait_port
from tests.waiting import wait_until_matched
from tests.zenohd import zenohd_or_skip

SWARM = [sys.executable, "-m", "services.cli"]
REPO = Path(__file__).resolve().parent.parent
S = "S"
ROBOTS = ("r0", "r1", "r2")
SERVICES = ("simulator", "recorder", "status")
DEADLINE = 10.0  # [s] for something that must arrive (a bound on a wait, never a delay)
BLOCK = zenoh.CongestionControl.BLOCK  # the tests' publishers never drop: a message missing was refused, not shed
# The routers log which ACL subject a session matched (Zenoh's access_control module, level info); the
# `swarm router` CLI leaves Zenoh's own log off, so the test starts it with that log on and nothing else changed.
ACL_LOG = "warn,zenoh::net::routing::interceptor::access_control=info"
SWARM_ROUTER_WITH_ACL_LOG = [
    sys.executable, "-c",
    f"import sys, zenoh; zenoh.init_log_from_env_or({ACL_LOG!r}); from services.cli import main; sys.exit(main())",
]  # fmt: skip
NO_SUBJECT = "did not match any configured ACL subject"  # the router's line for a session its ACL knows nothing of


class Secure:
    """A generated deployment and its running router."""

    def __init__(self, out: Path, port: int, kind: str, router) -> None:  # type: ignore[no-untyped-def]
        self.out, self.port, self.kind, self.router = out, port, kind, router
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
        cmd_head = [*SWARM_ROUTER_WITH_ACL_LOG, "router", "--zenoh-config"]
    out = tmp_path_factory.mktemp(f"secure-{kind}")
    port = free_tcp_port()
    endpoint = f"tls/127.0.0.1:{port}"
    # also on 127.0.0.2 (loopback too), an address the router's certificate does not name
    A.write_secure_configs(out, S, ROBOTS, endpoint, services=SERVICES, listen=[endpoint, f"tls/127.0.0.2:{port}"])
    router = module_procs.start([*cmd_head, str(out / A.ROUTER_FILE)], env={**os.environ, "RUST_LOG": ACL_LOG})
    wait_port(port, router)
    yield Secure(out, port, kind, router)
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
    """What a subscriber (or liveliness subscriber) got, by key and by payload; a test waits on it, not on the clock."""

    def __init__(self) -> None:
        self.keys: Counter[str] = Counter()
        self.payloads: Counter[bytes] = Counter()
        self.cond = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.cond:
            self.keys[str(sample.key_expr)] += 1
            self.payloads[sample.payload.to_bytes()] += 1
            self.cond.notify_all()

    def count(self, key: str | None = None) -> int:
        with self.cond:
            return sum(self.keys.values()) if key is None else self.keys[key]

    def wait(self, what: str, ready: Callable[[], bool], timeout: float = DEADLINE) -> None:
        """Until ``ready()`` (called under the inbox's lock: use ``keys``/``payloads``); fails naming ``what``."""
        with self.cond:
            if not self.cond.wait_for(ready, timeout):
                pytest.fail(f"{what} did not arrive within {timeout:g} s: the test cannot tell a denial from a broken bus ({dict(self.keys)})")


ROUNDS = 10


def exchange(allowed: Callable[[], None], inbox: Inbox, key: str, *forged: Callable[[], None], payload: bytes | None = None,
             rounds: int = ROUNDS) -> None:  # fmt: skip
    """``rounds`` rounds of every ``forged`` send, then the ``allowed`` one (its route already matched); returns once
    ``inbox`` holds all ``rounds`` allowed messages on ``key`` (by ``payload`` too, where a forged one shares the key):
    the last one left after every forged one."""
    for _ in range(rounds):
        for f in forged:
            f()
        allowed()
    if payload is None:
        inbox.wait(f"{rounds} allowed messages on {key}", lambda: inbox.keys[key] >= rounds)
    else:
        inbox.wait(f"{rounds} allowed {payload!r} on {key}", lambda: inbox.payloads[payload] >= rounds)


# Round trips through the router on one session's own link, for a session the ACL refuses something. Zenoh 1.10's
# router answers a request or an interest its ingress ACL drops with a final at once (zenoh/src/net/primitives/demux.rs:
# "we need to send response final / declare final to avoid timeout"), in the order it handles that session's messages.
# A query (a request) travels at the data's priority (Data) and its final comes back at the same one; a liveliness
# query (an interest) at Control, with declarations (tokens, subscriptions). Each lane keeps its order both ways, so
# once the round trip returns, the router has handled everything the session sent before it on that lane, and the
# session has been handed everything the router routed to it before. A timeout would be an error reply: `== []` is a final.


def data_round_trip(session: zenoh.Session) -> None:
    """No identity may query: the router refuses this get and answers with its final (Data lane)."""
    replies = list(session.get(f"swarm/{S}/round-trip", timeout=DEADLINE))
    assert replies == [], f"a query nobody may make got {replies}"


def control_round_trip(session: zenoh.Session, key: str = f"swarm/{S}/round-trip/alive/none") -> list[str]:
    """A liveliness query (Control lane) on a key no token has: the router answers or refuses it at once; the keys."""
    replies = list(session.liveliness().get(key, timeout=DEADLINE))
    assert all(r.ok for r in replies), f"the liveliness query failed: {replies}"
    return [str(r.ok.key_expr) for r in replies]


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
        own = r1.declare_publisher(f"swarm/{S}/r1/cmd_vel", congestion_control=BLOCK)
        other = r1.declare_publisher(f"swarm/{S}/r2/cmd_vel", congestion_control=BLOCK)
        wait_until_matched(own)
        # r1 -> router -> simulator for all three: a forged twist let through would arrive before the last own one
        exchange(
            lambda: own.put(b"mine"),
            inbox,
            f"swarm/{S}/r1/cmd_vel",
            lambda: other.put(b"forged"),
            lambda: r1.put(f"swarm/{S}/r0/cmd_vel", b"forged", congestion_control=BLOCK),  # without a publisher, too
        )
        assert inbox.count(f"swarm/{S}/r1/cmd_vel") == ROUNDS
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
        pub = sim.declare_publisher(f"swarm/{S}/r2/obs", congestion_control=BLOCK)
        wait_until_matched(pub)
        # r2's copies arriving say the readings were routed; r1's round trip after that bounds what reached r1
        exchange(lambda: pub.put(b"reading"), own2, f"swarm/{S}/r2/obs")
        data_round_trip(r1)  # and a reading routed to r1 would have been handed over before this final
        assert own2.count() == ROUNDS
        assert spy_exact.count() == spy_wild.count() == spy_all.count() == 0, (spy_exact.keys, spy_wild.keys, spy_all.keys)
        for s in subs:
            s.undeclare()


def test_a_certificate_with_another_identitys_password_opens_a_session_that_can_do_nothing(secure: Secure) -> None:
    """r1's certificate with r0's real user name and password. Zenoh checks each alone (a certificate the CA
    signed; a user:password pair of the dictionary), so the session opens; the ACL subject is the certificate's
    CN AND the user name, and r1+r0 is no subject: the router says so and denies it everything, while r0's own
    session does each of the same things on the same router."""
    own0 = secure.client_doc("r0")["transport"]["auth"]["usrpwd"]

    def chimera_config(doc: dict) -> None:
        doc["transport"]["auth"]["usrpwd"] = dict(own0)

    with ExitStack() as stack:
        sim, r0, r1, st = stack.enter_context(sessions(secure, "simulator", "r0", "r1", "status"))
        chimera = zenoh.open(secure.config("r1", chimera_config))
        stack.callback(chimera.close)
        # authenticated (TLS and usrpwd passed), and the router's ACL found no subject for it: default deny
        assert list(chimera.info.routers_zid()), "the mixed credentials must open a session: both halves are valid"
        secure.router.wait_for_line(f"{chimera.info.zid()} {NO_SUBJECT}", timeout=DEADLINE)
        assert not any(f"{z} {NO_SUBJECT}" in line for z in (r0.info.zid(), r1.info.zid()) for line in secure.router.lines["stdout"])

        # publish r0's cmd_vel: never told of the simulator's subscriber, and what it sends reaches nobody
        cmds = Inbox()
        subs = [sim.declare_subscriber(f"swarm/{S}/r0/cmd_vel", cmds)]
        own = r0.declare_publisher(f"swarm/{S}/r0/cmd_vel", congestion_control=BLOCK)
        wait_until_matched(own)  # the simulator's subscription is at the router
        forged = chimera.declare_publisher(f"swarm/{S}/r0/cmd_vel", congestion_control=BLOCK)
        control_round_trip(chimera)  # the router has answered the publisher's interest: it declared no subscriber to it
        assert not forged.matching_status.matching
        for _ in range(ROUNDS):
            forged.put(b"forged")
            chimera.put(f"swarm/{S}/r0/cmd_vel", b"forged", congestion_control=BLOCK)  # without a publisher, too
        data_round_trip(chimera)  # every forged put the client sent has been handled: one let through is queued to the simulator
        exchange(lambda: own.put(b"mine"), cmds, f"swarm/{S}/r0/cmd_vel", payload=b"mine")  # queued behind it
        assert cmds.payloads[b"forged"] == 0 and cmds.payloads[b"mine"] == ROUNDS, cmds.payloads

        # receive r0's obs: r0 gets every reading, the chimera none, on the exact key or on everything
        got0, spy = Inbox(), Inbox()
        subs += [r0.declare_subscriber(f"swarm/{S}/r0/obs", got0), chimera.declare_subscriber(f"swarm/{S}/r0/obs", spy),
                 chimera.declare_subscriber("**", spy)]  # fmt: skip
        control_round_trip(chimera)  # its subscriptions have reached the router (and been refused)
        obs = sim.declare_publisher(f"swarm/{S}/r0/obs", congestion_control=BLOCK)
        wait_until_matched(obs)
        exchange(lambda: obs.put(b"reading"), got0, f"swarm/{S}/r0/obs")
        data_round_trip(chimera)  # a reading routed to it would have been handed over before this final
        assert spy.count() == 0, spy.keys

        # declare r0's agent token: nobody sees it or finds it; r0's own token, declared after, is seen
        agent0 = f"swarm/{S}/r0/alive/agent"
        alive = Inbox()
        watch = [sim.liveliness().declare_subscriber(f"swarm/{S}/*/alive/agent", alive, history=True)]
        control_round_trip(sim)  # the simulator's watch is at the router
        forged_token = chimera.liveliness().declare_token(agent0)
        assert control_round_trip(chimera, agent0) == [agent0]  # its own session answers for its own token, locally
        # ... and the router has handled the declaration: passed on, it would be queued to the simulator already
        tokens = [r1.liveliness().declare_token(f"swarm/{S}/r1/alive/agent")]
        alive.wait("r1's token", lambda: alive.keys[f"swarm/{S}/r1/alive/agent"] >= 1)
        assert alive.count(agent0) == 0, alive.keys
        assert control_round_trip(st, f"swarm/{S}/*/alive/*") == [f"swarm/{S}/r1/alive/agent"]  # the router's table has no r0
        forged_token.undeclare()  # from here on the chimera's session holds no token its own queries could answer locally
        tokens.append(r0.liveliness().declare_token(agent0))
        alive.wait("r0's own token", lambda: alive.keys[agent0] >= 1)  # the watcher sees an r0 token when r0 declares it

        # query and watch liveliness: r0 asks for the simulator's token and gets it; the chimera's queries are
        # refused (a final, no reply) though r0's, r1's and the simulator's tokens are there, and its watch hears nothing
        simulator = f"swarm/{S}/world/alive/simulator"
        tokens.append(sim.liveliness().declare_token(simulator))
        assert set(control_round_trip(sim, simulator)) == {simulator}  # its own round trip: the router holds the token now
        assert control_round_trip(r0, simulator) == [simulator]
        spy_alive = Inbox()
        watch.append(chimera.liveliness().declare_subscriber(f"swarm/{S}/**", spy_alive, history=True))
        assert control_round_trip(chimera, simulator) == []
        assert control_round_trip(chimera, f"swarm/{S}/**") == []  # and the watch's history would have come before this
        assert spy_alive.count() == 0 and spy.count() == 0, (spy_alive.keys, spy.keys)
        for x in (*tokens, *watch, *subs, forged, own, obs):
            x.undeclare()


def test_the_recorder_hears_every_publisher(secure: Secure) -> None:
    """A regression: a client publisher sends only when it knows of a subscriber, so every publisher must be told of
    the recorder's swarm/S/** subscription (egress declare_subscriber) or a belief, which only the recorder
    subscribes to, never leaves the agent."""
    with sessions(secure, "recorder", "r1", "simulator") as (rec, r1, sim):
        inbox = Inbox()
        sub = rec.declare_subscriber(f"swarm/{S}/**", inbox)
        belief = r1.declare_publisher(f"swarm/{S}/r1/belief", congestion_control=BLOCK)
        pose = sim.declare_publisher(f"swarm/{S}/r0/pose", congestion_control=BLOCK)
        wait_until_matched(belief)  # the regression: without the egress rule this never happens
        wait_until_matched(pose)
        pose.put(b"p")
        inbox.wait("the simulator's pose", lambda: inbox.keys[f"swarm/{S}/r0/pose"] >= 1)
        forged = r1.declare_publisher(f"swarm/{S}/r1/pose", congestion_control=BLOCK)  # a robot may not fake its pose, even for the recorder
        # r1 -> router -> recorder for both: a forged pose let through would arrive before the last belief
        exchange(lambda: belief.put(b"b"), inbox, f"swarm/{S}/r1/belief", lambda: forged.put(b"fake"))
        assert inbox.count(f"swarm/{S}/r1/pose") == 0, inbox.keys
        sub.undeclare()


def test_liveliness_follows_the_acl(secure: Secure) -> None:
    """The simulator sees the agents' tokens, an agent the simulator's; a token on another robot's key goes nowhere;
    status sees every token (read-only)."""
    with sessions(secure, "simulator", "r1", "status") as (sim, r1, st):
        seen = Inbox()
        watch = sim.liveliness().declare_subscriber(f"swarm/{S}/*/alive/agent", seen, history=True)
        # the forged token first: r1 -> router -> simulator for both, so it would be seen before r1's own
        tokens = [r1.liveliness().declare_token(f"swarm/{S}/r2/alive/agent"), r1.liveliness().declare_token(f"swarm/{S}/r1/alive/agent")]
        sim_token = sim.liveliness().declare_token(f"swarm/{S}/world/alive/simulator")
        seen.wait("r1's token", lambda: seen.keys[f"swarm/{S}/r1/alive/agent"] >= 1)
        assert seen.count(f"swarm/{S}/r1/alive/agent") == 1 and seen.count(f"swarm/{S}/r2/alive/agent") == 0, seen.keys
        at_router = Inbox()  # the queries below ask the router: first, its table must hold the simulator's token
        watch_sim = st.liveliness().declare_subscriber(f"swarm/{S}/world/alive/simulator", at_router, history=True)
        at_router.wait("the simulator's token", lambda: at_router.count() >= 1)
        replies = {str(r.ok.key_expr) for r in r1.liveliness().get(f"swarm/{S}/world/alive/simulator", timeout=DEADLINE) if r.ok}
        assert replies == {f"swarm/{S}/world/alive/simulator"}
        listed = {str(r.ok.key_expr) for r in st.liveliness().get("swarm/*/*/alive/*", timeout=DEADLINE) if r.ok}
        assert listed == {f"swarm/{S}/r1/alive/agent", f"swarm/{S}/world/alive/simulator"}, listed
        for t in (*tokens, sim_token):
            t.undeclare()
        watch.undeclare()
        watch_sim.undeclare()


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
    ca = x509.load_pem_x509_certificate(C.ca_cert_path(tmp_path).read_bytes())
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
    assert stat.S_IMODE((tmp_path / C.KEYS).stat().st_mode) == 0o700
    assert sorted(p.name for p in (tmp_path / C.KEYS).iterdir()) == ["r0-key.pem", "router-key.pem"]  # no CA key
    assert private_keys_of(ca, tmp_path) == [], "the CA's private key is in the output"
    with pytest.raises(C.CertError, match="already has a CA"):
        C.write_certs(C.CertSettings(out=tmp_path, names=("r1",)))
    C.write_certs(C.CertSettings(out=tmp_path, names=("r1",), force=True))
    assert ca.fingerprint(ca.signature_hash_algorithm) != x509.load_pem_x509_certificate(C.ca_cert_path(tmp_path).read_bytes()).fingerprint(
        ca.signature_hash_algorithm
    )


def private_keys_of(cert, folder: Path) -> list[Path]:  # type: ignore[no-untyped-def]
    """Every file under ``folder`` that holds ``cert``'s private key, whatever its name: a PEM private key whose public
    half is the certificate's."""
    from cryptography.hazmat.primitives import serialization

    want = cert.public_key().public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
    found = []
    for f in folder.rglob("*"):
        if not f.is_file() or b"PRIVATE KEY" not in f.read_bytes():
            continue
        key = serialization.load_pem_private_key(f.read_bytes(), password=None)
        if key.public_key().public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo) == want:
            found.append(f)
    return found


def test_the_ca_key_is_kept_only_where_asked_outside_the_output(tmp_path: Path) -> None:
    from cryptography import x509

    out, keep = tmp_path / "deployment", tmp_path / "vault" / "ca-key.pem"
    with pytest.raises(C.CertError, match="outside the deployment"):
        C.CertSettings(out=out, names=("r0",), ca_key=out / "keys" / "ca-key.pem")
    files = C.write_certs(C.CertSettings(out=out, names=("r0",), ca_key=keep))
    assert keep in files and stat.S_IMODE(keep.stat().st_mode) == 0o600 and stat.S_IMODE(keep.parent.stat().st_mode) == 0o700
    ca = x509.load_pem_x509_certificate(C.ca_cert_path(out).read_bytes())
    assert private_keys_of(ca, tmp_path) == [keep]  # the kept file is the CA's key, and no copy is in the output
    # an earlier version's CA key inside a deployment goes when the deployment is made again
    legacy = C.legacy_ca_key_path(out)
    legacy.write_bytes(keep.read_bytes())
    with pytest.raises(C.CertError, match="already has a CA"):
        C.write_certs(C.CertSettings(out=out, names=("r0",)))
    C.write_certs(C.CertSettings(out=out, names=("r0",), force=True))
    assert not legacy.exists()


def test_the_certs_command(tmp_path: Path) -> None:
    run = lambda *a: subprocess.run([*SWARM, "certs", "--out", str(tmp_path), *a], capture_output=True, text=True, timeout=60)  # noqa: E731
    r = run("--names", "router,simulator,r0", "--hosts", "router=router.lab")
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (tmp_path / "keys").iterdir()) == ["r0-key.pem", "router-key.pem", "simulator-key.pem"]
    assert "the CA's private key discarded" in r.stdout
    r = run("--names", "r1")
    assert r.returncode == 2 and "already has a CA" in r.stderr and "--force" in r.stderr
    assert run("--names", "r/1").returncode == 2
    r = run("--names", "r1", "--force", "--ca-key", str(tmp_path / "keys" / "ca.pem"))
    assert r.returncode == 2 and "outside the deployment" in r.stderr and r.stderr.count("\n") == 1, r.stderr


def test_secrets_are_private_and_the_acl_has_no_cross_robot_wildcard(tmp_path: Path) -> None:
    from cryptography import x509

    w = A.write_secure_configs(tmp_path, "demo", ("r0", "r1"), services=A.WORLD_SERVICES, gateways=("r1",))
    for f in w.files:
        secret = f.name.endswith("-key.pem") or f.name == A.DICTIONARY or f.parent.name == A.CLIENTS
        assert stat.S_IMODE(f.stat().st_mode) == (0o600 if secret else 0o644), f
    for folder in (tmp_path, tmp_path / C.KEYS, tmp_path / A.CLIENTS):  # each holds secrets: its listing is private too
        assert stat.S_IMODE(folder.stat().st_mode) == 0o700, folder
    assert private_keys_of(x509.load_pem_x509_certificate(C.ca_cert_path(tmp_path).read_bytes()), tmp_path) == []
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


def test_the_secure_config_command_keeps_the_ca_key_only_where_asked(tmp_path: Path) -> None:
    from cryptography import x509

    out, vault = tmp_path / "deployment", tmp_path / "vault"
    run = lambda *a: subprocess.run([*SWARM, "secure-config", "--out", str(out), "--robots", "2", *a], capture_output=True, text=True, timeout=60)  # noqa: E731
    r = run("--ca-key", str(out / "ca-key.pem"))
    assert r.returncode == 2 and "outside the deployment" in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert not C.ca_cert_path(out).exists()  # refused before anything was made
    r = run("--template", "--ca-key", str(vault / "ca-key.pem"))
    assert r.returncode == 2 and "--template makes no CA" in r.stderr, r.stderr
    r = run("--ca-key", str(vault / "ca-key.pem"))
    assert r.returncode == 0 and f"the CA's private key: {vault / 'ca-key.pem'}" in r.stdout, r.stderr
    ca = x509.load_pem_x509_certificate(C.ca_cert_path(out).read_bytes())
    assert private_keys_of(ca, out) == [] and private_keys_of(ca, vault) == [vault / "ca-key.pem"]
    assert stat.S_IMODE((vault / "ca-key.pem").stat().st_mode) == 0o600
    r = run("--force")
    assert r.returncode == 0 and "the CA's private key: discarded" in r.stdout, r.stderr
