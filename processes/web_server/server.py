"""The web process's aiohttp server: the pages, the token check, the WebSockets with
per-client backpressure for camera frames, and the pages as the watch's view."""

from __future__ import annotations

import asyncio
import dataclasses
import hmac
import json
import logging
import math
import ssl
import struct
import threading
import time
import uuid
from pathlib import Path

from teledemo.common import realtime, watch
from teledemo.common.config import LaunchConfig, build
from teledemo.common.episode_client import EVENT_ACTIONS, EpisodeClient, NoAnswer, describe
from teledemo.common.node import Node
from teledemo.processes.configs.mapper import CONTROL_ACTIONS, MapperConfig, episode_buttons
from teledemo.processes.configs.web import WebConfig
from teledemo.processes.input_devices.keyboard import KeyboardConfig
from teledemo.processes.web_server.phone import (
    FIRST_PINGS_EVERY_S,
    PING_EVERY_S,
    PINGS_AT_CONNECT,
    PageClock,
    RateLimit,
    _number,
    phone_sample,
)
from teledemo.processes.web_server.tls import (
    RENEW_CHECK_S,
    Certificate,
    certificate_names,
    ensure_certificate,
)
from teledemo.schemas import (
    CameraFrame,
    ControlRequest,
    ControlSource,
    EpisodeStatus,
    EStop,
    RobotStatus,
    WebStatus,
    topics,
)

PAGES = Path(__file__).resolve().parents[1] / "web_pages"


TOKEN_COOKIE = "teledemo_token"


STATUS_EVERY_S = 1.0


MAX_PENDING = 8


log = logging.getLogger("web")


def console_keys(launch: LaunchConfig) -> dict[str, dict[str, str]]:
    """The console's shortcuts: {button: {"key", "action"}} for each of the keyboard
    device's episode and control buttons, with its key (input.keyboard.buttons) and what
    the mapper does on it (mapper.events), so a key does on the console what it does on
    the keyboard.
    The keyboard's quit button is left out: it ends the session, not the page's to do."""
    keys = build(KeyboardConfig, launch.section("input").get("keyboard", {}),
                 f"{launch.path}: input.keyboard").buttons  # fmt: skip
    mapper = build(MapperConfig, launch.section("mapper"), f"{launch.path}: mapper")
    return {
        button: {"key": keys[button], "action": action}
        for button, action in episode_buttons(mapper, "keyboard").items()
        if button in keys
        and button != "quit"
        and (action in EVENT_ACTIONS or action in CONTROL_ACTIONS)
    }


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
        self.last_control: dict | None = None
        """Who is in control, in a rig with a policy (None: no policy seen)."""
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
            for msg in (self.last_snapshot, self.last_episode, self.last_control, self._robot()):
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
            elif kind == "control":
                action = msg.get("action")
                if action not in CONTROL_ACTIONS:
                    raise ValueError(f"unknown control action {action!r}")
                request = ControlRequest(action=action, device=f"web page {client.id}")
                self.node.pm.send(topics.CONTROL_REQUEST, request)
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
        elif message["type"] == "control":  # sent with every command: pass on changes only
            if message == self.last_control:
                return
            self.last_control = message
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
        elif isinstance(msg, ControlSource) and topic == topics.CONTROL_SOURCE:
            self.server.post({
                "type": "control", "source": msg.source, "device": msg.device,
                "reason": msg.reason, "interventions": msg.interventions,
            })  # fmt: skip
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
