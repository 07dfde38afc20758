"""teledemo router: a Zenoh router for networks without multicast (there is no zenohd on
PyPI; a Python session in router mode is one).

A rig on one machine (`network: local`) needs no router, and neither does a `network: lan`
rig in Zenoh's peer mode with multicast scouting on a LAN that passes multicast. Where
multicast is blocked (many Wi-Fi and office networks, VPNs, cloud), run `teledemo router`
on one machine and give every process `mode: client` (or `peer`) with `connect/endpoints`
naming it; `listen` makes it reachable.

`--users` turns on Zenoh's usrpwd authentication; `--tls-cert`/`--tls-key` serve `tls/`
endpoints (Zenoh's `transport/link/tls` keys), and `--mtls` with `--tls-ca` also demands a
client certificate signed by that CA.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading

from teledemo.common.bus import BusConfigError, zenoh_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 or tls/0.0.0.0:7447 "
        "(repeatable; default tcp/0.0.0.0:7447, or tls/0.0.0.0:7447 with --tls-cert)",
    )
    parser.add_argument(
        "--multicast", action="store_true", help="also answer multicast scouting (off by default)"
    )
    parser.add_argument(
        "--users",
        metavar="FILE",
        help="user:password lines; only sessions with one of them may connect "
        "(Zenoh usrpwd authentication; the first line is the router's own)",
    )
    tls = parser.add_argument_group(
        "TLS", "encrypt the tls/ endpoints; clients then connect to tls/HOST:PORT"
    )
    tls.add_argument(
        "--tls-cert",
        metavar="FILE",
        help="PEM certificate the router shows on its tls/ endpoints; its subjectAltName "
        "must name the host clients connect to (IP:10.0.0.5 for tls/10.0.0.5:7447)",
    )
    tls.add_argument("--tls-key", metavar="FILE", help="the certificate's PEM private key")
    tls.add_argument(
        "--tls-ca",
        metavar="FILE",
        help="PEM certificate of the CA that signs client certificates (for --mtls)",
    )
    tls.add_argument(
        "--mtls",
        action="store_true",
        help="mutual TLS: refuse TLS clients without a certificate signed by --tls-ca",
    )


class UsageError(Exception):
    pass


def _pem(flag: str, path: str, kind: str) -> str:
    """The absolute path of a readable PEM file holding `kind`, or a UsageError naming it."""
    try:
        with open(path) as f:
            text = f.read()
    except (OSError, UnicodeDecodeError) as exc:
        reason = getattr(exc, "strerror", None) or exc
        raise UsageError(f"{flag} {path}: cannot read it ({reason})") from exc
    if "-----BEGIN ENCRYPTED PRIVATE KEY-----" in text:
        raise UsageError(
            f"{flag} {path}: the key is encrypted; Zenoh needs it unencrypted "
            "(openssl ... -nodes, or openssl pkey -in KEY -out PLAIN_KEY)"
        )
    if not any(
        line.startswith("-----BEGIN ") and line.rstrip().endswith(f"{kind}-----")
        for line in text.splitlines()
    ):
        raise UsageError(f"{flag} {path}: no PEM {kind.lower()} in it (-----BEGIN ...{kind}-----)")
    return os.path.abspath(path)


def tls_section(args: argparse.Namespace, endpoints: list[str]) -> dict | None:
    """Zenoh's `transport/link/tls` map for these options, or None when TLS is not used."""
    tls_endpoints = [e for e in endpoints if e.startswith("tls/")]
    if not (args.tls_cert or args.tls_key or args.tls_ca or args.mtls or tls_endpoints):
        return None
    if not (args.tls_cert and args.tls_key):
        raise UsageError(
            "TLS needs both --tls-cert and --tls-key"
            + (f" for {', '.join(tls_endpoints)}" if tls_endpoints else "")
        )
    if not tls_endpoints:
        raise UsageError("--tls-cert given but no --listen endpoint is tls/ (tls/0.0.0.0:7447)")
    if args.mtls and not args.tls_ca:
        raise UsageError("--mtls needs --tls-ca, the CA that signs the client certificates")
    section = {
        "listen_certificate": _pem("--tls-cert", args.tls_cert, "CERTIFICATE"),
        "listen_private_key": _pem("--tls-key", args.tls_key, "PRIVATE KEY"),
        "enable_mtls": bool(args.mtls),
    }
    if args.tls_ca:
        section["root_ca_certificate"] = _pem("--tls-ca", args.tls_ca, "CERTIFICATE")
    return section


def run(args: argparse.Namespace) -> int:
    import zenoh

    endpoints = args.listen or ["tls/0.0.0.0:7447" if args.tls_cert else "tcp/0.0.0.0:7447"]
    section: dict = {
        "mode": "router",
        "listen": {"endpoints": endpoints},
        "scouting": {"multicast": {"enabled": bool(args.multicast)}},
    }
    transport: dict = {}
    try:
        tls = tls_section(args, endpoints)
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if tls is not None:
        transport["link"] = {"tls": tls}
        plain = [e for e in endpoints if not e.startswith("tls/")]
        if plain:
            unguarded = "not encrypted" + (
                ", and open to clients without a certificate" if args.mtls else ""
            )
            print(f"warning: {', '.join(plain)}: {unguarded}", file=sys.stderr)
    if args.users:
        try:
            first = next(line for line in open(args.users).read().splitlines() if ":" in line)
        except (OSError, StopIteration) as exc:
            print(f"error: --users {args.users}: no user:password line ({exc})", file=sys.stderr)
            return 1
        user, password = first.split(":", 1)
        transport["auth"] = {
            "usrpwd": {"user": user, "password": password, "dictionary_file": args.users}
        }
    if transport:
        section["transport"] = transport
    try:
        session = zenoh.open(zenoh_config(section))
    except (BusConfigError, zenoh.ZError) as exc:
        print(f"error: cannot start the router on {', '.join(endpoints)}: {exc}", file=sys.stderr)
        return 1
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    notes = [n for n, on in (("TLS", tls), ("mTLS", args.mtls), ("usrpwd", args.users)) if on]
    extra = "".join(f", {n}" for n in notes)
    print(f"router: listening on {', '.join(endpoints)} (zid {session.zid()}{extra})", flush=True)
    while not stop.wait(0.5):
        pass
    session.close()
    print("router: stopped", flush=True)
    return 0
