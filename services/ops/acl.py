"""``swarm secure-config``: TLS with mutual authentication, user/password authentication and Zenoh access
control for one swarm, generated from its robot list.

Every process is an *identity*: its certificate's common name, its Zenoh username and its ACL subject
are one name (``r0`` for robot r0's agent, ``simulator``, ``recorder``, ``gateway-r0``, ...). A subject
matches only a session that has *both* that certificate and that user's password (Zenoh 1.10 takes the
cartesian product of a subject's ``cert_common_names`` and ``usernames``: a logical AND).

The router denies by default; each identity is allowed exactly what its code declares (one rule per
kind of message, the keys spelled out per robot: nothing with a wildcard lets r1 reach r2). Zenoh's
``ingress`` is a message from the client into the router, ``egress`` one the router sends to it, so a
subscriber needs two rules: its subscription in, the data out to it; and a publisher must be told of the
subscriptions its samples match (``declare_subscriber`` egress, see :func:`with_matching`), or it sends nothing.

    agent rK       put swarm/S/rK/{cmd_vel,belief}; subscribes swarm/S/rK/{obs,odom}, swarm/S/clock;
                   token swarm/S/rK/alive/agent; watches (liveliness subscriber and query) its own token
                   (one agent per robot) and swarm/S/world/alive/simulator
    simulator      put swarm/S/rX/{pose,obs,odom} for every robot and swarm/S/clock; subscribes every
                   robot's cmd_vel; token swarm/S/world/alive/simulator; watches swarm/S/*/alive/agent
                   (one exact egress key per robot) and its own token
    sense          subscribes swarm/S/*/pose (every robot's, exact on the way out); puts every robot's obs
    tracker        puts every robot's pose
    gateway-rK     subscribes swarm/S/rK/cmd_vel; puts swarm/S/rK/{odom,obs}; token swarm/S/rK/alive/gateway
    recorder       subscribes swarm/S/** (read-only)
    viewer         subscribes swarm/S/**, watches swarm/S/*/alive/* (read-only)
    status         subscribes swarm/*/**, watches swarm/*/*/alive/* (read-only: swarm status, health checks)
    world services declare swarm/S/world/alive/<service>.

Files (under the output folder; ``root`` is where the services see that folder, e.g. ``/config/secure`` in
a container, since Zenoh resolves the paths in a config from the process's working directory)::

    router.json5            the router's config: TLS listener, mTLS, the usrpwd dictionary, access_control
    clients/<name>.json5    each identity's client config (its password inside: mode 0600, folder 0700)
    usrpwd.txt              the router's user:password dictionary (0600; so the folder itself is made 0700)
    certs/, keys/           see services.ops.certs (no CA key: discarded after signing, or ``ca_key``, outside)

What the router checks, and what it does not (Zenoh 1.10, read in its source): TLS accepts a client
certificate signed by the CA (``enable_mtls``); usrpwd accepts a user:password pair of the dictionary
(``zenoh-transport``, ``ext/auth/usrpwd.rs``); neither looks at the other, so r1's certificate with r0's
password *authenticates*. The tie is made by the ACL: a subject is matched on the cartesian product of its
properties (``zenoh/src/net/routing/interceptor/authorization.rs``: ``Subject::matches`` ANDs interface,
cert CN, username, link protocol and zid), and each generated subject has one CN and one username, the
same name. A mixed pair matches no subject, so the router applies the default permission, deny, to all
its messages (``access_control.rs``: "did not match any configured ACL subject"): it opens a session that
can publish, subscribe, declare and query nothing. ``tests/test_security.py`` proves that on both routers.

Run a service with its identity: ``swarm agent --robot r0 --zenoh-config clients/r0.json5`` (the file's
client mode stands unless ``--mode`` is given).
"""

from __future__ import annotations

import json
import secrets
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import zenoh

from schemas.keys import Keys, check_name
from services.ops import certs as C

