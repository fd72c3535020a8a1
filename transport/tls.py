"""A private certificate authority for Zenoh's mutual TLS, made with ``cryptography``.

``make_certs(folder, names)`` writes ``ca.pem`` and ``ca-key.pem`` (a CA made on the first call
and reused afterwards, so that machines can be added later) and, per name, ``NAME.pem`` and
``NAME-key.pem``: a v3 certificate whose subject common name is NAME (the identity that Zenoh's
access control matches, exactly) with a subjectAltName (DNS:NAME, IP entries when NAME is an
address, 127.0.0.1 and ::1 for localhost, plus any addresses given), usable to listen (server
auth) and to connect (client auth). Keys are ECDSA P-256, written 0600 through a temporary file
and a rename. ``acl_json5(roles)`` is the router's access-control section for those names.

``TlsFiles(folder, name)`` names the files a process uses (``--tls DIR --tls-name NAME``) and
checks that they exist before Zenoh reads them.
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import json
import re
from dataclasses import dataclass
from pathlib import Path

from lpvds.atomic import write_atomic
from lpvds.errors import LPVDSError
from lpvds.transport import keys
from lpvds.identity import ROLES, role_of  # noqa: F401  (ROLES, role_of: this module's names for the CLI)

CA_NAME = "lpvds-ca"
_NAME = re.compile(r"^[A-Za-z0-9](?:[A-Za-z0-9.-]{0,62}[A-Za-z0-9])?$")
_RESERVED = {"ca", "acl"}


class CertError(LPVDSError, ValueError):
    """Certificate files or names that cannot be used (names the file or the name)."""


def check_name(name: str) -> str:
    """A certificate name: a DNS label sequence or an IP address, usable as a file name."""
    if name.lower() in _RESERVED or not (_NAME.match(name) or _is_ip(name)) or ".." in name:
        raise CertError(f"certificate name {name!r}: use letters, digits, '.' and '-' (e.g. worker-1, "
                        f"router.example.org or 10.0.0.5); 'ca' and 'acl' are taken")
    return name


def _is_ip(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
        return True
    except ValueError:
        return False


def _new_key():
    from cryptography.hazmat.primitives.asymmetric import ec
    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key) -> bytes:
    from cryptography.hazmat.primitives import serialization
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _cert_pem(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization
    return cert.public_bytes(serialization.Encoding.PEM)


def _load_ca(folder: Path):
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization
    cert_path, key_path = folder / "ca.pem", folder / "ca-key.pem"
    try:
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
    except (OSError, ValueError) as e:
        raise CertError(f"{cert_path}: not a PEM certificate ({e})") from None
    try:
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as e:
        raise CertError(f"{key_path}: not an unencrypted PEM private key ({e})") from None
    if cert.public_key().public_numbers() != key.public_key().public_numbers():
        raise CertError(f"{key_path} is not the key of {cert_path}")
    return cert, key


def _make_ca(days: int):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import NameOID
    key = _new_key()
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, CA_NAME),
                      x509.NameAttribute(NameOID.ORGANIZATION_NAME, "lpvds")])
    now = _dt.datetime.now(_dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - _dt.timedelta(minutes=5)).not_valid_after(now + _dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return cert, key


def _san_entries(name: str, extra: list[str]) -> list:
    from cryptography import x509
    out, seen = [], set()

    def add(entry):
        if entry not in seen:
            seen.add(entry)
            out.append(entry)

    for value in [name, *extra]:
        if _is_ip(value):
            add(x509.IPAddress(ipaddress.ip_address(value)))
        else:
            add(x509.DNSName(value))
        if value.lower() == "localhost":
            add(x509.IPAddress(ipaddress.ip_address("127.0.0.1")))
            add(x509.IPAddress(ipaddress.ip_address("::1")))
    return out


def _make_leaf(name: str, extra: list[str], ca_cert, ca_key, days: int, role: str | None = None):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    key = _new_key()
    now = _dt.datetime.now(_dt.timezone.utc)
    ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]
                                    + ([x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, role)] if role else [])))
            .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - _dt.timedelta(minutes=5)).not_valid_after(now + _dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectAlternativeName(_san_entries(name, extra)), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ski), critical=False)
            .sign(ca_key, hashes.SHA256()))
    return cert, key


def make_certs(folder: Path | str, names: list[str], *, hosts: dict[str, list[str]] | None = None,
               roles: dict[str, str | None] | None = None, days: int = 825, ca_days: int = 3650,
               force: bool = False) -> dict[str, list[Path]]:
    """Write the CA (made unless folder has one) and one certificate and key per name.

    roles: name -> router, worker or coordinator, written into the certificate as its subject's OU
    (:mod:`lpvds.identity`; default: the role the name's prefix implies, none for other names).

    hosts: extra subjectAltName entries per name (IP addresses or DNS names), e.g. the address
    the router listens on. An existing NAME.pem is replaced only with force. Returns
    {"ca": [ca.pem, ca-key.pem] (empty when reused), NAME: [NAME.pem, NAME-key.pem], ...}.
    """
    folder = Path(folder)
    hosts = hosts or {}
    names = [check_name(n) for n in names]
    if not names:
        raise CertError("give at least one --name")
    if len(set(names)) != len(names):
        raise CertError(f"names given twice: {sorted({n for n in names if names.count(n) > 1})}")
    for n, values in hosts.items():
        if n not in names:
            raise CertError(f"--host {n}=...: {n} is not one of the --name values")
        for v in values:
            if not (_is_ip(v) or _NAME.match(v)):
                raise CertError(f"--host {n}={v}: not an IP address or DNS name")
    if folder.exists() and not folder.is_dir():
        raise CertError(f"{folder} exists and is not a folder")
    if not force:
        taken = [str(folder / f"{n}.pem") for n in names if (folder / f"{n}.pem").exists()]
        if taken:
            raise CertError(f"{', '.join(taken)} already exist{'s' if len(taken) == 1 else ''} (--force replaces them)")
    has_ca = (folder / "ca.pem").exists() or (folder / "ca-key.pem").exists()
    if has_ca:
        ca_cert, ca_key = _load_ca(folder)
    else:
        ca_cert, ca_key = _make_ca(ca_days)
    folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    written: dict[str, list[Path]] = {"ca": []}
    if not has_ca:
        write_atomic(folder / "ca-key.pem", _key_pem(ca_key), mode=0o600)
        write_atomic(folder / "ca.pem", _cert_pem(ca_cert), mode=0o644)
        written["ca"] = [folder / "ca.pem", folder / "ca-key.pem"]
    for n in names:
        role = (roles or {}).get(n) or role_of(n)
        cert, key = _make_leaf(n, hosts.get(n, []), ca_cert, ca_key, days, role)
        write_atomic(folder / f"{n}-key.pem", _key_pem(key), mode=0o600)
        write_atomic(folder / f"{n}.pem", _cert_pem(cert), mode=0o644)
        written[n] = [folder / f"{n}.pem", folder / f"{n}-key.pem"]
    return written


def acl_config(roles: dict[str, str]) -> dict:
    """The router's ``access_control`` section for names by role (deploy/router-acl.json5 is this, for
    worker-1..4 and coordinator; a test keeps them equal).

    Each worker identity NAME may declare queryables and its liveliness token, reply, and put its
    heartbeats only under lpvds/worker/NAME/** and lpvds/worker/NAME.*/** (a worker's id is its
    certificate name, or NAME.i for several on one machine: no identity can answer in another's place);
    coordinators may query lpvds/worker/**, watch and ask for worker tokens, subscribe to the heartbeats,
    and each coordinator identity NAME put and subscribe to its own jobs' keys, lpvds/job/NAME/** (it
    sees no other coordinator's jobs); everything else is denied. Zenoh matches cert_common_names exactly.
    """
    workers = sorted(n for n, r in roles.items() if r == "worker")
    coordinators = sorted(n for n, r in roles.items() if r == "coordinator")
    rules = [
        {"id": "coordinator-in", "permission": "allow", "flows": ["ingress"],
         "messages": ["query", "liveliness_query", "declare_liveliness_subscriber"], "key_exprs": [f"{keys.WORKERS}/**"]},
        {"id": "coordinator-out", "permission": "allow", "flows": ["egress"],
         "messages": ["reply", "liveliness_token", "declare_queryable", "liveliness_query"],
         "key_exprs": [f"{keys.WORKERS}/**"]},
        # heartbeats (subsystem_worker.worker): workers put them, coordinators subscribe and receive
        {"id": "worker-beat-interest", "permission": "allow", "flows": ["egress"],
         "messages": ["declare_subscriber"], "key_exprs": [keys.ANY_PROGRESS]},
        {"id": "coordinator-beat-in", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber"], "key_exprs": [keys.ANY_PROGRESS]},
        {"id": "coordinator-beat-out", "permission": "allow", "flows": ["egress"],
         "messages": ["put"], "key_exprs": [keys.ANY_PROGRESS]},
    ]
    subjects, policies = [], []
    for name in workers:   # one rule set per identity: its own key space only
        own = [f"{keys.worker(name)}/**", f"{keys.worker(name)}.$*/**"]   # NAME, or NAME.i (one per core)
        rules += [{"id": f"worker-in.{name}", "permission": "allow", "flows": ["ingress"],
                   "messages": ["declare_queryable", "liveliness_token", "reply", "put"], "key_exprs": own},
                  {"id": f"worker-out.{name}", "permission": "allow", "flows": ["egress"],
                   "messages": ["query"], "key_exprs": own}]
        subjects.append({"id": f"worker.{name}", "cert_common_names": [name]})
        policies.append({"id": f"worker.{name}", "rules": [f"worker-in.{name}", f"worker-out.{name}",
                                                          "worker-beat-interest"], "subjects": [f"worker.{name}"]})
    for name in coordinators:   # each its own jobs' keys (coordinator.backend: lpvds/job/NAME/JOB/...)
        rules.append({"id": f"coordinator-job.{name}", "permission": "allow", "flows": ["ingress", "egress"],
                      "messages": ["put", "declare_subscriber"], "key_exprs": [f"{keys.JOBS}/{name}/**"]})
        subjects.append({"id": f"coordinator.{name}", "cert_common_names": [name]})
        policies.append({"id": f"coordinator.{name}", "rules": ["coordinator-in", f"coordinator-job.{name}",
                                                               "coordinator-out", "coordinator-beat-in",
                                                               "coordinator-beat-out"],
                         "subjects": [f"coordinator.{name}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def acl_json5(roles: dict[str, str]) -> str:
    """acl_config as a JSON5 document ``{access_control: {...}}`` for ``lpvds router --acl FILE``."""
    names = ", ".join(f"{n} ({r})" for n, r in sorted(roles.items())) or "none"
    acl = acl_config(roles)
    rows = lambda key: "".join(f"      {json.dumps(item)},\n" for item in acl[key])  # noqa: E731
    return (f"// Access control for the lpvds router, by certificate common name: {names}.\n"
            f"// Written by lpvds certs; use it with: lpvds router --tls DIR --tls-name ROUTER --acl THIS_FILE ...\n"
            f'{{\n  "access_control": {{\n    "enabled": true,\n    "default_permission": "deny",\n'
            f'    "rules": [\n{rows("rules")}    ],\n    "subjects": [\n{rows("subjects")}    ],\n'
            f'    "policies": [\n{rows("policies")}    ]\n  }}\n}}\n')


def acl_roles(path: Path | str) -> dict[str, str]:
    """{name: role} of an acl.json5 that acl_json5 wrote ({} when there is none)."""
    path = Path(path)
    if not path.is_file():
        return {}
    text = "\n".join(line for line in path.read_text().splitlines() if not line.lstrip().startswith("//"))
    text = re.sub(r",(\s*[\]}])", r"\1", text)  # the JSON5 trailing commas
    try:
        subjects = json.loads(text)["access_control"]["subjects"]
    except (ValueError, KeyError, TypeError):
        raise CertError(f"{path}: not an acl.json5 written by lpvds certs (move it away to start anew)") from None
    role = {"workers": "worker", "coordinators": "coordinator"}   # "workers": written before identities had their own
    kind = lambda sid: ("worker" if str(sid).startswith("worker.") else  # noqa: E731
                        "coordinator" if str(sid).startswith("coordinator.") else role.get(sid))
    return {n: kind(s.get("id")) for s in subjects if kind(s.get("id")) for n in s.get("cert_common_names", [])}


@dataclass(frozen=True)
class TlsFiles:
    """The files of one process's identity: DIR/ca.pem, DIR/NAME.pem, DIR/NAME-key.pem.

    name None: no own certificate (the connection is then refused by a router that asks for
    one, which every lpvds router does)."""

    folder: Path
    name: str | None

    @property
    def ca(self) -> Path:
        """DIR/ca.pem, the CA certificate."""
        return Path(self.folder) / "ca.pem"

    @property
    def cert(self) -> Path | None:
        """DIR/NAME.pem, this process's certificate (None without a name)."""
        return None if self.name is None else Path(self.folder) / f"{self.name}.pem"

    @property
    def key(self) -> Path | None:
        """DIR/NAME-key.pem, its private key (None without a name)."""
        return None if self.name is None else Path(self.folder) / f"{self.name}-key.pem"

    def check(self) -> "TlsFiles":
        """Raise CertError naming the first file that is missing or unreadable."""
        for path in (self.ca, self.cert, self.key):
            if path is None:
                continue
            if not path.is_file():
                hint = "" if path.exists() else f" (make it with: lpvds certs {self.folder} --name {self.name or 'NAME'})"
                raise CertError(f"TLS file {path} does not exist{hint}")
            try:
                with open(path, "rb") as f:
                    head = f.read(64)
            except OSError as e:
                raise CertError(f"TLS file {path}: {e.strerror}") from None
            if b"-----BEGIN" not in head:
                raise CertError(f"TLS file {path} is not PEM")
        return self

    def zenoh_section(self) -> dict:
        """transport.link.tls for this identity: the CA, own certificate and key on both sides, mTLS."""
        tls = {"root_ca_certificate": str(Path(self.ca).resolve()), "enable_mtls": self.name is not None,
               "verify_name_on_connect": True}
        if self.name is not None:
            cert, key = str(Path(self.cert).resolve()), str(Path(self.key).resolve())
            tls.update(listen_certificate=cert, listen_private_key=key,
                       connect_certificate=cert, connect_private_key=key)
        return tls
