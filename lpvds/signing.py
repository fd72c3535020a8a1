"""Signed model files: a coordinator's certificate vouches for every byte of the model it wrote.

A model file is a set of named arrays (:meth:`lpvds.model.Model.save`). Its digest is SHA-256 over
every array but the two below, in sorted name order, each as its name, dtype, shape and bytes; the
metadata (one JSON string) is an array like the others, so the certificate, the provenance and the
exact proof are covered too. ``signature`` holds the ECDSA P-256 signature of that digest by the
coordinator's key, ``signer`` its PEM certificate. ``verify(arrays, ca)`` checks that the signer's
certificate was issued by the CA (and is valid now), that its role is coordinator
(:mod:`lpvds.identity`), and that the signature is of these arrays: an edit to any field, a field
added or removed, or a signature moved from another file is refused (SignatureError).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
from pathlib import Path

import numpy as np

from lpvds.errors import LPVDSError
from lpvds.identity import Identity, identity

SIGNATURE_FIELDS = ("signature", "signer")


class SignatureError(LPVDSError):
    """A model file that is not signed, or not by a coordinator of the trusted CA, or changed since."""


def digest(arrays: dict) -> bytes:
    """SHA-256 (32 bytes) of the named arrays but ``signature`` and ``signer`` (see the module docstring)."""
    h = hashlib.sha256()
    for name in sorted(k for k in arrays if k not in SIGNATURE_FIELDS):
        a = np.ascontiguousarray(arrays[name])
        for part in (name, a.dtype.str, repr(tuple(a.shape))):
            b = part.encode()
            h.update(len(b).to_bytes(8, "little") + b)
        data = a.tobytes()
        h.update(len(data).to_bytes(8, "little") + data)
    return h.digest()


class Signer:
    """A coordinator's certificate and key (PEM files), which sign model files.

    Raises SignatureError when the files cannot be read, the key is not the certificate's, or the
    certificate's role is not coordinator."""

    def __init__(self, cert_path, key_path):
        from cryptography import x509
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        cert_path, key_path = Path(cert_path), Path(key_path)
        try:
            self.cert_pem = cert_path.read_bytes()
            cert = x509.load_pem_x509_certificate(self.cert_pem)
        except (OSError, ValueError) as e:
            raise SignatureError(f"{cert_path}: not a PEM certificate ({e})") from None
        try:
            self._key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
        except (OSError, ValueError, TypeError) as e:
            raise SignatureError(f"{key_path}: not an unencrypted PEM private key ({e})") from None
        if not isinstance(self._key, ec.EllipticCurvePrivateKey) or \
                cert.public_key().public_numbers() != self._key.public_key().public_numbers():
            raise SignatureError(f"{key_path} is not the key of {cert_path}")
        self.identity = identity(cert)
        if self.identity.role != "coordinator":
            raise SignatureError(f"{cert_path}: the certificate of {self.identity.name!r} has the role "
                                 f"{self.identity.role or 'none'}; only a coordinator's signs models "
                                 f"(lpvds certs DIR --name coordinator)")

    def sign_bytes(self, data: bytes) -> tuple[bytes, bytes]:
        """(DER signature of SHA-256(data), this signer's PEM certificate): a published model message."""
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        return self._key.sign(bytes(data), ec.ECDSA(hashes.SHA256())), self.cert_pem

    def sign(self, arrays: dict) -> dict:
        """{"signature": uint8 DER signature, "signer": uint8 PEM certificate} of ``arrays``."""
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec, utils
        sig = self._key.sign(digest(arrays), ec.ECDSA(utils.Prehashed(hashes.SHA256())))
        return {"signature": np.frombuffer(sig, np.uint8), "signer": np.frombuffer(self.cert_pem, np.uint8)}


def _trusted_signer(cert_pem: bytes, ca_path, source: str):
    """(the signer's certificate, its Identity) when the CA at ``ca_path`` issued it, it is valid now
    and its role is coordinator; SignatureError otherwise."""
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature
    ca_path = Path(ca_path)
    try:
        ca = x509.load_pem_x509_certificate(ca_path.read_bytes())
    except (OSError, ValueError) as e:
        raise SignatureError(f"--trust {ca_path}: not a PEM certificate ({e})") from None
    try:
        cert = x509.load_pem_x509_certificate(bytes(cert_pem))
    except ValueError:
        raise SignatureError(f"{source}: its signer field is not a certificate") from None
    who = identity(cert)
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        raise SignatureError(f"{source} is signed by {who.name!r}, whose certificate {ca_path} did not issue") from None
    now = _dt.datetime.now(_dt.timezone.utc)
    if not (cert.not_valid_before_utc <= now <= cert.not_valid_after_utc):
        raise SignatureError(f"{source} is signed by {who.name!r}, whose certificate is not valid now "
                             f"({cert.not_valid_before_utc:%Y-%m-%d} to {cert.not_valid_after_utc:%Y-%m-%d})")
    if who.role != "coordinator":
        raise SignatureError(f"{source} is signed by {who.name!r}, whose role is {who.role or 'none'}, not coordinator")
    return cert, who


def _check_signature(cert, who: Identity, signature: bytes, data: bytes, source: str, prehashed: bool) -> None:
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec, utils
    algorithm = ec.ECDSA(utils.Prehashed(hashes.SHA256()) if prehashed else hashes.SHA256())
    try:
        cert.public_key().verify(bytes(signature), data, algorithm)
    except (InvalidSignature, ValueError, TypeError):
        raise SignatureError(f"{source} was changed after {who.name!r} signed it (its signature does not match "
                             f"its contents)") from None


def verify(arrays: dict, ca_path, *, source: str = "the model") -> Identity:
    """The signer's Identity when ``arrays`` are signed by a coordinator whose certificate the CA at
    ``ca_path`` (PEM) issued; SignatureError naming why not."""
    if any(k not in arrays for k in SIGNATURE_FIELDS):
        Path(ca_path).is_file() or _trusted_signer(b"", ca_path, source)   # a bad --trust file is said first
        raise SignatureError(f"{source} is not signed (learn it with --tls DIR --tls-name COORDINATOR)")
    cert, who = _trusted_signer(np.asarray(arrays["signer"], np.uint8).tobytes(), ca_path, source)
    _check_signature(cert, who, np.asarray(arrays["signature"], np.uint8).tobytes(), digest(arrays), source, True)
    return who


def verify_bytes(data: bytes, signature: bytes, cert_pem: bytes, ca_path, *, source: str = "the message") -> Identity:
    """The signer's Identity when ``signature`` is a trusted coordinator's (as :func:`verify`) of ``data``."""
    cert, who = _trusted_signer(cert_pem, ca_path, source)
    _check_signature(cert, who, signature, bytes(data), source, False)
    return who


def verify_file(path, ca_path) -> Identity:
    """:func:`verify` of the model file at ``path`` (its arrays read as saved)."""
    import zipfile
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, AttributeError) as e:
        raise SignatureError(f"{path}: not a model file ({e})") from None
    return verify(arrays, ca_path, source=str(path))
