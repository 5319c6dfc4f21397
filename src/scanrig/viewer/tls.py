"""The viewer's self-signed TLS certificate: made on first use, kept per user, reused while it fits.

WebXR runs only in a secure context, which off ``localhost`` means HTTPS, so
``scanrig view --https`` needs a certificate for the addresses and names a
headset on the LAN uses.  :func:`viewer_certificate` keeps one in
:func:`config_dir` (``$XDG_CONFIG_HOME/scanrig``, else ``~/.config/scanrig``):

* ``viewer-key.pem``: an ECDSA P-256 private key, mode 0600 (the folder 0700);
* ``viewer-cert.pem``: a self-signed certificate, valid :data:`VALID_DAYS`
  days, with every requested name and address as a subject alternative name.

It is reused while it is valid for at least another day, matches its key and
names every requested host; otherwise a new key and certificate replace it
(its fingerprint then changes, and a browser asks again).  A browser cannot
verify a self-signed certificate: the user checks the SHA-256 fingerprint it
shows against the one ``scanrig view`` prints, once per browser.
"""

from __future__ import annotations

import base64
import datetime as dt
import hashlib
import ipaddress
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from ..core import InputError, ScanrigError, write_bytes

__all__ = ["VALID_DAYS", "Certificate", "config_dir", "viewer_certificate"]

#: Validity of a new certificate, days.
VALID_DAYS = 365
CERT_NAME = "viewer-cert.pem"
KEY_NAME = "viewer-key.pem"


@dataclass(frozen=True)
class Certificate:
    """The viewer's certificate and key files and what identifies them.

    Attributes
    ----------
    cert_path, key_path : Path
        PEM files (the key is readable by its owner only).
    sha256 : str
        SHA-256 fingerprint of the certificate (DER), colon-separated upper-case hex, as
        browsers show it.
    spki_sha256 : str
        Base64 SHA-256 of the public key (SubjectPublicKeyInfo, DER): what Chromium's
        ``--ignore-certificate-errors-spki-list`` takes.
    not_after : datetime.datetime
        End of validity (UTC).
    hosts : tuple of str
        The names and addresses it is valid for.
    created : bool
        Whether this call made it (else an existing one was reused).
    """

    cert_path: Path
    key_path: Path
    sha256: str
    spki_sha256: str
    not_after: dt.datetime
    hosts: tuple[str, ...]
    created: bool


def config_dir() -> Path:
    """The per-user configuration folder: ``$XDG_CONFIG_HOME/scanrig``, else ``~/.config/scanrig``."""
    base = os.environ.get("XDG_CONFIG_HOME") or ""
    return (Path(base) if Path(base).is_absolute() else Path.home() / ".config") / "scanrig"


def viewer_certificate(hosts, *, directory: str | Path | None = None,
                       now: dt.datetime | None = None) -> Certificate:
    """The certificate for ``hosts``: the stored one if it still fits, else a new one.

    Parameters
    ----------
    hosts : iterable of str
        Names (DNS SANs) and IP addresses (IP SANs) the certificate must be valid for.
    directory : path-like, optional
        Where the key and certificate live (default :func:`config_dir`).
    now : datetime, optional
        The current time (UTC), for tests.

    Raises
    ------
    InputError
        If the folder cannot be created or written.
    """
    try:
        from cryptography import x509  # heavy dependency, only --https needs it
        from cryptography.hazmat.primitives import serialization
    except ImportError:
        raise ScanrigError("serving HTTPS needs the cryptography package: pip install 'cryptography>=42'") from None

    directory = Path(directory) if directory is not None else config_dir()
    now = now or dt.datetime.now(dt.timezone.utc)
    wanted = _split_hosts(hosts)
    cert_path, key_path = directory / CERT_NAME, directory / KEY_NAME
    cert = _reusable(cert_path, key_path, wanted, now)
    created = cert is None
    if created:
        try:
            directory.mkdir(parents=True, exist_ok=True, mode=0o700)
            cert = _generate(cert_path, key_path, wanted, now)
        except OSError as exc:
            raise InputError(directory, f"cannot write the viewer's TLS certificate: {exc.strerror or exc}") from None
    der = cert.public_bytes(serialization.Encoding.DER)
    spki = cert.public_key().public_bytes(serialization.Encoding.DER,
                                          serialization.PublicFormat.SubjectPublicKeyInfo)
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    names = [*san.get_values_for_type(x509.DNSName), *map(str, san.get_values_for_type(x509.IPAddress))]
    return Certificate(cert_path=cert_path, key_path=key_path,
                       sha256=":".join(f"{b:02X}" for b in hashlib.sha256(der).digest()),
                       spki_sha256=base64.b64encode(hashlib.sha256(spki).digest()).decode("ascii"),
                       not_after=cert.not_valid_after_utc, hosts=tuple(names), created=created)


def _split_hosts(hosts) -> tuple[set[str], set]:
    names, ips = set(), set()
    for h in hosts:
        h = str(h).strip("[]").lower()
        try:
            ips.add(ipaddress.ip_address(h))
        except ValueError:
            names.add(h)
    return names, ips


def _reusable(cert_path: Path, key_path: Path, wanted, now: dt.datetime):
    """The stored certificate, if valid for another day, matching its key and covering ``wanted``."""
    from cryptography import x509  # heavy dependency, only --https needs it
    from cryptography.hazmat.primitives import serialization

    try:
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except (OSError, ValueError, x509.ExtensionNotFound):
        return None
    spki = serialization.PublicFormat.SubjectPublicKeyInfo
    if key.public_key().public_bytes(serialization.Encoding.DER, spki) != \
            cert.public_key().public_bytes(serialization.Encoding.DER, spki):
        return None
    if not (cert.not_valid_before_utc <= now and cert.not_valid_after_utc - now > dt.timedelta(days=1)):
        return None
    names, ips = wanted
    if not (names <= {n.lower() for n in san.get_values_for_type(x509.DNSName)}
            and ips <= set(san.get_values_for_type(x509.IPAddress))):
        return None
    if key_path.stat().st_mode & 0o077:
        os.chmod(key_path, 0o600)
    return cert


def _generate(cert_path: Path, key_path: Path, wanted, now: dt.datetime):
    """A new P-256 key (written 0600) and a self-signed server certificate for ``wanted``."""
    from cryptography import x509  # heavy dependency, only --https needs it
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    names, ips = wanted
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "scanrig viewer"),
                         x509.NameAttribute(NameOID.ORGANIZATION_NAME, "scanrig (self-signed)")])
    san = [x509.DNSName(n) for n in sorted(names)] + [x509.IPAddress(ip) for ip in sorted(ips, key=str)]
    cert = (x509.CertificateBuilder()
            .subject_name(subject).issuer_name(subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))  # tolerate a headset's clock a little behind
            .not_valid_after(now + dt.timedelta(days=VALID_DAYS))
            .add_extension(x509.SubjectAlternativeName(san), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    _write_private(key_path, key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                               serialization.NoEncryption()))
    write_bytes(cert_path, cert.public_bytes(serialization.Encoding.PEM))
    return cert


def _write_private(path: Path, data: bytes) -> None:
    """Write ``data`` atomically to a file only its owner can read (``mkstemp`` creates it 0600)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o600)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
