"""web: the operator console and the phone teleop page, over HTTPS, from one process.

The console (`/`) shows the cameras live, the episode (state, index, running time, saved
count, success ratio), the task for the next episode, big buttons for start, stop and
save, discard, re-record, success and failure labels and a red e-stop, each process's
health and the monitor's live data-quality warnings. The phone page (`/phone`) is the
`phone` input device's front end: a hold-to-move button, a stick, a lift bar, a gripper
slider and the device's orientation (or a WebXR pose), sent as PhoneSamples.

- The figures are the monitor's: this process runs the watch (common/watch.py)
  with the pages as its view. Episode buttons are requests to the logger through the
  episode-control client, and each page sees the reply to its own request.
- HTTPS: the user's certificate and key, or a self-signed one made on first start in
  `tls_dir` (beside the launch file), renewed `renew_days` before it lapses.
- Every request and socket needs the pairing token (kept in `tls_dir`, printed at start
  with the URL and a QR code): without it, 401 and nothing reaches the bus. Sockets from a
  foreign origin are refused; each page's control messages are rate-limited.
- Camera frames go out as the newest only, one at a time per camera per page: the next
  goes when the page says it drew the last, so a slow page gets fewer frames and never a
  queue, and nothing it does slows the rig.
- The server pings each page: its clock's offset (the fastest of recent pings) moves a
  phone's event stamps onto this machine's clock, so the recorded latency is real.

aiohttp serves it: HTTP, TLS and WebSockets on one asyncio loop, with a send that waits
for each socket's own buffer (the per-client backpressure the camera views need).
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import datetime
import hmac
import ipaddress
import json
import logging
import math
import os
import secrets
import socket
import ssl
import struct
import sys
import threading
import time
import uuid
from pathlib import Path

from teledemo.common import node as node_lib
from teledemo.common import realtime, watch
from teledemo.common.clock import Exchange, estimate
from teledemo.common.config import ConfigError, LaunchConfig, build
from teledemo.common.episode_client import EVENT_ACTIONS, EpisodeClient, NoAnswer, describe
from teledemo.common.node import Node
from teledemo.processes.configs.mapper import MapperConfig, episode_buttons
from teledemo.processes.configs.web import WebConfig
from teledemo.processes.input_devices.keyboard import KeyboardConfig
from teledemo.schemas import (
    CameraFrame,
    EpisodeStatus,
    EStop,
    PhoneSample,
    RobotStatus,
    WebStatus,
    topics,
)

PAGES = Path(__file__).resolve().parent / "web_pages"
TOKEN_COOKIE = "teledemo_token"
PING_EVERY_S = 2.0
PINGS_AT_CONNECT = 10
FIRST_PINGS_EVERY_S = 0.1
"""A new page's first pings are spaced over its first second: a page still loading answers
late, and a burst sent at once would all wait behind its scripts, leaving no fast exchange
to take the offset from (one answered 90 ms late puts the offset off by about 45 ms)."""
CLOCK_SAMPLES = 16
"""Pings kept per page; the offset is the fastest one's."""
STATUS_EVERY_S = 1.0
MAX_PENDING = 8
RENEW_CHECK_S = 3600.0
log = logging.getLogger("web")


CONFIG_CLASS = WebConfig


# -- TLS and the token ---------------------------------------------------------------------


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


def console_keys(launch: LaunchConfig) -> dict[str, dict[str, str]]:
    """The console's shortcuts: {button: {"key", "action"}} for each of the keyboard
    device's episode buttons, with its key (input.keyboard.buttons) and what the mapper
    does on it (mapper.events), so a key does on the console what it does on the keyboard.
    The keyboard's quit button is left out: it ends the session, not the page's to do."""
    keys = build(KeyboardConfig, launch.section("input").get("keyboard", {}),
                 f"{launch.path}: input.keyboard").buttons  # fmt: skip
    mapper = build(MapperConfig, launch.section("mapper"), f"{launch.path}: mapper")
    return {
        button: {"key": keys[button], "action": action}
        for button, action in episode_buttons(mapper, "keyboard").items()
        if button in keys and button != "quit" and action in EVENT_ACTIONS
    }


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


