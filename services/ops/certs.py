"""``swarm certs``: a development certificate authority and one certificate per service and robot.

For Zenoh's TLS transport with mutual authentication (``enable_mtls``): the router checks that a
client's certificate is signed by the CA, and its access control matches the certificate's common
name (CN = the identity's name: ``r0``, ``simulator``, ...) as ``cert_common_names``; a client checks
that the router's certificate is signed by the CA *and* names the host it connected to (Zenoh verifies
the server name: ``verify_name_on_connect``), so a server certificate (the router's, and any name given
a host with ``--hosts``) carries a subjectAltName: DNS the name itself, ``localhost`` and the hosts
given, IP ``127.0.0.1``.

Layout under the output folder (the one :mod:`services.ops.acl` reads)::

    certs/ca.pem            the CA's certificate: every process trusts it (root_ca_certificate)
    certs/<name>.pem        <name>'s certificate, signed by the CA
    keys/<name>-key.pem     <name>'s private key (mode 0600, in a folder of mode 0700)

The CA's private key is never written there: the output folder is what the processes get, and none
of them signs anything. By default it lives only in memory while the certificates are signed, then is
discarded (a new identity means a new deployment: generate again); ``ca_key`` keeps it in a file the
caller names, outside the output folder (mode 0600).

Keys are ECDSA P-256 in PKCS#8 PEM (rustls reads them; fast to make). This is a *development* CA: one
command, no passphrase, no revocation. A real deployment's CA lives elsewhere; the layout is the same.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from schemas.keys import check_name

CERTS = "certs"
KEYS = "keys"
CA_NAME = "ca"
ROUTER = "router"
DEFAULT_DAYS = 365
CA_CN = "bayesian-rendezvous development CA"
SERVER_HOSTS = ("localhost", "127.0.0.1")  # always in a server certificate, beside its own name
_DNS_LABELS = re.compile(r"^(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")


class CertError(ValueError):
    """A request the command refuses, in one line (an existing CA, a bad name or host)."""


@dataclass(frozen=True)
class CertSettings:
    out: Path
    names: tuple[str, ...]
    days: int = DEFAULT_DAYS
    hosts: dict[str, tuple[str, ...]] = field(default_factory=dict)  # name -> extra DNS names / IPs; the name becomes a server
    force: bool = False  # replace an existing CA (and so every certificate it signed)
    ca_key: Path | None = None  # keep the new CA's private key here (outside ``out``); None: discard it once the certificates are signed

    def __post_init__(self) -> None:
        if not self.names:
            raise CertError("give at least one name")
        for n in self.names:
            check_identity(n)
        if len(set(self.names)) != len(self.names):
            raise CertError(f"a name is given twice: {','.join(self.names)}")
        if CA_NAME in self.names:
            raise CertError(f"{CA_NAME!r} is the certificate authority's own file name; pick another name")
        for n, hs in self.hosts.items():
            if n not in self.names:
                raise CertError(f"--hosts names {n!r}, which is not in --names")
            for h in hs:
                check_host(h)
        if self.days < 1:
            raise CertError("--days must be at least 1")
        if self.ca_key is not None:
            check_outside(self.ca_key, self.out)


def check_outside(ca_key: Path, out: Path) -> Path:
    """``ca_key`` unless it lies inside ``out``: the CA's key never travels with the identities it signed."""
    key, folder = ca_key.resolve(), out.resolve()
    if key == folder or folder in key.parents:
        raise CertError(f"--ca-key {ca_key} is inside {out}: keep the CA's private key outside the deployment (the processes get that folder)")
    if key.is_dir():
        raise CertError(f"--ca-key {ca_key} is a folder: give the file to write the CA's private key to")
    return ca_key


def check_identity(name: str) -> str:
    """An identity name: a robot's or a service's (also its Zenoh username and certificate CN)."""
    try:
        return check_name(name, "name")
    except ValueError as exc:
        raise CertError(str(exc)) from None


def check_host(host: str) -> str:
    try:
        ipaddress.ip_address(host)
        return host
    except ValueError:
        pass
    if not _DNS_LABELS.match(host):
        raise CertError(f"{host!r} is neither an IP address nor a DNS name")
    return host


def ca_cert_path(out: Path) -> Path:
    return out / CERTS / f"{CA_NAME}.pem"


def legacy_ca_key_path(out: Path) -> Path:
    """Where earlier versions wrote the CA's private key, inside the deployment: removed when a deployment is made again."""
    return out / KEYS / f"{CA_NAME}-key.pem"


def cert_path(out: Path, name: str) -> Path:
    return out / CERTS / f"{name}.pem"


def key_path(out: Path, name: str) -> Path:
    return out / KEYS / f"{name}-key.pem"


def private_dir(path: Path) -> Path:
    """``path`` as a folder only its owner may list or enter (0700, whatever the umask; an existing one is narrowed)."""
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    path.chmod(0o700)  # mkdir's mode is masked by the umask, and an existing folder keeps its own
    return path


