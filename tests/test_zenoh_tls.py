"""Zenoh TLS and mutual TLS through `teledemo router`, with throwaway certificates made by
openssl. Every session talks to a router on 127.0.0.1 only, multicast off.

Zenoh (rustls) checks the router's certificate against the endpoint's host: a client that
connects to tls/127.0.0.1:PORT needs `IP:127.0.0.1` in the certificate's subjectAltName.
"""

from __future__ import annotations

import select
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
import zenoh

from teledemo.common.bus import Bus, PubMaster, SubMaster, zenoh_config
from teledemo.schemas import RobotCommand, topics

from .conftest import free_port

pytestmark = pytest.mark.slow  # every test here starts processes

PREFIX = "teledemo/test/tls"


def openssl(*args: str, cwd: Path) -> None:
    done = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True)
    assert done.returncode == 0, f"openssl {' '.join(args)}: {done.stderr}"


def make_ca(d: Path, name: str) -> None:
    openssl(
        "req",
        "-x509",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:prime256v1",
        "-nodes",
        "-days",
        "2",
        "-subj",
        f"/CN={name}",
        "-keyout",
        f"{name}.key",
        "-out",
        f"{name}.pem",
        "-addext",
        "basicConstraints=critical,CA:TRUE",
        "-addext",
        "keyUsage=critical,keyCertSign,cRLSign",
        cwd=d,
    )


