"""Throwaway certificates for the security and balancing tests and ``bench/security.py``.

:func:`make_pki` writes, with the ``cryptography`` package, a CA, a server certificate for
localhost / 127.0.0.1 / ::1, a client certificate, and a stranger CA with a client
certificate of its own (trusted by nothing of ours). EC P-256 keys, valid one day.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID


@dataclass(frozen=True)
class Pki:
    folder: Path
    ca: Path  # CA certificate (PEM) that signed server and client
    server_cert: Path
    server_key: Path
    client_cert: Path
    client_key: Path
    stranger_ca: Path  # another CA
    stranger_cert: Path  # a client certificate the other CA signed
    stranger_key: Path


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    path.write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                       serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()))


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _ca(cn: str) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = _key()
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(_name(cn))
        .public_key(key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                     content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False,
                                     encipher_only=False, decipher_only=False), critical=True)
        .sign(key, hashes.SHA256())
    )
    return cert, key


def _leaf(ca: x509.Certificate, ca_key: ec.EllipticCurvePrivateKey, cn: str, *, server: bool
          ) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = _key()
    now = dt.datetime.now(dt.UTC)
    b = (
        x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca.subject)
        .public_key(key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage(
            [ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH]),
            critical=False)
    )
    if server:
        b = b.add_extension(x509.SubjectAlternativeName([
            x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
            x509.IPAddress(ipaddress.ip_address("::1")),
        ]), critical=False)
    return b.sign(ca_key, hashes.SHA256()), key


def make_pki(folder: Path) -> Pki:
    """A CA, a server certificate for localhost, a client certificate, and a stranger CA with
    its own client certificate, written as PEM files into ``folder``."""
    ca, ca_key = _ca("dmg test CA")
    srv, srv_key = _leaf(ca, ca_key, "localhost", server=True)
    cli, cli_key = _leaf(ca, ca_key, "alice", server=False)
    sca, sca_key = _ca("stranger CA")
    scli, scli_key = _leaf(sca, sca_key, "mallory", server=False)
    p = Pki(folder, folder / "ca.pem", folder / "server.pem", folder / "server.key",
            folder / "client.pem", folder / "client.key", folder / "stranger-ca.pem",
            folder / "stranger.pem", folder / "stranger.key")
    for path, cert in ((p.ca, ca), (p.server_cert, srv), (p.client_cert, cli),
                       (p.stranger_ca, sca), (p.stranger_cert, scli)):
        _write_cert(path, cert)
    for path, key in ((p.server_key, srv_key), (p.client_key, cli_key),
                      (p.stranger_key, scli_key)):
        _write_key(path, key)
    return p