def write_secret(path: Path, data: bytes, narrow_folder: bool = True) -> None:
    """Write ``data`` readable by its owner only (0600, whatever the umask; an existing file is narrowed first)
    into a folder of mode 0700 (created so, or with ``narrow_folder`` narrowed): a deployment's secrets and their
    names are nobody else's. ``narrow_folder=False`` for a file the user placed (the CA's key): a missing folder is
    made 0700, an existing one is the user's and keeps its mode."""
    if narrow_folder or not path.parent.exists():
        private_dir(path.parent)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, data)
    finally:
        os.close(fd)


def write_public(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    path.chmod(0o644)


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())


def _validity(days: int) -> tuple[dt.datetime, dt.datetime]:
    now = dt.datetime.now(dt.timezone.utc)
    return now - dt.timedelta(hours=1), now + dt.timedelta(days=days)  # an hour back: clocks of robots and containers drift


def make_ca(days: int = DEFAULT_DAYS) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = _key()
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, CA_CN)])
    start, end = _validity(days)
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False, data_encipherment=False,
                          key_agreement=False, key_cert_sign=True, crl_sign=True, encipher_only=False, decipher_only=False),
            critical=True,
        )  # fmt: skip
        .add_extension(ski, critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ski), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def make_leaf(
    name: str, ca_key: ec.EllipticCurvePrivateKey, ca_cert: x509.Certificate, days: int = DEFAULT_DAYS, hosts: tuple[str, ...] | None = None
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """``name``'s key and certificate (CN = ``name``), usable as a TLS client and, with ``hosts`` (a server), as a TLS server."""
    key = _key()
    start, end = _validity(days)
    b = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False, data_encipherment=False,
                          key_agreement=False, key_cert_sign=False, crl_sign=False, encipher_only=False, decipher_only=False),
            critical=True,
        )  # fmt: skip
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(
                ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
            ),
            critical=False,
        )
    )
    if hosts is not None:
        b = b.add_extension(x509.SubjectAlternativeName(_san(name, hosts)), critical=False)
    return key, b.sign(ca_key, hashes.SHA256())


def _san(name: str, hosts: tuple[str, ...]) -> list[x509.GeneralName]:
    out: list[x509.GeneralName] = []
    seen: set[str] = set()
    for h in (name, *SERVER_HOSTS, *hosts):
        if h in seen:
            continue
        seen.add(h)
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            if _DNS_LABELS.match(h):  # a name with '_' is a fine identity but no DNS name: left out of the SAN
                out.append(x509.DNSName(h))
    return out


def has_ca(out: Path) -> bool:
    return ca_cert_path(out).exists() or legacy_ca_key_path(out).exists()


def write_certs(s: CertSettings, ca: tuple[ec.EllipticCurvePrivateKey, x509.Certificate] | None = None) -> list[Path]:
    """A new CA (refused over an existing one unless ``force``; or ``ca`` given: sign with it) and every name's key and
    certificate; the files written. The new CA's private key goes to ``s.ca_key`` if given, else nowhere."""
    written: list[Path] = []
    cert_file = ca_cert_path(s.out)
    if ca is None:
        if has_ca(s.out) and not s.force:
            raise CertError(
                f"{s.out} already has a CA ({cert_file.relative_to(s.out)}): --force replaces it, and every certificate it signed must then be issued again"
            )
        ca = make_ca(s.days)
        if s.ca_key is not None:  # first: a key that cannot be kept leaves no half-made deployment behind
            try:
                write_secret(s.ca_key, _key_pem(ca[0]), narrow_folder=False)
            except OSError as exc:
                raise CertError(f"--ca-key {s.ca_key}: cannot write it: {exc.strerror or exc}") from None
        write_public(cert_file, ca[1].public_bytes(serialization.Encoding.PEM))
        written.append(cert_file)
        if s.ca_key is not None:
            written.append(s.ca_key)
        legacy_ca_key_path(s.out).unlink(missing_ok=True)  # an earlier version's CA key: the CA it belonged to is replaced
    ca_key, ca_cert = ca
    for name in s.names:
        server = name == ROUTER or name in s.hosts
        key, cert = make_leaf(name, ca_key, ca_cert, s.days, tuple(s.hosts.get(name, ())) if server else None)
        write_secret(key_path(s.out, name), _key_pem(key))
        write_public(cert_path(s.out, name), cert.public_bytes(serialization.Encoding.PEM))
        written += [cert_path(s.out, name), key_path(s.out, name)]
    return written


def parse_hosts(text: str) -> dict[str, tuple[str, ...]]:
    """``router=router.lab,10.0.0.2`` -> ``{"router": ("router.lab", "10.0.0.2")}``; several ``NAME=`` groups allowed:
    ``router=a,b,gw=c`` (an item without ``=`` belongs to the name before it)."""
    out: dict[str, list[str]] = {}
    current: str | None = None
    for item in (i.strip() for i in text.split(",")):
        if not item:
            continue
        name, sep, host = item.partition("=")
        if sep:
            current = check_identity(name)
            out.setdefault(current, [])
            item = host
        if current is None:
            raise CertError(f"expected NAME=HOST[,HOST...], got {text!r}")
        if item:
            out[current].append(check_host(item))
    return {k: tuple(v) for k, v in out.items()}
