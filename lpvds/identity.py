"""Who a certificate names: its common name (the identity Zenoh's access control matches) and its role.

``lpvds certs`` writes the role into the certificate itself, as the subject's organizational unit
(OU=worker, OU=coordinator, OU=router), signed by the CA like the name; a certificate without one (made
before roles were written) has the role its name's prefix implies (worker*, coordinator*/coord*, router*).
"""

from __future__ import annotations

from typing import NamedTuple

ROLES = ("router", "worker", "coordinator")


class Identity(NamedTuple):
    """name: the certificate's common name; role: one of ROLES, or None (no OU and no telling prefix)."""

    name: str
    role: str | None


def role_of(name: str) -> str | None:
    """The role a name implies by its prefix (worker*, coordinator*/coord*, router*), else None."""
    low = name.lower()
    for prefix, role in (("worker", "worker"), ("coordinator", "coordinator"), ("coord", "coordinator"),
                         ("router", "router")):
        if low.startswith(prefix):
            return role
    return None


def identity(cert) -> Identity:
    """The Identity of a ``cryptography`` x509 certificate (the OU's role, else the name's prefix)."""
    from cryptography.x509.oid import NameOID
    cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    name = str(cn[0].value) if cn else ""
    ou = [str(a.value) for a in cert.subject.get_attributes_for_oid(NameOID.ORGANIZATIONAL_UNIT_NAME)]
    role = next((r for r in ou if r in ROLES), None)
    return Identity(name, role if role is not None else role_of(name))


def file_identity(path) -> Identity:
    """The Identity of the PEM certificate at ``path`` (ValueError when it is no certificate)."""
    from pathlib import Path
    from cryptography import x509
    return identity(x509.load_pem_x509_certificate(Path(path).read_bytes()))