# -- pieces with no server in them ---------------------------------------------------------


class RateLimit:
    """A token bucket: `rate_hz` a second on average, `burst` at once."""

    def __init__(self, rate_hz: float, burst: int):
        self.rate, self.burst = rate_hz, float(burst)
        self.level, self.t = float(burst), time.monotonic()

    def allow(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        self.level = min(self.burst, self.level + (now - self.t) * self.rate)
        self.t = now
        if self.level >= 1.0:
            self.level -= 1.0
            return True
        return False


class PageClock:
    """A page's clock against this machine's, NTP-style (common/clock.py): the server
    sends a ping, the page answers with its own time, and of the recent exchanges the
    fastest one tells the offset (the page's clock minus ours) within half its round trip."""

    def __init__(self, keep: int = CLOCK_SAMPLES):
        self._sent: dict[int, int] = {}
        self._exchanges: collections.deque[Exchange] = collections.deque(maxlen=keep)
        self._next_id = 0
        self.offset_ns = 0
        self.rtt_ns = 0
        """The exchange used (0: none answered yet)."""

    def ping(self, now_ns: int | None = None) -> dict:
        self._next_id += 1
        self._sent[self._next_id] = time.time_ns() if now_ns is None else now_ns
        while len(self._sent) > 2 * CLOCK_SAMPLES:
            self._sent.pop(next(iter(self._sent)))
        return {"type": "ping", "id": self._next_id}

    def pong(self, ping_id: int, page_ns: int, now_ns: int | None = None) -> None:
        sent = self._sent.pop(ping_id, None)
        if sent is None:
            return
        returned = time.time_ns() if now_ns is None else now_ns
        # We ask and the page answers at once: its one stamp is both t2 and t3.
        self._exchanges.append(Exchange(sent, page_ns, page_ns, returned))
        best = estimate(self._exchanges)
        if best is not None:  # an Exchange's offset is ours minus the page's
            self.offset_ns, self.rtt_ns = -best.offset_ns, best.rtt_ns

    def to_local(self, page_ns: int) -> int:
        return page_ns - self.offset_ns


def _number(value: object, lo: float, hi: float, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{what} must be a finite number, got {value!r}")
    return max(lo, min(hi, float(value)))


def phone_sample(msg: dict, client: str, clock: PageClock, recv_ns: int) -> PhoneSample:
    """A page's phone message as a PhoneSample, its stamp moved onto this clock (never
    later than its receipt); ValueError, naming the field, for anything malformed."""
    try:
        seq = int(msg["seq"])
        page_ns = int(_number(msg["t"], 0, math.inf, "t") * 1e6)
        stick = msg.get("stick") or [0.0, 0.0]
        if not isinstance(stick, list) or len(stick) != 2:
            raise ValueError("stick must be [x, y]")
        orientation = msg.get("orientation") or []
        xr = msg.get("xr") or []
        if not isinstance(orientation, list) or len(orientation) not in (0, 3):
            raise ValueError("orientation must be [alpha, beta, gamma]")
        if not isinstance(xr, list) or len(xr) not in (0, 7):
            raise ValueError("xr must be [x, y, z, qw, qx, qy, qz]")
        sample = PhoneSample(
            client=client,
            page_seq=seq,
            page_stamp_ns=page_ns,
            clock_offset_ns=clock.offset_ns,
            clock_rtt_ns=clock.rtt_ns,
            held=msg.get("held") is True,
            stick=[_number(v, -1, 1, "stick") for v in stick],
            lift=_number(msg.get("lift", 0.0), -1, 1, "lift"),
            orientation=[_number(v, -360, 360, "orientation") for v in orientation],
            xr_pose=[_number(v, -100, 100, "xr") for v in xr],
            gripper=_number(msg.get("gripper", 0.0), 0, 1, "gripper"),
        )
    except (KeyError, TypeError) as exc:
        raise ValueError(f"a phone message needs seq and t: {exc}") from None
    sample.stamp_ns = min(clock.to_local(page_ns), recv_ns) if clock.rtt_ns else recv_ns
    sample.received_ns = recv_ns
    return sample


def frame_payload(msg: CameraFrame) -> tuple[int, bytes]:
    """(seq, the bytes a page gets): a little-endian u32 header length, a JSON header,
    the JPEG as the camera sent it."""
    head = json.dumps(
        {"camera": msg.camera, "seq": msg.seq, "stamp_ns": msg.stamp_ns,
         "frame_index": msg.frame_index, "width": msg.width, "height": msg.height}
    ).encode()  # fmt: skip
    return msg.seq, struct.pack("<I", len(head)) + head + bytes(msg.jpeg)


def snapshot_json(snap: watch.Snapshot) -> dict:
    """The monitor's figures for the console."""
    status = snap.status
    episode = None
    if status is not None:
        episode = {
            "state": status.state,
            "index": status.episode_index,
            "task": status.task,
            "duration_s": status.duration_s,
            "saved": status.saved_this_run,
            "labelled": status.labelled_this_run,
            "succeeded": status.succeeded_this_run,
            "line": watch.recording_line(status, snap.status_recv_ns),
            "disk": watch.disk_line(status),
        }
    return {
        "type": "snapshot",
        "episode": episode,
        "warnings": snap.warnings,
        "topics": [
            {
                "topic": r.topic,
                "rate_hz": round(r.rate_hz, 1),
                "expected_hz": r.expected_hz,
                "dropped": r.dropped,
                "new_drops": r.new_drops,
                "problem": r.problem,
            }
            for r in snap.topics
        ],  # fmt: skip
        "processes": [
            {
                "process": p.process,
                "machine": p.machine,
                "state": p.state,
                "cpu_percent": p.cpu_percent,
                "loop_hz": p.loop_hz,
                "missed": p.missed_deadlines,
                "scheduling": p.scheduling,
            }
            for p in snap.processes
        ],  # fmt: skip
        "clocks": [watch.clock_text(c) for c in snap.clocks],
    }


# -- the server ----------------------------------------------------------------------------


@dataclasses.dataclass(eq=False)
class Client:
    """One open page."""

    ws: object
    page: str
    limit: RateLimit
    id: str = dataclasses.field(default_factory=lambda: uuid.uuid4().hex[:8])
    clock: PageClock = dataclasses.field(default_factory=PageClock)
    wake: asyncio.Event = dataclasses.field(default_factory=asyncio.Event)
    sent: dict[str, int] = dataclasses.field(default_factory=dict)
    """Per camera, the seq of the frame last sent."""
    unacked: set[str] = dataclasses.field(default_factory=set)
    """Cameras whose last frame the page has not drawn yet: nothing more goes."""
    last_phone_seq: int = 0
    pending: int = 0
    """Messages handed to its socket and not yet written out: a page that stopped reading
    gets no more than MAX_PENDING (aiohttp's heartbeat closes it within 20 s)."""


class WebServer:
    """The HTTPS server on its own thread and asyncio loop; the process's main thread
    (the monitor's loop) hands it frames and figures through the post_* methods."""

    def __init__(
        self, cfg: WebConfig, node: Node, token: str, certificate: Certificate, keys: dict
    ):
        self.cfg, self.node, self.token = cfg, node, token
        self.certificate = certificate
        self.keys = keys
        self.ssl = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
        self.ssl.load_cert_chain(certificate.cert, certificate.key)
        self.clients: set[Client] = set()
        self.consoles = 0
        """Open console pages: frames are made into page messages only while there is one."""
        self.frames: dict[str, tuple[int, bytes]] = {}
        self.last_snapshot: dict | None = None
        self.last_episode: dict | None = None
        self.estop = False
        self.refused = 0
        self.rate_limited = 0
        self.invalid = 0
        self.phone_lost = 0
        self.episodes: EpisodeClient | None = None
        self._asked: dict[str, Client] = {}
        self.loop = asyncio.new_event_loop()
        self.port = cfg.port
        self._started = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="web", daemon=True)

    # Called from the main thread.

    def start(self) -> None:
        self._thread.start()
        self._started.wait()
        if self._error is not None:
            raise self._error

    def stop(self) -> None:
        if self.loop.is_running():
            self.loop.call_soon_threadsafe(self._shutdown.set)
            self._thread.join(timeout=5)

    def post_frame(self, msg: CameraFrame) -> None:
        """A new frame, made into what pages get only while a console is open (the count
        is the server thread's; read here, it is at worst one frame late)."""
        if self.consoles:
            self.loop.call_soon_threadsafe(self._on_frame, msg.camera, frame_payload(msg))

    def post(self, message: dict) -> None:
        self.loop.call_soon_threadsafe(self._broadcast, message)

    # The server's thread.

    def _run(self) -> None:
        try:
            self._serve()
        except BaseException as exc:  # the main thread must not wait for a start that failed
            if not self._started.is_set():
                self._error = exc
                self._started.set()
            raise

    def _serve(self) -> None:
        from aiohttp import web

        if self.cfg.server_priority:
            refused = realtime.raise_this_thread(self.cfg.server_priority)
            if refused:
                log.warning("server thread: %s; it runs normal", refused)
            else:
                log.info("server thread: SCHED_FIFO %d", self.cfg.server_priority)
        asyncio.set_event_loop(self.loop)
        self._shutdown = asyncio.Event()
        self.episodes = EpisodeClient(self.node.bus)

        @web.middleware
        async def auth(request, handler):
            return await self._auth_impl(request, handler)

        app = web.Application(middlewares=[auth])
        app.router.add_get("/", self._page("console.html"))
        app.router.add_get("/phone", self._page("phone.html"))
        app.router.add_get("/static/{name}", self._static)
        app.router.add_get("/ws", self._socket)
        runner = web.AppRunner(app, access_log=None, handle_signals=False)
        try:
            self.loop.run_until_complete(runner.setup())
            site = web.TCPSite(runner, self.cfg.host, self.cfg.port, ssl_context=self.ssl)
            self.loop.run_until_complete(site.start())
            self.port = site._server.sockets[0].getsockname()[1]
        except OSError as exc:
            self._error = OSError(
                f"web: cannot listen on {self.cfg.host}:{self.cfg.port}: {exc.strerror} "
                f"(set web.port to a free port, or 0 for any)"
            )
            self._started.set()
            return
        self._started.set()
        tasks = [self.loop.create_task(t) for t in (self._replies(), self._renew())]
        self.loop.run_until_complete(self._shutdown.wait())
        for t in tasks:
            t.cancel()
        for client in list(self.clients):
            self.loop.run_until_complete(client.ws.close())
        self.loop.run_until_complete(runner.cleanup())

    def _authorized(self, request) -> bool:
        given = request.query.get("token") or request.cookies.get(TOKEN_COOKIE, "")
        auth = request.headers.get("Authorization", "")
        if auth.startswith("Bearer "):
            given = auth[len("Bearer ") :]
        return bool(given) and hmac.compare_digest(given.encode(), self.token.encode())

    async def _auth_impl(self, request, handler):
        from aiohttp import web

        if not self._authorized(request):
            self.refused += 1
            return web.Response(
                status=401,
                text="401: this page needs the rig's token: open the address the web process "
                "printed, with its ?token=...\n",
                headers={"Cache-Control": "no-store"},
            )
        response = await handler(request)
        if request.query.get("token") and isinstance(response, web.Response):
            # The page drops the token from its address; the cookie carries it from then on.
            response.set_cookie(TOKEN_COOKIE, self.token, secure=True, httponly=True,
                                samesite="Strict")  # fmt: skip
        return response

    def _page(self, name: str):
        from aiohttp import web

        async def handler(_request):
            return web.Response(
                body=(PAGES / name).read_bytes(),
                content_type="text/html",
                headers=SECURITY_HEADERS,
            )

        return handler

    async def _static(self, request):
        from aiohttp import web

        name = request.match_info["name"]
        path = PAGES / name
        if "/" in name or name.startswith(".") or not path.is_file() or name.endswith(".html"):
            raise web.HTTPNotFound()
        kind = {".js": "text/javascript", ".css": "text/css", ".png": "image/png"}
        return web.Response(
            body=path.read_bytes(),
            content_type=kind.get(path.suffix, "application/octet-stream"),
            headers=SECURITY_HEADERS,
        )

    def _origin_ok(self, request) -> bool:
        origin = request.headers.get("Origin")
        return (
            origin is None
            or origin == f"https://{request.host}"
            or (origin in self.cfg.allowed_origins)
        )

    async def _socket(self, request):
        from aiohttp import WSMsgType, web

        if not self._origin_ok(request):
            self.refused += 1
            return web.Response(
                status=403, text=f"403: origin {request.headers['Origin']} refused\n"
            )
        if len(self.clients) >= self.cfg.max_clients:
            return web.Response(status=503, text=f"503: {self.cfg.max_clients} pages are open\n")
        page = request.query.get("page", "console")
        # No permessage-deflate: frames are JPEGs already (deflate kept 95% of them, at
        # about 0.9 ms of CPU each), and aiohttp compresses every message of a socket
        # that negotiated it.
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=1 << 16, compress=False)
        await ws.prepare(request)
        client = Client(ws, page, RateLimit(self.cfg.control_rate_hz, self.cfg.control_burst))
        self.clients.add(client)
        self.consoles += page == "console"
        log.info("%s page %s opened from %s", page, client.id, request.remote)
        sender = self.loop.create_task(self._send_frames(client)) if page == "console" else None
        pinger = None
        try:
            await ws.send_json({"type": "hello", "client": client.id, "keys": self.keys,
                                "task": self.node.launch.rig.task})  # fmt: skip
            for msg in (self.last_snapshot, self.last_episode, self._robot()):
                if msg:
                    await ws.send_json(msg)
            pinger = self.loop.create_task(self._pings(client))
            async for message in ws:
                if message.type == WSMsgType.TEXT:
                    await self._on_text(client, message.data)
                elif message.type == WSMsgType.ERROR:
                    break
        finally:
            if pinger:
                pinger.cancel()
            self.clients.discard(client)
            self.consoles -= page == "console"
            if not self.consoles:
                self.frames.clear()  # no longer kept fresh: the next console waits for new ones
            if sender:
                sender.cancel()
            log.info("%s page %s closed", page, client.id)
        return ws

    async def _on_text(self, client: Client, text: str) -> None:
        recv_ns = time.time_ns()
        try:
            msg = json.loads(text)
            kind = msg["type"]
        except (ValueError, KeyError, TypeError):
            self.invalid += 1
            return
        if kind == "pong":
            try:
                client.clock.pong(
                    int(msg["id"]), int(_number(msg["t"], 0, math.inf, "t") * 1e6), recv_ns
                )
            except (KeyError, TypeError, ValueError):
                self.invalid += 1
                return
            await client.ws.send_json({"type": "clock", "offset_ns": client.clock.offset_ns,
                                       "rtt_ns": client.clock.rtt_ns})  # fmt: skip
            return
        if kind == "ack":
            client.unacked.discard(str(msg.get("camera")))
            client.wake.set()
            return
        if kind == "estop" and msg.get("engaged") is True:  # never limited
            self.node.pm.send(
                topics.ROBOT_ESTOP, EStop(engaged=True, reason=f"web page {client.id}")
            )
            return
        if not client.limit.allow():
            self.rate_limited += 1
            return
        try:
            if kind == "phone":
                sample = phone_sample(msg, client.id, client.clock, recv_ns)
                if client.last_phone_seq and sample.page_seq > client.last_phone_seq + 1:
                    self.phone_lost += sample.page_seq - client.last_phone_seq - 1
                client.last_phone_seq = sample.page_seq
                self.node.pm.send(topics.PHONE_SAMPLE, sample)
            elif kind == "estop":
                self.node.pm.send(
                    topics.ROBOT_ESTOP, EStop(engaged=False, reason=f"web page {client.id}")
                )
            elif kind == "episode":
                self._episode(client, msg)
            else:
                raise ValueError(f"unknown message type {kind!r}")
        except ValueError as exc:
            self.invalid += 1
            await client.ws.send_json({"type": "error", "text": str(exc)})

    def _episode(self, client: Client, msg: dict) -> None:
        """An episode button (episode_client.EVENT_ACTIONS); a start carries the task."""
        steps = EVENT_ACTIONS.get(msg.get("action"))
        if steps is None:
            raise ValueError(f"unknown episode action {msg.get('action')!r}")
        task = str(msg.get("task", ""))[:500]
        for action, success in steps:
            text = task if action in ("start", "toggle") else ""
            request = self.episodes.send(action, task=text, success=success)
            self._asked[request.request_id] = client

    async def _replies(self) -> None:
        while True:
            for request, reply in self.episodes.replies():
                client = self._asked.pop(request.request_id, None)
                if isinstance(reply, NoAnswer):
                    out = {
                        "type": "reply",
                        "action": request.action,
                        "ok": False,
                        "text": str(reply),
                    }
                else:
                    out = {"type": "reply", "action": request.action, "ok": reply.ok,
                           "text": describe(reply)}  # fmt: skip
                if client is not None and not client.ws.closed:
                    await client.ws.send_json(out)
            await asyncio.sleep(0.02)

    async def _pings(self, client: Client) -> None:
        """The page's clock pings: PINGS_AT_CONNECT over its first second, then every
        PING_EVERY_S."""
        sent = 0
        while not client.ws.closed:
            try:
                await client.ws.send_json(client.clock.ping())
            except ConnectionError:  # closing: the socket's own handler ends the page
                return
            sent += 1
            await asyncio.sleep(FIRST_PINGS_EVERY_S if sent < PINGS_AT_CONNECT else PING_EVERY_S)

    async def _renew(self) -> None:
        while self.certificate.made:
            await asyncio.sleep(RENEW_CHECK_S)
            cert, note = await self.loop.run_in_executor(None, self._ensure_certificate)
            if cert.expires != self.certificate.expires:
                self.ssl.load_cert_chain(cert.cert, cert.key)  # new handshakes use it
                self.certificate = cert
                log.info("%s", note)

    def _ensure_certificate(self) -> tuple[Certificate, str]:
        return ensure_certificate(self.certificate.cert.parent, certificate_names(self.cfg.host),
                                  self.cfg.cert_days, self.cfg.renew_days)  # fmt: skip

    def _robot(self) -> dict:
        return {"type": "robot", "estop": self.estop}

    def _on_frame(self, camera: str, payload: tuple[int, bytes]) -> None:
        self.frames[camera] = payload
        for client in self.clients:
            if client.page == "console":
                client.wake.set()

    async def _send_frames(self, client: Client) -> None:
        """Each camera's newest frame, one at a time: the next once the page drew this."""
        while not client.ws.closed:
            await client.wake.wait()
            client.wake.clear()
            for camera, (seq, payload) in list(self.frames.items()):
                if camera in client.unacked or client.sent.get(camera) == seq:
                    continue
                client.unacked.add(camera)
                client.sent[camera] = seq
                try:
                    await client.ws.send_bytes(payload)
                except ConnectionError:
                    return

    def _broadcast(self, message: dict) -> None:
        if message["type"] == "snapshot":
            self.last_snapshot = message
        elif message["type"] == "episode":
            self.last_episode = message
        elif message["type"] == "robot":
            if message["estop"] == self.estop:
                return
            self.estop = message["estop"]
        for client in list(self.clients):
            if not client.ws.closed and client.pending < MAX_PENDING:
                client.pending += 1
                self.loop.create_task(self._send_json(client, message))

    @staticmethod
    async def _send_json(client: Client, message: dict) -> None:
        try:
            await client.ws.send_json(message)
        except ConnectionError:
            pass  # it went: its handler cleans up
        finally:
            client.pending -= 1