DEFAULT_PORT = 7447
DEFAULT_CONNECT = f"tls/router:{DEFAULT_PORT}"
WORLD_SERVICES = ("simulator", "sense", "tracker", "recorder", "viewer", "status")
DEFAULT_SERVICES = ("simulator", "recorder", "status")
ROUTER_FILE = "router.json5"
CLIENTS = "clients"
DICTIONARY = "usrpwd.txt"
PASSWORD_PLACEHOLDER = "GENERATED-PER-DEPLOYMENT: run swarm secure-config"
RESERVED = ("router", "world", C.CA_NAME)  # not a robot name: the router's identity, the world services' key segment, the CA


# Zenoh 1.10 ACL message kinds (zenoh-config AclMessage); flows are the router's point of view
PUT = "put"
SUBSCRIBE = "declare_subscriber"
TOKEN = "liveliness_token"
LIVELINESS_SUBSCRIBER = "declare_liveliness_subscriber"
LIVELINESS_QUERY = "liveliness_query"


@dataclass(frozen=True)
class Identity:
    """One process's rights, as key expressions per kind of message."""

    name: str  # certificate CN = username = subject
    what: str  # for the comments: "agent of robot r0", ...
    publish: tuple[str, ...] = ()  # put, ingress
    subscribe: tuple[str, ...] = ()  # declare_subscriber, ingress (the expressions the code declares)
    receive: tuple[str, ...] = ()  # put, egress (the data routed to those subscribers)
    tokens: tuple[str, ...] = ()  # liveliness_token, ingress
    watch: tuple[str, ...] = ()  # declare_liveliness_subscriber and liveliness_query, ingress
    see: tuple[str, ...] = ()  # liveliness_token, egress (the tokens routed to those watchers)
    matching: tuple[str, ...] = ()  # declare_subscriber, egress: the subscriptions its publishers must hear of (see with_matching)

    def rules(self) -> list[dict]:
        out = []
        for suffix, messages, flow, keys in (
            ("publish", [PUT], "ingress", self.publish),
            ("subscribe", [SUBSCRIBE], "ingress", self.subscribe),
            ("receive", [PUT], "egress", self.receive),
            ("matching", [SUBSCRIBE], "egress", self.matching),
            ("token", [TOKEN], "ingress", self.tokens),
            ("watch", [LIVELINESS_SUBSCRIBER, LIVELINESS_QUERY], "ingress", self.watch),
            ("see", [TOKEN], "egress", self.see),
        ):
            if keys:
                out.append({"id": f"{self.name}/{suffix}", "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": list(_unique(keys))})
        return out


def _unique(items: Iterable[str]) -> list[str]:
    seen: dict[str, None] = {}
    for i in items:
        seen.setdefault(i, None)
    return list(seen)


