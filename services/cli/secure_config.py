"""``swarm secure-config``: TLS (mutual), user/password authentication and access control for one swarm."""

from __future__ import annotations

import argparse

from .common import add_swarm_argument, positive_int

NAME = "secure-config"
HELP = "certificates, passwords, the router's access control and one client config per identity, from the robot list"
DESCRIPTION = (
    "Write a secure deployment of one swarm into DIR: a new development CA and a certificate per identity (swarm certs), "
    "a random password per identity (DIR/usrpwd.txt, the router's dictionary), DIR/router.json5 (listens on TLS only, "
    "mutual TLS, user/password, Zenoh access control with default deny, generated from --robots: each agent rK may "
    "publish only its own cmd_vel and belief and its liveliness token, and subscribe only to its own obs, odom and the "
    "clock; the simulator, gateways, sense, tracker, recorder, viewer and status get the keys their code uses) and "
    "DIR/clients/NAME.json5 per identity (robot names for the agents, the service names, gateway-ROBOT). Run the router "
    "with zenohd -c DIR/router.json5 or swarm router --zenoh-config DIR/router.json5, and each process with its own "
    "file: swarm agent --robot r0 --zenoh-config DIR/clients/r0.json5 (the file's client mode stands unless --mode "
    "is given). Keys, passwords and client configs are written with mode 0600, their folders (keys/, clients/ and DIR, "
    "which holds usrpwd.txt) with mode 0700. The CA's private key is not written into DIR: it is discarded once every "
    "certificate is signed, or kept with --ca-key FILE outside DIR. "
    "--template writes only what can be shipped (router.json5 and the client configs with a placeholder password)."
)


def _robots(text: str) -> tuple[str, ...]:
    from schemas.keys import check_name

    text = text.strip()
    if text.isdigit():
        return tuple(f"r{i}" for i in range(int(text)))
    try:
        return tuple(check_name(r.strip(), "robot") for r in text.split(",") if r.strip())
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _services(text: str) -> tuple[str, ...]:
    from services.ops.acl import WORLD_SERVICES

    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in names if s not in WORLD_SERVICES]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown service(s) {','.join(bad)}; choose from {','.join(WORLD_SERVICES)}")
    return names


def _endpoint(text: str) -> str:
    from services.ops.acl import endpoint_host
    from services.ops.certs import CertError

    try:
        endpoint_host(text)
    except CertError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _list(text: str) -> tuple[str, ...]:
    return tuple(t.strip() for t in text.split(",") if t.strip())


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.ops.acl import DEFAULT_CONNECT, DEFAULT_SERVICES, WORLD_SERVICES
    from services.ops.certs import DEFAULT_DAYS

    p.add_argument("--out", required=True, metavar="DIR", help="folder for router.json5, clients/, certs/, keys/, usrpwd.txt")
    p.add_argument("--robots", type=_robots, required=True, metavar="R0,R1,...|N", help="the robots (N: r0..rN-1); one agent identity each")
    add_swarm_argument(p)
    p.add_argument("--services", type=_services, default=DEFAULT_SERVICES, metavar="A,B,...",
                   help=f"the world services that run, from {','.join(WORLD_SERVICES)} (default {','.join(DEFAULT_SERVICES)})")  # fmt: skip
    p.add_argument("--gateways", type=_robots, default=(), metavar="R,...", help="robots with a Khepera gateway (identity gateway-R)")
    p.add_argument("--connect", type=_endpoint, default=DEFAULT_CONNECT, metavar="ENDPOINT",
                   help=f"where the clients reach the router (default {DEFAULT_CONNECT}); its host goes into the router's certificate")  # fmt: skip
    p.add_argument("--listen", type=_endpoint, action="append", default=[], metavar="ENDPOINT",
                   help="the router's TLS endpoint (default tls/0.0.0.0:<the --connect port>; repeatable)")  # fmt: skip
    p.add_argument("--hosts", type=_list, default=(), metavar="HOST,...", help="more names or IPs for the router's certificate")
    p.add_argument("--root", metavar="PATH", help="DIR as the services see it, for the paths in the configs (default: DIR's absolute path), e.g. /config/secure in a container")
    p.add_argument("--days", type=positive_int, default=DEFAULT_DAYS, help=f"certificate validity [days] (default {DEFAULT_DAYS})")
    p.add_argument("--force", action="store_true", help="DIR already has a CA: replace everything (new CA, certificates, passwords)")
    p.add_argument("--template", action="store_true", help="only the shippable files: router.json5 and client configs with a placeholder password")
    p.add_argument("--ca-key", metavar="FILE", help="keep the CA's private key in FILE (mode 0600; outside DIR); default: discard it after signing")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from services.config.paths import writable_dir
    from services.ops.acl import write_secure_configs
    from services.ops.certs import CertError

    from .common import CLIError

    if args.template and args.ca_key:
        raise CLIError("--template makes no CA: --ca-key has nothing to keep")
    out = writable_dir(Path(args.out))
    try:
        w = write_secure_configs(
            out, args.swarm, args.robots, args.connect, services=args.services, gateways=args.gateways, listen=args.listen or None,
            root=args.root, hosts=args.hosts, days=args.days, force=args.force, secrets_too=not args.template,
            ca_key=Path(args.ca_key) if args.ca_key else None,
        )  # fmt: skip
    except CertError as exc:
        raise CLIError(str(exc)) from None
    what = "template (no keys, no passwords)" if args.template else "secure deployment"
    print(f"{what} of swarm {args.swarm} in {out}: router.json5, clients/ for {', '.join(w.identities)}")
    if not args.template:
        print(f"the CA's private key: {args.ca_key if args.ca_key else 'discarded (a new identity: generate the deployment again)'}")
    print(f"router: zenohd -c {out / 'router.json5'}   (or swarm router --zenoh-config {out / 'router.json5'})")
    print(f"e.g.    swarm agent --robot {args.robots[0]} --swarm {args.swarm} --zenoh-config {out / 'clients' / (args.robots[0] + '.json5')}")
    return 0