def make_cert(d: Path, name: str, ca: str, extensions: str) -> None:
    (d / f"{name}.ext").write_text(extensions)
    openssl(
        "req",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:prime256v1",
        "-nodes",
        "-subj",
        f"/CN={name}",
        "-keyout",
        f"{name}.key",
        "-out",
        f"{name}.csr",
        cwd=d,
    )
    openssl(
        "x509",
        "-req",
        "-in",
        f"{name}.csr",
        "-CA",
        f"{ca}.pem",
        "-CAkey",
        f"{ca}.key",
        "-CAcreateserial",
        "-days",
        "2",
        "-extfile",
        f"{name}.ext",
        "-out",
        f"{name}.pem",
        cwd=d,
    )


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    """ca: the rig's CA; router: its server certificate for 127.0.0.1; client: a client
    certificate it signed; other-ca: a CA nobody trusts; wrong-name: a router certificate
    from the rig's CA for another address."""
    d = tmp_path_factory.mktemp("certs")
    make_ca(d, "ca")
    make_ca(d, "other-ca")
    server = "basicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth\n"
    make_cert(d, "router", "ca", server + "subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    make_cert(d, "wrong-name", "ca", server + "subjectAltName=IP:127.0.0.2\n")
    make_cert(d, "client", "ca", "basicConstraints=CA:FALSE\nextendedKeyUsage=clientAuth\n")
    return d


def start_router(*args: str) -> subprocess.Popen:
    """`teledemo router` as a subprocess, once it says it is listening."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "teledemo.tools.cli", "router", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    ready, _, _ = select.select([proc.stdout], [], [], 30)
    line = proc.stdout.readline() if ready else ""
    if "router: listening on" not in line:
        proc.kill()
        pytest.fail(f"router did not start: {line!r} {proc.communicate()[1]}")
    return proc


def stop_router(proc: subprocess.Popen) -> None:
    proc.terminate()
    assert proc.wait(timeout=20) == 0


def tls_router(certs: Path, port: int, *more: str) -> subprocess.Popen:
    return start_router(
        "--listen",
        f"tls/127.0.0.1:{port}",
        "--tls-cert",
        str(certs / "router.pem"),
        "--tls-key",
        str(certs / "router.key"),
        *more,
    )


def client(port: int, ca: Path | None, cert: Path | None = None, **tls) -> dict:
    """A `zenoh:` section: a client of the router at tls/127.0.0.1:port."""
    if ca is not None:
        tls["root_ca_certificate"] = str(ca / "ca.pem") if ca.is_dir() else str(ca)
    if cert is not None:
        tls.update(
            enable_mtls=True,
            connect_certificate=str(cert / "client.pem"),
            connect_private_key=str(cert / "client.key"),
        )
    return {
        "mode": "client",
        "connect": {"endpoints": [f"tls/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": tls}},
    }


def commands_from(sm: SubMaster, src: str, n: int, pm: PubMaster, timeout: float = 10) -> int:
    """Publish commands from pm until the subscriber has n of them from src (or time is up);
    the subscription may take a moment to reach the router."""
    got = 0
    deadline = time.monotonic() + timeout
    while got < n and time.monotonic() < deadline:
        pm.send(topics.ROBOT_COMMAND, RobotCommand(mode="ee_velocity"))
        sm.update(timeout=0.05)
        got += sum(1 for _, _, m in sm.drain() if m.src == src)
    return got


def test_tls_clients_talk_through_the_router(certs):
    """A `zenoh:` section written as in launch.yaml: two TLS clients of `teledemo router`,
    one publishes robot commands and the other receives them."""
    port = free_port()
    router = tls_router(certs, port)
    section = yaml.safe_load(f"""
zenoh:
  mode: client
  connect: {{endpoints: ["tls/127.0.0.1:{port}"]}}
  scouting: {{multicast: {{enabled: false}}}}
  transport: {{link: {{tls: {{root_ca_certificate: {certs / "ca.pem"}}}}}}}
""")["zenoh"]
    sender, receiver = Bus("sender", PREFIX, section), Bus("receiver", PREFIX, section)
    try:
        sm = SubMaster(receiver, [], queued=[topics.ROBOT_COMMAND])
        assert commands_from(sm, "sender", 5, PubMaster(sender)) == 5
        plain = dict(section, connect={"endpoints": [f"tcp/127.0.0.1:{port}"]})
        with pytest.raises(zenoh.ZError):  # the port speaks TLS only
            zenoh.open(zenoh_config(plain))
    finally:
        sender.close()
        receiver.close()
        stop_router(router)


def test_with_mtls_a_client_without_a_certificate_cannot_publish(certs):
    port = free_port()
    router = tls_router(certs, port, "--tls-ca", str(certs / "ca.pem"), "--mtls")
    try:
        with pytest.raises(zenoh.ZError):  # the CA alone is not enough: refused
            zenoh.open(zenoh_config(client(port, certs)))
        # A peer keeps trying in the background instead of failing: it opens, publishes,
        # and nothing it sends gets through.
        intruder_section = client(port, certs)
        intruder_section.update(
            mode="peer",
            listen={"endpoints": ["tcp/127.0.0.1:0"]},
            connect={"endpoints": [f"tls/127.0.0.1:{port}"], "exit_on_failure": False},
        )
        intruder = Bus("intruder", PREFIX, intruder_section)
        rig = Bus("rig", PREFIX, client(port, certs, cert=certs))
        operator = Bus("operator", PREFIX, client(port, certs, cert=certs))
        try:
            sm = SubMaster(rig, [], queued=[topics.ROBOT_COMMAND])
            assert commands_from(sm, "operator", 5, PubMaster(operator)) == 5  # the control
            assert commands_from(sm, "intruder", 1, PubMaster(intruder), timeout=2) == 0
        finally:
            for bus in (intruder, rig, operator):
                bus.close()
    finally:
        stop_router(router)


def test_a_client_that_does_not_trust_the_ca_cannot_connect(certs):
    port = free_port()
    router = tls_router(certs, port)
    try:
        for ca in (None, certs / "other-ca.pem"):  # Web PKI roots only; another CA
            with pytest.raises(zenoh.ZError):
                zenoh.open(zenoh_config(client(port, ca)))
        zenoh.open(zenoh_config(client(port, certs))).close()  # the control
    finally:
        stop_router(router)


def test_the_router_certificate_must_name_the_host(certs):
    """Signed by the trusted CA but for 127.0.0.2: refused on tls/127.0.0.1, unless the
    client turns name verification off (the control: only the name was wrong)."""
    port = free_port()
    router = start_router(
        "--listen",
        f"tls/127.0.0.1:{port}",
        "--tls-cert",
        str(certs / "wrong-name.pem"),
        "--tls-key",
        str(certs / "wrong-name.key"),
    )
    try:
        with pytest.raises(zenoh.ZError):
            zenoh.open(zenoh_config(client(port, certs)))
        zenoh.open(zenoh_config(client(port, certs, verify_name_on_connect=False))).close()
    finally:
        stop_router(router)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--listen", "tls/127.0.0.1:0"], "needs both --tls-cert and --tls-key"),
        (
            ["--tls-cert", "{d}/missing.pem", "--tls-key", "{d}/router.key"],
            "--tls-cert {d}/missing.pem: cannot read it (No such file or directory)",
        ),
        (
            ["--tls-cert", "{d}/router.key", "--tls-key", "{d}/router.key"],
            "--tls-cert {d}/router.key: no PEM certificate",
        ),
        (
            ["--tls-cert", "{d}/router.pem", "--tls-key", "{d}/router.pem"],
            "--tls-key {d}/router.pem: no PEM private key",
        ),
        (
            ["--tls-cert", "{d}/router.pem", "--tls-key", "{d}/router.key", "--mtls"],
            "--mtls needs --tls-ca",
        ),
        (
            [
                "--tls-cert",
                "{d}/router.pem",
                "--tls-key",
                "{d}/router.key",
                "--listen",
                "tcp/127.0.0.1:0",
            ],
            "no --listen endpoint is tls/",
        ),
    ],
)
def test_router_tls_options_are_checked(certs, args, message):
    from teledemo.tools import cli

    done = subprocess.run(
        [sys.executable, "-m", cli.__name__, "router", *(a.format(d=certs) for a in args)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert done.returncode == 1
    assert message.format(d=certs) in done.stderr