@dataclass(frozen=True)
class SwarmSecurity:
    """What the ACL is generated from: the swarm, its robots, the services that run, the robots with a gateway."""

    swarm: str
    robots: tuple[str, ...]
    services: tuple[str, ...] = DEFAULT_SERVICES
    gateways: tuple[str, ...] = ()  # robots with a Khepera gateway (identity gateway-<robot>)

    def __post_init__(self) -> None:
        check_name(self.swarm, "swarm")
        if not self.robots:
            raise C.CertError("give at least one robot")
        for r in self.robots:
            check_name(r, "robot")
            if r in RESERVED or r in WORLD_SERVICES or r.startswith("gateway-"):
                raise C.CertError(f"robot name {r!r} is taken by a service identity; rename the robot")
        if len(set(self.robots)) != len(self.robots):
            raise C.CertError("a robot is named twice")
        unknown = [s for s in self.services if s not in WORLD_SERVICES]
        if unknown:
            raise C.CertError(f"unknown service(s) {','.join(unknown)}; choose from {','.join(WORLD_SERVICES)} (gateways: --gateways)")
        stray = [g for g in self.gateways if g not in self.robots]
        if stray:
            raise C.CertError(f"gateway robot(s) {','.join(stray)} not in the robots")

    def identities(self) -> list[Identity]:
        k = Keys(self.swarm)
        rs = self.robots
        out = [
            Identity(
                name=r,
                what=f"the agent of robot {r}",
                publish=(k.cmd_vel(r), k.belief(r)),
                subscribe=(k.obs(r), k.odom(r), k.clock()),
                receive=(k.obs(r), k.odom(r), k.clock()),
                tokens=(k.alive(r, "agent"),),
                watch=(k.alive(r, "agent"), k.world("simulator")),
                see=(k.alive(r, "agent"), k.world("simulator")),
            )
            for r in rs
        ]
        for r in self.gateways:
            out.append(
                Identity(
                    name=f"gateway-{r}",
                    what=f"the Khepera III gateway of robot {r}",
                    publish=(k.odom(r), k.obs(r)),  # obs: with --rab
                    subscribe=(k.cmd_vel(r),),
                    receive=(k.cmd_vel(r),),
                    tokens=(k.alive(r, "gateway"),),
                )
            )
        world = {
            "simulator": Identity(
                name="simulator",
                what="the simulator",
                publish=tuple(key for r in rs for key in (k.pose(r), k.obs(r), k.odom(r))) + (k.clock(),),
                subscribe=tuple(k.cmd_vel(r) for r in rs),
                receive=tuple(k.cmd_vel(r) for r in rs),
                tokens=(k.world("simulator"),),
                watch=(k.every_alive("agent"), k.world("simulator")),
                see=tuple(k.alive(r, "agent") for r in rs) + (k.world("simulator"),),
            ),
            "sense": Identity(
                name="sense",
                what="virtual range-and-bearing sensing",
                publish=tuple(k.obs(r) for r in rs),
                subscribe=(k.every("pose"),),
                receive=tuple(k.pose(r) for r in rs),
                tokens=(k.world("sense"),),
            ),
            "tracker": Identity(
                name="tracker",
                what="the SwisTrack tracker",
                publish=tuple(k.pose(r) for r in rs),
                tokens=(k.world("tracker"),),
            ),
            "recorder": Identity(
                name="recorder",
                what="the MCAP recorder (read-only)",
                subscribe=(k.all(),),
                receive=(k.all(),),
                tokens=(k.world("recorder"),),
            ),
            "viewer": Identity(
                name="viewer",
                what="a viewer (read-only)",
                subscribe=(k.all(),),
                receive=(k.all(),),
                tokens=(k.world("viewer"),),
                watch=(k.every_alive(),),
                see=(k.every_alive(),),
            ),
            "status": Identity(
                name="status",
                what="swarm status and the health checks (read-only, every swarm on the router)",
                subscribe=("swarm/*/**",),
                receive=("swarm/*/**",),
                watch=("swarm/*/*/alive/*",),
                see=("swarm/*/*/alive/*",),
            ),
        }
        return with_matching(out + [world[s] for s in WORLD_SERVICES if s in self.services])


def with_matching(ids: list[Identity]) -> list[Identity]:
    """Each identity's ``matching``: the subscriptions the router may tell it about.

    A Zenoh 1.10 client sends a sample only when the router has declared a matching subscription to it
    (write-side filtering), so a denied ``declare_subscriber`` *egress* silently stops the data at the
    publisher. Found by the tests: with only the put and subscribe rules nothing arrived at all (zenohd
    and the Python router alike), and with the publisher's exact keys only, a robot's ``belief`` never
    reached the recorder, whose subscription is ``swarm/S/**``. So: its own published keys, and every wildcard subscription another
    identity declares that intersects one of them (``swarm/S/**`` of the recorder, ``swarm/*/**`` of
    ``swarm status``, ``swarm/S/*/pose`` of sense). A rule including ``swarm/S/**`` lets the publisher hear
    of every subscription in the swarm (declarations only: which keys have subscribers, never their data).
    """
    subs = [(i.name, zenoh.KeyExpr(e)) for i in ids for e in i.subscribe if "*" in e]
    out = []
    for i in ids:
        pubs = [zenoh.KeyExpr(p) for p in i.publish]
        wild = [str(e) for who, e in subs if who != i.name and any(e.intersects(p) for p in pubs)]
        out.append(replace(i, matching=tuple(_minimal((*i.publish, *wild)))))
    return out


