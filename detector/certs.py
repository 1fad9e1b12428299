"""A development CA and one certificate per identity (`nullguard certs DIR`), with `cryptography`.

    issue(Path("creds"), Policy.for_robots(["arm0"]), hosts=["router"])

writes `ca.pem`, `policy.json` and `<name>.pem` / `<name>.key` for every identity the policy
names (detector, dashboard, operator, reader, recorder, router, robot-arm0). Keys are ECDSA P-256,
written 0600 into a 0700 directory; certificates are valid for `days` and name `localhost`,
127.0.0.1, ::1 and `hosts` so that any identity can listen there (Zenoh checks the name
it connects to). The CA's key is written only with `keep_ca_key` (to issue more later);
`nullguard demo` keeps none, so nobody can mint a new identity for its run.
For production, issue the certificates from your own PKI with the same common names.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from pathlib import Path

from .access import CA_FILE, Policy, write_policy


def _write(path: Path, data: bytes, mode: int) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, mode)


def issue(directory: Path, policy: Policy, hosts: tuple[str, ...] | list[str] = (),
          days: int = 30, keep_ca_key: bool = False) -> list[str]:
    """Write the CA, the policy and a certificate + key per identity; returns the names."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    now = dt.datetime.now(dt.UTC)
    start, end = now - dt.timedelta(minutes=5), now + dt.timedelta(days=days)
    pem = serialization.Encoding.PEM
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "nullguard development CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(True, False, False, False, False, True, True, False,
                                       False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()),
                         critical=False)
          .sign(ca_key, hashes.SHA256()))
    _write(directory / CA_FILE, ca.public_bytes(pem), 0o644)
    if keep_ca_key:
        _write(directory / "ca.key", ca_key.private_bytes(
            pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()), 0o600)
    sans: list[x509.GeneralName] = [x509.DNSName("localhost"),
                                    x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
                                    x509.IPAddress(ipaddress.ip_address("::1"))]
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    names = policy.names()
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
                .issuer_name(ca_name).public_key(key.public_key())
                .serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(end)
                .add_extension(x509.SubjectAlternativeName(sans), critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]),
                               critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                    ca_key.public_key()), critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write(directory / f"{name}.pem", cert.public_bytes(pem), 0o644)
        _write(directory / f"{name}.key", key.private_bytes(
            pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()), 0o600)
    write_policy(directory, policy)
    return names
