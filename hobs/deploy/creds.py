"""A swarm's credentials: a certificate authority and one certificate per subject.

``init`` makes, in ``RUN/creds/``, a CA of its own for the swarm (``ca/``) and one identity
directory per subject of ``hobs.protocol.access`` (``plant.0/``, ``agent.3/``, ...,
``operator/``, ``observer/``), each holding ``cert.pem`` (common name
``hobs.<swarm>.<subject>``, signed by the CA), ``key.pem``, the CA's ``ca.pem`` and
``swarm.json`` (the swarm's name and number of agents, which the access policy is made
from): an identity directory is all a process needs, and can be copied alone to another
host. The CA's own key stays in ``ca/`` and is needed only to make identities. Keys
are elliptic-curve (P-256), private keys and directories readable by their owner only.
Certificates name ``127.0.0.1`` and ``localhost`` (and any other ``hosts``) so that a peer
connecting over TLS can check the name of the one it reaches.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import shutil
import stat
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from hobs.errors import HobsError
from hobs.node.session import Identity, Security
from hobs.protocol import access

DIRECTORY = "creds"
CA = "ca"
VALID_DAYS = 365
HOSTS = ("127.0.0.1", "localhost")


def directory(run: Path) -> Path:
    return run / DIRECTORY


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write_private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _private_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def _san(hosts: Sequence[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


def _make_ca(
    swarm: str, now: datetime.datetime
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = _key()
    name = _name(f"{access.common_name(swarm, 'ca')}")
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(hours=1))
        .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def _issue(
    ca_key: ec.EllipticCurvePrivateKey,
    ca_cert: x509.Certificate,
    cn: str,
    hosts: Sequence[str],
    now: datetime.datetime,
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = _key()
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(hours=1))
        .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
        .add_extension(_san(hosts), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


def init(
    run: Path,
    swarm: str,
    m: int,
    hosts: Sequence[str] = HOSTS,
    *,
    force: bool = False,
    routers: int = 0,
) -> Path:
    """Make the CA and every subject's identity in ``run/creds`` (a new CA each time).
    Refuses credentials already there unless ``force``. Returns the directory."""
    root = directory(run)
    if root.exists():
        if not force:
            raise HobsError(f"{root}: credentials are already there (--force makes new ones)")
        shutil.rmtree(root)
    root.mkdir(parents=True, mode=0o700)
    os.chmod(root, 0o700)
    now = datetime.datetime.now(datetime.UTC)
    ca_key, ca_cert = _make_ca(swarm, now)
    ca_pem = _pem(ca_cert)
    (root / CA).mkdir(mode=0o700)
    (root / CA / "cert.pem").write_bytes(ca_pem)
    about = json.dumps({"swarm": swarm, "agents": m, "routers": routers}) + "\n"
    (root / CA / "swarm.json").write_text(about)
    _write_private(root / CA / "key.pem", _private_pem(ca_key))
    for subject in access.subjects(m, routers):
        key, cert = _issue(ca_key, ca_cert, access.common_name(swarm, subject), hosts, now)
        place = root / subject
        place.mkdir(mode=0o700)
        (place / "cert.pem").write_bytes(_pem(cert))
        (place / "ca.pem").write_bytes(ca_pem)
        (place / "swarm.json").write_text(about)
        _write_private(place / "key.pem", _private_pem(key))
    return root


def usable(run: Path, swarm: str, m: int, hosts: Sequence[str] = HOSTS, routers: int = 0) -> bool:
    """Whether ``run/creds`` holds an identity of ``swarm`` for every subject of a swarm of
    ``m`` agents, naming every one of ``hosts`` (then ``swarm up`` uses them rather than
    making new ones)."""
    root = directory(run)
    try:
        cert = x509.load_pem_x509_certificate((root / "plant.0" / "cert.pem").read_bytes())
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        named = {str(a) for a in san.get_values_for_type(x509.IPAddress)}
        named |= set(san.get_values_for_type(x509.DNSName))
        if not set(hosts) <= named or about(run) != (swarm, m, routers):
            return False
        for subject in access.subjects(m, routers):
            if common_name_of(root / subject / "cert.pem") != access.common_name(swarm, subject):
                return False
            if (
                not (root / subject / "key.pem").is_file()
                or not (root / subject / "ca.pem").is_file()
            ):
                return False
    except (OSError, ValueError, HobsError, x509.ExtensionNotFound):
        return False
    return True


def about(run: Path) -> tuple[str, int, int]:
    """``(swarm, agents, routers)`` the credentials in ``run/creds`` were made for. Raises
    ``HobsError`` when there are none."""
    path = directory(run) / CA / "swarm.json"
    try:
        meta = json.loads(path.read_text())
        return str(meta["swarm"]), int(meta["agents"]), int(meta.get("routers", 0))
    except FileNotFoundError:
        raise HobsError(f"{run}: no credentials (make them with 'hobs creds init {run}')") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise HobsError(f"{path}: unreadable ({exc})") from None


def common_name_of(cert: Path) -> str:
    """The common name of the certificate in ``cert`` (raises ``OSError``, ``ValueError``)."""
    loaded = x509.load_pem_x509_certificate(cert.read_bytes())
    names = loaded.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if not names:
        raise ValueError(f"{cert}: no common name")
    value = names[0].value
    return value if isinstance(value, str) else value.decode()


@dataclass(frozen=True)
class Credential:
    """An identity directory, read: who it is, of which swarm, and its files."""

    subject: str
    swarm: str
    agents: int
    identity: Identity
    place: Path
    routers: int = 0

    def security(self) -> Security:
        """The identity with the access policy of its swarm."""
        policy = access.policy(self.swarm, self.agents, routers=self.routers)
        return Security(self.identity, policy)


def find(given: str | None, run: Path | None, subject: str, swarm: str, missing: str) -> Credential:
    """The identity directory ``given`` (``--identity``), else ``subject``'s in ``run``'s
    credentials; ``missing`` is the error when there is neither. Errors name which one."""
    if given:
        place, flag = Path(given), "--identity"
    elif run is not None:
        place, flag = directory(run) / subject, "the run's credentials"
    else:
        raise HobsError(f"--identity: {missing}")
    try:
        return identity(place, swarm)
    except HobsError as exc:
        raise HobsError(f"{flag}: {exc}") from None


def identity(place: Path, swarm: str | None = None) -> Credential:
    """The identity directory ``place``: its certificate's subject (with ``swarm``, it must
    be that swarm's), its key (readable by its owner only) and CA. Raises ``HobsError``
    naming what is wrong."""
    cert, key, ca, about = (place / n for n in ("cert.pem", "key.pem", "ca.pem", "swarm.json"))
    for path in (cert, key, ca, about):
        if not path.is_file():
            raise HobsError(f"identity {place}: {path.name} is missing")
    mode = stat.S_IMODE(os.stat(key).st_mode)
    if mode & 0o077:
        raise HobsError(
            f"identity {place}: key.pem may be read by others (mode {mode:o}); chmod 600 {key}"
        )
    try:
        cn = common_name_of(cert)
    except ValueError as exc:
        raise HobsError(f"identity {place}: cert.pem is not a certificate ({exc})") from None
    parts = cn.split(".", 2)
    if len(parts) != 3 or parts[0] != "hobs":
        raise HobsError(f"identity {place}: {cn!r} is not a hobs identity (hobs.<swarm>.<who>)")
    if swarm is not None and parts[1] != swarm:
        raise HobsError(f"identity {place}: belongs to swarm {parts[1]!r}, not {swarm!r}")
    try:
        meta = json.loads(about.read_text())
        agents, routers = int(meta["agents"]), int(meta.get("routers", 0))
        if meta["swarm"] != parts[1] or agents < 1:
            raise ValueError("does not match the certificate")
    except (ValueError, KeyError, TypeError) as exc:
        raise HobsError(f"identity {place}: swarm.json: {exc}") from None
    if parts[2] not in access.subjects(agents, routers):
        raise HobsError(f"identity {place}: {parts[2]!r} is not a subject of swarm {parts[1]!r}")
    identity = Identity(cert=cert, key=key, ca=ca)
    return Credential(parts[2], parts[1], agents, identity, place, routers)