def _minimal(exprs: Iterable[str]) -> list[str]:
    """``exprs`` without those another one includes (``swarm/S/r0/obs`` goes when ``swarm/S/**`` is there)."""
    es = _unique(exprs)
    kes = [zenoh.KeyExpr(e) for e in es]
    return [e for i, e in enumerate(es) if not any(j != i and kes[j].includes(kes[i]) for j in range(len(es)))]


def access_control(sec: SwarmSecurity) -> dict:
    """The router's ``access_control`` section: default deny, one subject and one policy per identity."""
    ids = sec.identities()
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []
    for i in ids:
        r = i.rules()
        rules += r
        subjects.append({"id": i.name, "cert_common_names": [i.name], "usernames": [i.name]})
        policies.append({"id": i.name, "rules": [x["id"] for x in r], "subjects": [i.name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


@dataclass(frozen=True)
class Layout:
    """Where the files are (``out``) and where the services see them (``root``)."""

    out: Path
    root: str  # the folder as the services see it, no trailing slash

    def at(self, *parts: str) -> str:
        return "/".join((self.root, *parts))

    def ca(self) -> str:
        return self.at(C.CERTS, f"{C.CA_NAME}.pem")

    def cert(self, name: str) -> str:
        return self.at(C.CERTS, f"{name}.pem")

    def key(self, name: str) -> str:
        return self.at(C.KEYS, f"{name}-key.pem")


def router_config(sec: SwarmSecurity, lay: Layout, listen: Sequence[str]) -> dict:
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        # explicit endpoints only, and no gossip: nobody learns another process's address and connects around the router
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "protocols": ["tls"],  # nothing but TLS is accepted
                "tls": {
                    "root_ca_certificate": lay.ca(),
                    "listen_certificate": lay.cert(C.ROUTER),
                    "listen_private_key": lay.key(C.ROUTER),
                    "enable_mtls": True,  # a client without a certificate signed by the CA is refused
                    "close_link_on_expiration": True,
                },
            },
            "auth": {"usrpwd": {"dictionary_file": lay.at(DICTIONARY)}},
        },
        "access_control": access_control(sec),
    }


def client_config(name: str, lay: Layout, connect: Sequence[str], password: str) -> dict:
    return {
        "mode": "client",
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": lay.ca(),
                    "connect_certificate": lay.cert(name),
                    "connect_private_key": lay.key(name),
                    "enable_mtls": True,
                    "verify_name_on_connect": True,  # the router's certificate must name the host in the endpoint
                },
            },
            "auth": {"usrpwd": {"user": name, "password": password}},
        },
    }


def _json5(header: Sequence[str], doc: dict) -> str:
    """``doc`` as JSON (valid JSON5) under ``//`` comment lines: short objects and lists of names on one line."""
    return "".join(f"// {line}\n" for line in header) + _dump(doc, 0) + "\n"


