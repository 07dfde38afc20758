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

Its parts are in processes/web_server/: tls (certificate, token, pairing), phone (each
page's clock, rate limits, phone samples) and server (aiohttp and the pages as a view).
aiohttp serves it: HTTP, TLS and WebSockets on one asyncio loop, with a send that waits
for each socket's own buffer (the per-client backpressure the camera views need)."""

from __future__ import annotations

import sys

from teledemo.common import node as node_lib
from teledemo.common import watch
from teledemo.common.config import ConfigError
from teledemo.processes.configs.web import WebConfig
from teledemo.processes.web_server.server import PagesView, WebServer, console_keys
from teledemo.processes.web_server.tls import (
    certificate_names,
    ensure_certificate,
    load_token,
    page_urls,
    print_pairing,
    tls_dir_of,
    user_certificate,
)
from teledemo.schemas import WebStatus

CONFIG_CLASS = WebConfig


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
