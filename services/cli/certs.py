"""``swarm certs``: a development CA and one TLS certificate per service and robot (CN = the name)."""

from __future__ import annotations

import argparse

from .common import positive_int

NAME = "certs"
HELP = "make a development CA and one TLS certificate per service and robot (common name = the name)"
DESCRIPTION = (
    "Write DIR/certs/ca.pem (a new development CA's certificate), and for every --names entry "
    "DIR/certs/NAME.pem (CN = NAME, signed by the CA) and DIR/keys/NAME-key.pem. Keys are ECDSA P-256, written "
    "with mode 0600 in a folder of mode 0700. The CA's private key is not written into DIR: it is discarded once "
    "the certificates are signed, or kept with --ca-key FILE outside DIR. The 'router' certificate, and any name given hosts with --hosts, is a server certificate: "
    "subjectAltName DNS NAME, localhost and the hosts given, IP 127.0.0.1 (Zenoh's TLS checks the server name "
    "the clients connect to). An existing CA is never overwritten without --force. For a whole secure swarm "
    "(certificates, passwords, access control, configs) use swarm secure-config, which calls this."
)


def _names(text: str) -> tuple[str, ...]:
    from services.ops.certs import CertError, check_identity

    try:
        return tuple(check_identity(n.strip()) for n in text.split(",") if n.strip())
    except CertError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _hosts(text: str) -> dict[str, tuple[str, ...]]:
    from services.ops.certs import CertError, parse_hosts

    try:
        return parse_hosts(text)
    except CertError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    from services.ops.certs import DEFAULT_DAYS

    p.add_argument("--out", required=True, metavar="DIR", help="folder for certs/ and keys/")
    p.add_argument("--names", type=_names, required=True, metavar="A,B,...", help="identities, e.g. router,simulator,recorder,r0,r1")
    p.add_argument("--days", type=positive_int, default=DEFAULT_DAYS, help=f"validity of every certificate [days] (default {DEFAULT_DAYS})")
    p.add_argument("--hosts", type=_hosts, default={}, metavar="NAME=HOST[,HOST...]",
                   help="more subjectAltNames for a server certificate, e.g. router=router.lab,10.0.0.2")  # fmt: skip
    p.add_argument("--force", action="store_true", help="replace an existing CA in DIR (every certificate it signed must be issued again)")
    p.add_argument("--ca-key", metavar="FILE", help="keep the CA's private key in FILE (mode 0600; outside DIR); default: discard it after signing")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from services.config.paths import writable_dir
    from services.ops.certs import CertError, CertSettings, write_certs

    from .common import CLIError

    out = writable_dir(Path(args.out))
    try:
        ca_key = Path(args.ca_key) if args.ca_key else None
        files = write_certs(CertSettings(out=out, names=args.names, days=args.days, hosts=args.hosts, force=args.force, ca_key=ca_key))
    except CertError as exc:
        raise CLIError(str(exc)) from None
    kept = f"the CA's private key in {ca_key}" if ca_key else "the CA's private key discarded"
    print(f"CA and {len(args.names)} certificates ({', '.join(args.names)}) in {out}; keys (mode 0600) in {out / 'keys'}; {kept}")
    for f in files:
        print(f"  {f}")
    return 0