def _dump(v: object, level: int, width: int = 120) -> str:
    flat = json.dumps(v, separators=(", ", ": "))
    if not isinstance(v, (dict, list)) or len(flat) + 2 * level <= width and not (isinstance(v, dict) and any(isinstance(x, dict) for x in v.values())):
        return flat
    pad, inner = "  " * level, "  " * (level + 1)
    if isinstance(v, dict):
        items = [f"{inner}{json.dumps(k)}: {_dump(x, level + 1, width)}" for k, x in v.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    items = [f"{inner}{_dump(x, level + 1, width)}" for x in v]
    return "[\n" + ",\n".join(items) + f"\n{pad}]"


def endpoint_host(endpoint: str) -> str:
    """``tls/router:7447`` -> ``router``; ``tls/[::1]:7447`` -> ``::1``."""
    proto, sep, rest = endpoint.partition("/")
    if not sep or proto != "tls":
        raise C.CertError(f"expected a tls/HOST:PORT endpoint, got {endpoint!r}")
    address = rest.split("#", 1)[0]
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise C.CertError(f"expected a tls/HOST:PORT endpoint, got {endpoint!r}")
    return host.strip("[]")


def endpoint_port(endpoint: str) -> int:
    endpoint_host(endpoint)
    return int(endpoint.split("#", 1)[0].rpartition(":")[2])


@dataclass
class Written:
    files: list[Path] = field(default_factory=list)
    identities: list[str] = field(default_factory=list)


def write_secure_configs(
    out_dir: Path,
    swarm: str,
    robots: Sequence[str],
    router_endpoint: str = DEFAULT_CONNECT,
    *,
    services: Sequence[str] = DEFAULT_SERVICES,
    gateways: Sequence[str] = (),
    listen: Sequence[str] | None = None,
    root: str | None = None,
    hosts: Sequence[str] = (),
    days: int = C.DEFAULT_DAYS,
    force: bool = False,
    secrets_too: bool = True,
    ca_key: Path | None = None,
) -> Written:
    """Everything a secure swarm needs, in ``out_dir``: certificates (a new CA), passwords, the router's config and
    one client config per identity. ``router_endpoint``: where the clients connect (its host goes into the
    router's certificate, with ``hosts``); ``listen``: the router's endpoints (default ``tls/0.0.0.0:<port>``);
    ``root``: ``out_dir`` as the services see it (default its absolute path). ``secrets_too=False`` writes only
    what can be shipped: the router's config and the client configs with a placeholder password (no
    certificates, keys or dictionary). The CA signs every certificate, then its private key is discarded, or
    written to ``ca_key`` (outside ``out_dir``, refused inside): a deployment holds no key that signs."""
    sec = SwarmSecurity(swarm, tuple(robots), tuple(services), tuple(gateways))
    ids = [i.name for i in sec.identities()]
    out = Path(out_dir)
    lay = Layout(out, (root or str(out.resolve())).rstrip("/") or "/")
    connect = [router_endpoint]
    host = endpoint_host(router_endpoint)
    listen = list(listen) if listen else [f"tls/0.0.0.0:{endpoint_port(router_endpoint)}"]
    for ep in listen:
        endpoint_host(ep)
    w = Written(identities=ids)
    out.mkdir(parents=True, exist_ok=True)
    if secrets_too:
        if C.has_ca(out) and not force:
            raise C.CertError(f"{out} already has a CA: --force makes a new deployment (new CA, certificates and passwords)")
        router_hosts = tuple(h for h in _unique((host, *hosts)) if h != C.ROUTER)
        cs = C.CertSettings(out=out, names=(C.ROUTER, *ids), days=days, hosts={C.ROUTER: router_hosts}, force=force, ca_key=ca_key)
        w.files += C.write_certs(cs)
        passwords = {name: secrets.token_urlsafe(24) for name in ids}
        dictionary = out / DICTIONARY
        C.write_secret(dictionary, "".join(f"{n}:{p}\n" for n, p in passwords.items()).encode())
        w.files.append(dictionary)
    else:
        if C.has_ca(out) and not force:
            raise C.CertError(f"{out} holds a deployment (a CA): a template would overwrite its client configs with placeholder passwords")
        passwords = dict.fromkeys(ids, PASSWORD_PLACEHOLDER)
    router = out / ROUTER_FILE
    header = [
        f"The router of swarm {swarm!r} (robots {', '.join(sec.robots)}): TLS with mutual authentication, user/password",
        "authentication and access control, default deny. Generated by swarm secure-config from the robot list: do not edit,",
        "generate again. zenohd -c router.json5, or swarm router --zenoh-config router.json5.",
    ]
    C.write_public(router, _json5(header, router_config(sec, lay, listen)).encode())
    w.files.append(router)
    byname = {i.name: i for i in sec.identities()}
    for name in ids:
        path = out / CLIENTS / f"{name}.json5"
        head = [
            f"{byname[name].what} ({name}) as a client of the swarm's router; its certificate, key and password.",
            f"e.g. swarm <command> --zenoh-config {lay.at(CLIENTS, name + '.json5')}",
        ]
        if not secrets_too:
            head.append("TEMPLATE: the password is a placeholder; swarm secure-config writes this file with the real one (mode 0600).")
        text = _json5(head, client_config(name, lay, connect, passwords[name])).encode()
        if secrets_too:
            C.write_secret(path, text)
        else:
            C.write_public(path, text)
        w.files.append(path)
    return w