SECURITY_HEADERS = {
    "Cache-Control": "no-store",
    "Referrer-Policy": "no-referrer",
    "X-Content-Type-Options": "nosniff",
    "Content-Security-Policy": (
        "default-src 'self'; img-src 'self' blob: data:; connect-src 'self'; frame-ancestors 'none'"
    ),
}


class PagesView:
    """The monitor's view that is the web pages: frames and episode events go out as they
    come, the monitor's snapshot once an interval, WebStatus once a second."""

    def __init__(self, server: WebServer, node: Node, status: WebStatus):
        self.server, self.node, self.status = server, node, status
        self._next_status = 0.0

    def on_message(self, topic: str, msg) -> bool:
        if isinstance(msg, CameraFrame) and topic == topics.camera_topic(msg.camera):
            self.server.post_frame(msg)
        elif isinstance(msg, EpisodeStatus) and topic == topics.EPISODE_STATUS:
            self.server.post({
                "type": "episode", "state": msg.state, "index": msg.episode_index,
                "task": msg.task, "duration_s": msg.duration_s, "saved": msg.saved_this_run,
                "labelled": msg.labelled_this_run, "succeeded": msg.succeeded_this_run,
                "message": msg.message,
            })  # fmt: skip
        elif isinstance(msg, RobotStatus) and topic == topics.ROBOT_STATUS:
            self.server.post({"type": "robot", "estop": msg.estop})
        return False

    def poll(self) -> bool:
        now = time.monotonic()
        if now >= self._next_status:
            self._next_status = now + STATUS_EVERY_S
            s = self.status
            s.clients = len(self.server.clients)
            s.refused, s.rate_limited = self.server.refused, self.server.rate_limited
            s.invalid, s.phone_lost = self.server.invalid, self.server.phone_lost
            s.cert_expires_ns = int(self.server.certificate.expires.timestamp() * 1e9)
            s.stamp_ns = 0
            self.node.pm.send(topics.WEB_STATUS, s)
        return False

    def show(self, snapshot: watch.Snapshot | None = None) -> None:
        if snapshot is not None:
            self.server.post(snapshot_json(snapshot))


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


