"""The web bench's baseline: a bare WebSocket server between a page and Zenoh.

`teledemo bench web` runs it beside the rig's web process, on the same certificate, to
measure what the shortest path costs on the same machine, the same browser and the same
load: phone messages from the real phone page (served from here, so the very same script
sends them) go straight onto one Zenoh key, and camera frames from the rig's camera
topics go straight to bench/bare_web_page.html, one frame per camera in flight. No
token, no validation, no schema, no input process, no mapper: only the clock pings,
which both need to put the page's stamps on this machine's clock.

    python -m teledemo.bench.bare_web CERT KEY ZENOH_JSON PHONE_KEY CAMERA_KEY...

It prints the port it listens on (loopback), then serves until SIGINT or SIGTERM.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import signal
import ssl
import struct
import sys
import time
from pathlib import Path

import msgpack
import zenoh
from aiohttp import WSMsgType, web

from teledemo.common.bus import open_session
from teledemo.processes.web_server.phone import (
    FIRST_PINGS_EVERY_S,
    PING_EVERY_S,
    PINGS_AT_CONNECT,
    PageClock,
)
from teledemo.processes.web_server.server import PAGES as PHONE_PAGES

FRAMES_PAGE = Path(__file__).with_name("bare_web_page.html")


class FramesPage:
    """One open frames page: each camera's frame in flight, and the newest one waiting."""

    def __init__(self, ws: web.WebSocketResponse):
        self.ws = ws
        self.in_flight: set[str] = set()
        self.waiting: dict[str, bytes] = {}

    def offer(self, camera: str, payload: bytes) -> None:
        if camera in self.in_flight:
            self.waiting[camera] = payload
        else:
            self.in_flight.add(camera)
            asyncio.ensure_future(self.ws.send_bytes(payload))

    def drawn(self, camera: str) -> None:
        self.in_flight.discard(camera)
        payload = self.waiting.pop(camera, None)
        if payload is not None:
            self.offer(camera, payload)


def frame_payload(sample: bytes) -> tuple[str, bytes]:
    """(camera, what the page gets: a u32 head length, a JSON head, the JPEG) from a
    CameraFrame as the camera put it on the bus (msgpack: an envelope and a body)."""
    env = msgpack.unpackb(sample, raw=False)
    camera = env["body"]["camera"]
    head = json.dumps({"camera": camera, "seq": env["seq"], "stamp_ns": env["stamp_ns"]})
    return camera, struct.pack("<I", len(head)) + head.encode() + env["body"]["jpeg"]


async def serve(
    cert: str, key: str, zenoh_section: dict, phone_key: str, cameras: list[str]
) -> None:
    """Serve until SIGINT/SIGTERM; print the port once listening."""
    loop = asyncio.get_running_loop()
    session = open_session(zenoh_section)
    phone_pub = session.declare_publisher(phone_key, express=True)
    pages: set[FramesPage] = set()

    def on_frame(payload: bytes) -> None:
        camera, data = frame_payload(payload)
        for page in pages:
            page.offer(camera, data)

    def on_sample(sample: zenoh.Sample) -> None:  # a Zenoh thread: hand over, never block
        if pages:
            loop.call_soon_threadsafe(on_frame, sample.payload.to_bytes())

    subscribers = [session.declare_subscriber(k, on_sample) for k in cameras]

    async def pings(ws: web.WebSocketResponse, clock: PageClock) -> None:
        for sent in itertools.count(1):
            try:
                await ws.send_json(clock.ping())
            except ConnectionError:  # closing: its handler ends the page
                return
            await asyncio.sleep(FIRST_PINGS_EVERY_S if sent < PINGS_AT_CONNECT else PING_EVERY_S)

    async def socket(request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(compress=False)
        await ws.prepare(request)
        clock = PageClock()
        page = FramesPage(ws) if request.query.get("page") == "frames" else None
        if page:
            pages.add(page)
        pinger = asyncio.ensure_future(pings(ws, clock))
        try:
            async for message in ws:
                if message.type != WSMsgType.TEXT:
                    continue
                recv_ns = time.time_ns()
                msg = json.loads(message.data)
                if msg["type"] == "pong":
                    clock.pong(msg["id"], int(msg["t"] * 1e6), recv_ns)
                    await ws.send_json(
                        {"type": "clock", "offset_ns": clock.offset_ns, "rtt_ns": clock.rtt_ns}
                    )
                elif msg["type"] == "phone" and math.isfinite(msg["t"]):
                    # The same correction as the web process: the page's stamp on our clock,
                    # never later than its receipt.
                    event_ns = min(clock.to_local(int(msg["t"] * 1e6)), recv_ns)
                    phone_pub.put(msgpack.packb([event_ns, time.time_ns(), msg["held"]]))
                elif msg["type"] == "ack" and page:
                    page.drawn(msg["camera"])
        finally:
            pinger.cancel()
            pages.discard(page)
        return ws

    async def phone_page(_request: web.Request) -> web.Response:
        return web.Response(
            body=(PHONE_PAGES / "phone.html").read_bytes(), content_type="text/html"
        )

    async def frames_page(_request: web.Request) -> web.Response:
        return web.Response(body=FRAMES_PAGE.read_bytes(), content_type="text/html")

    async def static(request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if "/" in name or not (PHONE_PAGES / name).is_file():
            raise web.HTTPNotFound()
        kind = "text/javascript" if name.endswith(".js") else "text/css"
        return web.Response(body=(PHONE_PAGES / name).read_bytes(), content_type=kind)

    app = web.Application()
    app.router.add_get("/phone", phone_page)
    app.router.add_get("/frames", frames_page)
    app.router.add_get("/static/{name}", static)
    app.router.add_get("/ws", socket)
    tls = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    tls.load_cert_chain(cert, key)
    runner = web.AppRunner(app, access_log=None, handle_signals=False)
    await runner.setup()
    site = web.TCPSite(runner, "127.0.0.1", 0, ssl_context=tls)
    await site.start()
    print(site._server.sockets[0].getsockname()[1], flush=True)
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    await runner.cleanup()
    for sub in subscribers:
        sub.undeclare()
    session.close()


def main(argv: list[str]) -> None:
    cert, key, zenoh_json, phone_key, *cameras = argv
    asyncio.run(serve(cert, key, json.loads(zenoh_json), phone_key, cameras))


if __name__ == "__main__":
    main(sys.argv[1:])
