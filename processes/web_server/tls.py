"""HTTPS and pairing for the web process: the certificate (the user's, or one made and
renewed in tls_dir), the token, and the addresses printed with it."""

from __future__ import annotations

import dataclasses
import datetime
import ipaddress
import os
import secrets
import socket
import ssl
from pathlib import Path

from teledemo.common.config import ConfigError
from teledemo.processes.configs.web import WebConfig

RENEW_CHECK_S = 3600.0


@dataclasses.dataclass
class Certificate:
    cert: Path
    key: Path
    expires: datetime.datetime
    made: bool
    """Made by us (self-signed), so renewed by us."""


def lan_addresses() -> list[str]:
    """This machine's IPv4 addresses other than loopback and link-local, from the
    interfaces that are up (read from the OS: nothing is sent)."""
    import psutil

    stats = psutil.net_if_stats()
    out = []
    for name, addrs in psutil.net_if_addrs().items():
        if not stats.get(name) or not stats[name].isup:
            continue
        for a in addrs:
            if a.family != socket.AF_INET:
                continue
            ip = ipaddress.ip_address(a.address)
            if not (ip.is_loopback or ip.is_link_local):
                out.append(a.address)
    return sorted(set(out))


def certificate_names(host: str) -> list[str]:
    """What a made certificate must name: localhost, this host's name, 127.0.0.1, and
    the address it listens on (every LAN address when it listens on all)."""
    names = ["localhost", socket.gethostname(), "127.0.0.1"]
    if host in ("0.0.0.0", "", "::"):
        names += lan_addresses()
    elif host not in names:
        names.append(host)
    return list(dict.fromkeys(names))


def _read_cert(path: Path):
    from cryptography import x509

    return x509.load_pem_x509_certificate(path.read_bytes())


def _names_of(cert) -> set[str]:
    from cryptography import x509

    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return set()
    return {str(v) for v in san.get_values_for_type(x509.DNSName)} | {
        str(v) for v in san.get_values_for_type(x509.IPAddress)
    }


def _write_private(path: Path, data: bytes) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def ensure_certificate(
    tls_dir: Path,
    names: list[str],
    days: int,
    renew_days: int,
    now: datetime.datetime | None = None,
) -> tuple[Certificate, str]:
    """The certificate in tls_dir, made (again) if missing, unreadable, within renew_days
    of lapsing or not naming `names`; and what was done, for the log."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = now or datetime.datetime.now(datetime.UTC)
    cert_path, key_path = tls_dir / "cert.pem", tls_dir / "key.pem"
    why = "none was there"
    if cert_path.exists() and key_path.exists():
        try:
            cert = _read_cert(cert_path)
            expires = cert.not_valid_after_utc
            missing = set(names) - _names_of(cert)
            if expires - now <= datetime.timedelta(days=renew_days):
                why = f"the one there lapses on {expires:%Y-%m-%d}"
            elif missing:
                why = f"the one there does not name {', '.join(sorted(missing))}"
            else:
                return Certificate(cert_path, key_path, expires, True), (
                    f"certificate {cert_path} valid until {expires:%Y-%m-%d %H:%M} UTC"
                )
        except ValueError as exc:
            why = f"the one there cannot be read ({exc})"
    tls_dir.mkdir(parents=True, exist_ok=True)
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "teledemo web console")])
    alt: list[x509.GeneralName] = []
    for name in names:
        try:
            alt.append(x509.IPAddress(ipaddress.ip_address(name)))
        except ValueError:
            alt.append(x509.DNSName(name))
    expires = now + datetime.timedelta(days=days)
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(expires)
        .add_extension(x509.SubjectAlternativeName(alt), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .sign(key, hashes.SHA256())
    )
    _write_private(
        key_path,
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        ),
    )
    _write_private(cert_path, cert.public_bytes(serialization.Encoding.PEM))
    expires = cert.not_valid_after_utc
    return Certificate(cert_path, key_path, expires, True), (
        f"made a self-signed certificate {cert_path} ({why}), valid until "
        f"{expires:%Y-%m-%d %H:%M} UTC, for {', '.join(names)}"
    )


def user_certificate(cert: str, key: str, where: str) -> Certificate:
    """The user's own certificate and key, checked now, so a bad one is a clear error."""
    cert_path, key_path = Path(cert).expanduser(), Path(key).expanduser()
    if not key:
        raise ConfigError(f"{where}.key: a certificate ({cert}) needs its key")
    for path, what in ((cert_path, "cert"), (key_path, "key")):
        if not path.is_file():
            raise ConfigError(f"{where}.{what}: {path} is not a file")
    try:
        ssl.create_default_context(ssl.Purpose.CLIENT_AUTH).load_cert_chain(cert_path, key_path)
        expires = _read_cert(cert_path).not_valid_after_utc
    except (ssl.SSLError, ValueError) as exc:
        raise ConfigError(f"{where}.cert/key: {cert_path} and {key_path}: {exc}") from None
    return Certificate(cert_path, key_path, expires, False)


def load_token(configured: str, path: Path) -> str:
    """The configured token, else the one kept in `path`, else a new one kept there."""
    if configured:
        return configured
    if path.exists():
        token = path.read_text().strip()
        if token:
            return token
    path.parent.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(18)
    _write_private(path, (token + "\n").encode())
    return token


def tls_dir_of(cfg: WebConfig, launch_path: str) -> Path:
    """web.tls_dir, or web-tls/ beside the launch file `launch_path`."""
    if cfg.tls_dir:
        return Path(cfg.tls_dir).expanduser()
    return Path(launch_path).parent / WebConfig.MACHINE_FOLDERS["tls_dir"]


def page_urls(host: str, port: int) -> tuple[str, str]:
    """The console's and the phone page's addresses (no token): the LAN address when it
    listens on all of them, so a phone can open it."""
    shown = host
    if host in ("0.0.0.0", "", "::"):
        shown = next(iter(lan_addresses()), "127.0.0.1")
    base = f"https://{shown}:{port}"
    return base + "/", base + "/phone"


def with_token(url: str, token: str) -> str:
    return f"{url}?token={token}"


def print_pairing(console: str, phone: str, token: str, qr: bool, host: str) -> None:
    """The addresses with the token, and the phone page's as a QR code, on stdout."""
    print(f"web console: {with_token(console, token)}", flush=True)
    print(f"phone teleop: {with_token(phone, token)}", flush=True)
    if host in ("127.0.0.1", "localhost", "::1"):
        print("(this machine only: --set web.host=0.0.0.0 lets a phone on the LAN in)", flush=True)
    if qr:
        import segno

        segno.make(with_token(phone, token), error="m").terminal(compact=True)
        print(flush=True)