def main(argv: list[str] | None = None) -> None:
    node, cfg = node_lib.start("web", WebConfig, argv)
    # The server thread waits for the GIL behind the monitor's loop at most this long
    # (Python's default lets a thread keep it 5 ms).
    sys.setswitchinterval(0.0005)
    with node:
        where = f"{node.launch.path}: {node.name}"
        tls_dir = tls_dir_of(cfg, node.launch.path)
        try:
            if cfg.cert:
                certificate = user_certificate(cfg.cert, cfg.key, where)
                note = f"certificate {certificate.cert} (yours), valid until {certificate.expires:%Y-%m-%d}"
            else:
                certificate, note = ensure_certificate(
                    tls_dir, certificate_names(cfg.host), cfg.cert_days, cfg.renew_days
                )
            token_file = tls_dir / "token"
            token = load_token(cfg.token, token_file)
            keys = console_keys(node.launch)
        except (ConfigError, OSError) as exc:
            node.log.error("%s", exc)
            raise SystemExit(2) from None
        node.log.info("%s", note)
        server = WebServer(cfg, node, token, certificate, keys)
        try:
            server.start()
        except OSError as exc:
            node.log.error("%s", exc)
            raise SystemExit(2) from None
        console, phone = page_urls(cfg.host, server.port)
        print_pairing(console, phone, token, cfg.qr, cfg.host)
        node.log.info("listening on %s:%d (console %s)", cfg.host, server.port, console)
        status = WebStatus(
            url=console, phone_url=phone,
            token_file=str(token_file) if not cfg.token else "(web.token in the launch file)",
            listening=f"{cfg.host}:{server.port}", cert_file=str(certificate.cert),
            cert_expires_ns=int(certificate.expires.timestamp() * 1e9),
        )  # fmt: skip
        try:
            watch.run(node, cfg.monitor, view=PagesView(server, node, status))
        finally:
            server.stop()


if __name__ == "__main__":
    main()
