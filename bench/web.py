"""teledemo bench web: the web process in a real browser, its latency and its CPU, each
latency against a bare baseline (bench/bare_web.py) in the same run and the same browser.

The bench runs the whole rig of launch.yaml (`teledemo launch`: two cameras rendering,
monitor, logger, bridge) with the `phone` input device and the web process on a loopback
port of its own, its certificate and token in a temporary folder, and drives Debian's
Chromium through Playwright, on loopback too. Beside it runs the baseline: a bare aiohttp
WebSocket server on the same certificate that puts each phone message straight onto one
Zenoh key and relays the rig's camera frames to a bare page. Each latency phase is
--pairs windows of ours and of the baseline by turns (harness.interleaved), --seconds
each, the other page idle (phone) or closed (frames), so a VM whose speed moves moves
both; each headline is ours's p99 over its windows against the baseline's:
- phone page event -> robot command: the phone page held (#hold pressed) while synthetic
  DeviceOrientation events sway it. Every message the page sends carries its page time,
  which the web process moves onto its clock as the PhoneSample's stamp; the input
  state and the mapper's command carry it on. The bench times, from that stamp, the
  sample, the input state and the command as its own subscriber receives them, the
  command's own stamp (when the mapper sent it: the headline) and the driver's receipt
  of it (robot/state's command_recv_ns). Baseline: the same phone page, served by the
  bare server, whose messages it stamps the same way (the same clock pings) and puts on
  Zenoh, timed to the put (and to the bench's receipt of it).
- camera frame -> shown on the console: the console page's record of each frame it drew
  (the frame's stamp, and when it was drawn on the server's clock). A frame's stamp is the
  sim state it shows, so this includes rendering and encoding; the bench's own
  subscriber to the cameras splits it where the frame reaches the bus (where the web
  process receives it too): stamp -> bus, and bus -> shown (web process, socket, page).
  Baseline: bench/bare_web_page.html drawing the same cameras' JPEGs the same way
  (createImageBitmap onto a canvas, one frame per camera in flight).
- the web process's CPU (psutil, its whole process) with 0, 1 and 3 consoles open, each
  shown both cameras, and the frames a second each console drew; per console over the
  0-console figure, and per frame drawn (a console that cannot keep up asks for fewer).
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import secrets
import select
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import msgpack
import psutil

from teledemo.bench.harness import (
    BenchError,
    Headline,
    Progress,
    camera_rates,
    interleaved,
    percentiles,
)
from teledemo.common.bus import SubMaster
from teledemo.common.config import LaunchConfig, load_launch
from teledemo.common.node import open_bus
from teledemo.common.subcommands import add_rig_arguments
from teledemo.processes.web_server.phone import FIRST_PINGS_EVERY_S, PINGS_AT_CONNECT
from teledemo.schemas import (
    CameraFrame,
    Heartbeat,
    InputState,
    PhoneSample,
    RobotCommand,
    RobotState,
    WebStatus,
    topics,
)

if TYPE_CHECKING:
    from playwright.sync_api import Browser, Page

CHROMIUM = "/usr/lib/chromium/chromium"
PHONE = {"viewport": {"width": 390, "height": 844}, "has_touch": True, "is_mobile": True}
CONSOLE = {"viewport": {"width": 1280, "height": 900}}
CLIENTS = (0, 1, 3)
GOALS = {
    "event_to_command_p99_ms": 10.0,
    "frame_to_screen_p99_ms": 100.0,
    "cpu_percent_per_client": 10.0,
}
# Turns the phone about the vertical and tilts it, a DeviceOrientation event every 10 ms.
SWAY = """() => { const t0 = performance.now();
  window.sway = setInterval(() => { const s = (performance.now() - t0) / 1000;
    window.dispatchEvent(new DeviceOrientationEvent('deviceorientation',
      {alpha: 20 * Math.sin(Math.PI * s), beta: 10 * Math.sin(0.6 * Math.PI * s), gamma: 0}));
  }, 10); }"""
STOP_SWAY = "() => { clearInterval(window.sway); teledemo.pause = true; }"
SHOWN_ALL = "(names) => names.every((n) => teledemo.frames.some((f) => f[0] === n))"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_rig_arguments(parser, positional=True)
    parser.add_argument(
        "--seconds", type=float, default=6.0, help="seconds a window, 2 to 60 (default 6)"
    )
    parser.add_argument(
        "--pairs", type=int, default=4, help="windows of ours and the baseline a phase (default 4)"
    )
    parser.add_argument(
        "--browser", default=CHROMIUM, help="the Chromium to drive (default %(default)s)"
    )
    parser.add_argument("--data", help="the rig's data folder and log (default: a temporary one)")


class Rig:
    """The rig under `teledemo launch`, and the bench's own session on its bus."""

    def __init__(self, args: argparse.Namespace, data: Path):
        self.token = secrets.token_urlsafe(18)
        # The bench's keys first: the user's --set may still change any of them.
        sets = [
            "network=local", f"rig.prefix=teledemo/bench/web_{os.getpid()}",
            "input.device=phone", "web.host=127.0.0.1", "web.port=0",
            f"web.tls_dir={data / 'tls'}", f"web.token={self.token}", "web.qr=false",
            "bridge.port=0", *args.set,
        ]  # fmt: skip
        self.launch: LaunchConfig = load_launch(args.config, sets)
        self.camera_hz = camera_rates(self.launch)
        self.cameras = list(self.camera_hz)
        self.bus = open_bus("bench", self.launch)  # first: a bad zenoh section starts nothing
        queued = [topics.PHONE_SAMPLE, topics.input_topic("phone"), topics.ROBOT_COMMAND,
                  topics.ROBOT_STATE]  # fmt: skip
        self.sm = SubMaster(self.bus, [topics.ROBOT_STATE, topics.WEB_STATUS, "heartbeat/*"],
                            queued=queued, queue_size=1 << 15)  # fmt: skip
        self.messages: list = []
        self.port = 0
        self.log_path = data / "launch.log"
        self.log = open(self.log_path, "w")  # noqa: SIM115 (the rig's, until it ends)
        cmd = [sys.executable, "-m", "teledemo.tools.cli", "launch", args.config,
               "--data", str(data), *[a for s in sets for a in ("--set", s)]]  # fmt: skip
        self.proc = subprocess.Popen(
            cmd, stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True
        )

    def pump(self, timeout: float = 0.02) -> None:
        self.sm.update(timeout=timeout)
        self.messages += self.sm.drain()

    def wait(self, ok: Callable[[], object], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not ok():
            if self.proc.poll() is not None:
                raise BenchError(f"the rig stopped, see {self.log_path}", code=1)
            if time.monotonic() > deadline:
                raise BenchError(f"waited {timeout_s:g} s for {what}, see {self.log_path}", code=1)
            self.pump()

    def web_status(self) -> WebStatus | None:
        msg = self.sm[topics.WEB_STATUS]
        return msg if isinstance(msg, WebStatus) else None

    def heartbeat(self, process: str) -> Heartbeat | None:
        msg = self.sm[topics.heartbeat_topic(process)]
        return msg if isinstance(msg, Heartbeat) else None

    def come_up(self) -> None:
        """Every process beating, the robot moving its loop, the web process listening."""
        names = [spec.name for spec in self.launch.processes]
        self.wait(lambda: all(self.heartbeat(n) for n in names), 120, "every process's heartbeat")
        self.wait(lambda: isinstance(self.sm[topics.ROBOT_STATE], RobotState), 30, "robot state")
        self.wait(self.web_status, 30, "the web process's status")
        self.port = int(self.web_status().listening.rsplit(":", 1)[1])

    def url(self, path: str) -> str:
        return f"https://127.0.0.1:{self.port}{path}?token={self.token}"

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        self.log.close()
        self.bus.close()


class BareServer:
    """The baseline (bench/bare_web.py) in a process of its own, on the web process's
    certificate and the rig's Zenoh config: its phone messages on a key outside the rig's
    prefix (nothing of the rig reads them), its frames from the rig's camera topics."""

    def __init__(self, rig: Rig):
        status = rig.web_status()
        cert = Path(status.cert_file)
        key = rig.launch.section("web").get("key") or cert.with_name("key.pem")
        self.phone_key = f"{rig.bus.prefix}_bare/phone"
        cameras = [rig.bus.key(topics.camera_topic(c)) for c in rig.cameras]
        cmd = [
            sys.executable,
            "-m",
            "teledemo.bench.bare_web",
            str(cert),
            str(key),
            json.dumps(rig.launch.zenoh),
            self.phone_key,
            *cameras,
        ]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=rig.log)
        ready, _, _ = select.select([self.proc.stdout], [], [], 30)
        line = self.proc.stdout.readline().strip() if ready else b""
        if not line.isdigit():
            self.close()
            raise BenchError(f"the bare WebSocket server did not start, see {rig.log_path}", 1)
        self.port = int(line)

    def url(self, path: str) -> str:
        return f"https://127.0.0.1:{self.port}{path}"

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def open_page(browser: Browser, url: str, context: dict) -> Page:
    """A page of its own browser context (its own cookie, its own socket), connected."""
    # bypass_csp: the pages forbid eval, which Playwright's wait_for_function uses.
    ctx = browser.new_context(ignore_https_errors=True, bypass_csp=True, **context)
    page = ctx.new_page()
    page.goto(url)
    page.wait_for_function("window.teledemo && teledemo.connected && teledemo.clockRttNs > 0",
                           timeout=30_000)  # fmt: skip
    # The page's first second of clock pings, as for a page in use: until then the offset
    # that puts its stamps on the rig's clock may still be off by a late answer.
    page.wait_for_timeout(1000 * PINGS_AT_CONNECT * FIRST_PINGS_EVERY_S)
    return page


def run_for(seconds: float, bar: Progress, tick: Callable[[], None]) -> float:
    """Call tick until `seconds` have passed, showing progress; the seconds it took."""
    start = time.monotonic()
    shown = -1
    while (elapsed := time.monotonic() - start) < seconds:
        tick()
        if int(elapsed) != shown:
            shown = int(elapsed)
            bar.update(shown)
    bar.update(seconds)
    bar.close()
    return time.monotonic() - start


def first_by_stamp(messages: list, kind: type, stamp: Callable) -> list[tuple[int, object]]:
    """(receive time, message) of the first message of `kind` carrying each nonzero
    stamp: a state repeated on a keepalive tick counts once."""
    seen: set[int] = set()
    out = []
    for _topic, recv_ns, msg in messages:
        if isinstance(msg, kind) and stamp(msg) and stamp(msg) not in seen:
            seen.add(stamp(msg))
            out.append((recv_ns, msg))
    return out


def p99_ms(values_ns: list[int]) -> float:
    """A window's p99 in ms; NaN for a window that got none."""
    return percentiles(values_ns).get("p99_ms", math.nan)


def hold_phone(
    page: Page, seconds: float, label: str, tick: Callable[[], None]
) -> tuple[float, int]:
    """Hold a paused phone page for `seconds` while it sways, then pause it again (an
    idle page sends nothing); the seconds it took and the messages it sent."""
    page.evaluate("teledemo.pause = false")
    page.evaluate(SWAY)
    sent0 = page.evaluate("teledemo.sent")
    page.mouse.down()
    took = run_for(seconds, Progress(label, seconds, "s"), tick)
    page.mouse.up()
    page.evaluate(STOP_SWAY)
    return took, page.evaluate("teledemo.sent") - sent0


def open_phone(browser: Browser, url: str) -> Page:
    """A phone page, paused, its pointer over #hold."""
    page = open_page(browser, url, PHONE)
    page.evaluate("teledemo.pause = true")
    box = page.locator("#hold").bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    return page


def phone_phases(
    rig: Rig, bare: BareServer, browser: Browser, seconds: float, pairs: int
) -> tuple[dict, dict]:
    """Windows of the phone page held and swaying, by turns on the web process (its events
    to the samples, the input states and the commands they became) and on the bare
    server (its events to its Zenoh put); the other page idle. Ours's figures, the
    baseline's, and each window's p99 (ms) of both."""
    ours_page = open_phone(browser, rig.url("/phone"))
    bare_page = open_phone(browser, bare.url("/phone"))
    bare_got: collections.deque[tuple[int, bytes]] = collections.deque()
    bare_sub = rig.bus.session.declare_subscriber(
        bare.phone_key, lambda s: bare_got.append((time.time_ns(), s.payload.to_bytes()))
    )
    messages: list = []
    bare_held: list[tuple[int, int, int]] = []  # (received, event, put)
    took = {"ours": 0.0, "baseline": 0.0}
    sent = {"ours": 0, "baseline": 0}

    def ours() -> float:
        rig.pump()
        rig.messages.clear()  # released until now: every nonzero stamp from here is ours
        secs, n = hold_phone(ours_page, seconds, "bench web: phone page held, ours", rig.pump)
        took["ours"] += secs
        sent["ours"] += n
        window, rig.messages = rig.messages, []
        messages.extend(window)
        commands = first_by_stamp(window, RobotCommand, lambda m: m.input_stamp_ns)
        return p99_ms([m.stamp_ns - m.input_stamp_ns for _, m in commands])

    def baseline() -> float:
        bare_got.clear()
        label = "bench web: phone page held, bare WebSocket"
        secs, n = hold_phone(bare_page, seconds, label, rig.pump)
        took["baseline"] += secs
        sent["baseline"] += n
        rig.messages.clear()
        window = []
        while bare_got:
            recv_ns, payload = bare_got.popleft()
            event_ns, put_ns, held = msgpack.unpackb(payload)
            if held:
                window.append((recv_ns, event_ns, put_ns))
        bare_held.extend(window)
        return p99_ms([put - event for _, event, put in window])

    try:
        ours_p99, bare_p99 = interleaved(ours, baseline, pairs)
    finally:
        bare_sub.undeclare()
        ours_page.context.close()
        bare_page.context.close()
    samples = first_by_stamp(messages, PhoneSample, lambda m: m.stamp_ns if m.held else 0)
    states = first_by_stamp(messages, InputState, lambda m: m.stamp_ns)
    commands = first_by_stamp(messages, RobotCommand, lambda m: m.input_stamp_ns)
    applied = first_by_stamp(messages, RobotState, lambda m: m.command_input_stamp_ns)
    last = samples[-1][1] if samples else None
    phone = {
        "seconds": took["ours"],
        "page_messages_sent": sent["ours"],
        "held_samples": len(samples),
        "page_clock_offset_ms": last.clock_offset_ns / 1e6 if last else None,
        "page_clock_rtt_ms": last.clock_rtt_ns / 1e6 if last else None,
        "event_to_web_process": percentiles([m.received_ns - m.stamp_ns for _, m in samples]),
        "web_process_to_phone_sample_received": percentiles(
            [r - m.received_ns for r, m in samples]
        ),
        "event_to_phone_sample_received": percentiles([r - m.stamp_ns for r, m in samples]),
        "event_to_input_state_received": percentiles([r - m.stamp_ns for r, m in states]),
        "event_to_command_stamp": percentiles([m.stamp_ns - m.input_stamp_ns for _, m in commands]),
        "event_to_command_received": percentiles([r - m.input_stamp_ns for r, m in commands]),
        # The driver's own receipt (a SCHED_FIFO thread), which the bench's normal-priority
        # subscriber above measures late when the machine is busy.
        "event_to_command_received_by_driver": percentiles(
            [m.command_recv_ns - m.command_input_stamp_ns for _, m in applied]
        ),
        "window_p99_ms": ours_p99,
    }
    phone_baseline = {
        "seconds": took["baseline"],
        "page_messages_sent": sent["baseline"],
        "held_samples": len(bare_held),
        "event_to_put": percentiles([put - event for _, event, put in bare_held]),
        "event_to_put_received": percentiles([recv - event for recv, event, _ in bare_held]),
        "window_p99_ms": bare_p99,
    }
    return phone, phone_baseline


def frames_figures(frames: list, received: dict, took: float, cameras: list[str]) -> dict:
    """A page's drawn frames ([camera, seq, stamp, shown]) from their stamp, and from the
    bench's receipt of the same frame on the bus (`received`: (camera, seq): (stamp,
    receipt))."""
    shown = {c: [int(s - t) for cam, _seq, t, s in frames if cam == c] for c in cameras}
    bus_to_shown = {
        c: [
            int(s - received[cam, seq][1])
            for cam, seq, _t, s in frames
            if cam == c and (cam, seq) in received
        ]
        for c in cameras
    }
    return {
        "seconds": took,
        "bus_received_to_shown": {c: percentiles(v) for c, v in bus_to_shown.items()},
        "frame_to_shown": {c: percentiles(v) for c, v in shown.items()},
        "frame_to_shown_all": percentiles([v for vs in shown.values() for v in vs]),
        "shown_fps": {c: len(v) / took for c, v in shown.items()},
    }


def frames_phases(
    rig: Rig, bare: BareServer, browser: Browser, seconds: float, pairs: int
) -> tuple[dict, dict]:
    """Windows of one console, by turns with a bare page drawing the same cameras through
    the bare server, each opened for its window and closed after it: each camera's frames
    from their stamp to the bus and to the page; and from the bus to the page, the same
    frame (the server, its socket and the page). Ours's figures, the baseline's."""
    names = [topics.camera_topic(c) for c in rig.cameras]
    cams = SubMaster(rig.bus, [], queued=names, queue_size=1024)
    received: dict[tuple[str, int], tuple[int, int]] = {}  # (camera, seq): (stamp, receipt)
    jpeg_bytes: dict[str, list[int]] = {c: [] for c in rig.cameras}
    drawn: dict[str, list] = {"ours": [], "baseline": []}
    took = {"ours": 0.0, "baseline": 0.0}
    extensions: list[str] = []

    def tick() -> None:
        cams.update(timeout=0.05)
        for _topic, recv_ns, msg in cams.drain():
            if isinstance(msg, CameraFrame):
                received[(msg.camera, msg.seq)] = (msg.stamp_ns, recv_ns)
                jpeg_bytes[msg.camera].append(len(msg.jpeg))

    def window(which: str, url: str, label: str) -> float:
        page = open_page(browser, url, CONSOLE)
        try:
            page.wait_for_function(SHOWN_ALL, arg=rig.cameras, timeout=30_000)
            page.evaluate("teledemo.frames.length = 0")
            cams.update()
            cams.drain()
            took[which] += run_for(seconds, Progress(label, seconds, "s"), tick)
            frames = page.evaluate("teledemo.frames")
            if which == "ours":
                extensions[:] = [page.evaluate("teledemo.socket.extensions")]
        finally:
            page.context.close()
        drawn[which].extend(frames)
        return p99_ms([int(s - t) for _cam, _seq, t, s in frames])

    try:
        ours_p99, bare_p99 = interleaved(
            lambda: window("ours", rig.url("/"), "bench web: one console, ours"),
            lambda: window("baseline", bare.url("/frames"), "bench web: one bare page"),
            pairs,
        )
    finally:
        cams.close()
    frames = frames_figures(drawn["ours"], received, took["ours"], rig.cameras)
    on_bus = {c: [r - t for (cam, _), (t, r) in received.items() if cam == c] for c in rig.cameras}
    frames["frame_to_bus_received"] = {c: percentiles(v) for c, v in on_bus.items()}
    frames["socket_extensions"] = extensions[0] if extensions else None
    frames["jpeg_bytes_mean"] = {c: sum(v) / len(v) if v else None for c, v in jpeg_bytes.items()}
    frames["window_p99_ms"] = ours_p99
    frames_baseline = frames_figures(drawn["baseline"], received, took["baseline"], rig.cameras)
    frames_baseline["window_p99_ms"] = bare_p99
    return frames, frames_baseline


def cpu_phases(rig: Rig, browser: Browser, seconds: float) -> dict:
    """The web process's CPU with 0, 1 and 3 consoles open, and what each console drew."""
    beat = rig.heartbeat("web")
    proc = psutil.Process(beat.pid)
    pages: list = []
    out = {}
    try:
        for n in CLIENTS:
            while len(pages) < n:
                pages.append(open_page(browser, rig.url("/"), CONSOLE))
            rig.wait(lambda n=n: rig.web_status().clients == n, 30, f"{n} pages on the web")
            for page in pages:
                page.wait_for_function(SHOWN_ALL, arg=rig.cameras, timeout=30_000)
                page.evaluate("teledemo.frames.length = 0")
            psutil.cpu_percent()  # the machine's busy share is measured from here
            before, wall = proc.cpu_times(), time.monotonic()
            label = f"bench web: CPU, {n} console{'s' if n != 1 else ''}"
            run_for(seconds, Progress(label, seconds, "s"), rig.pump)
            after, took = proc.cpu_times(), time.monotonic() - wall
            busy = psutil.cpu_percent()
            rig.messages.clear()  # only the phone phase reads them
            counts = [page.evaluate("teledemo.frames.map((f) => f[0])") for page in pages]
            cpu = 100.0 * (after.user + after.system - before.user - before.system) / took
            out[str(n)] = {
                "seconds": took,
                "cpu_percent": cpu,
                "machine_busy_percent": busy,
                "shown_fps": [{c: shown.count(c) / took for c in rig.cameras} for shown in counts],
            }
    finally:
        for page in pages:
            page.context.close()
    if rig.heartbeat("web").pid != beat.pid:
        raise BenchError("the web process restarted during the CPU phases", code=1)
    base = out["0"]["cpu_percent"]
    for n in CLIENTS[1:]:
        got = out[str(n)]
        extra = got["cpu_percent"] - base
        got["cpu_percent_per_client"] = extra / n
        # A console that cannot keep up asks for fewer frames: the cost of one says more,
        # and so does a console's share at every frame the cameras make.
        fps = sum(sum(shown.values()) for shown in got["shown_fps"])
        per_frame = 10.0 * extra / fps if fps else None
        got["cpu_ms_per_frame_shown"] = per_frame
        got["cpu_percent_per_client_at_camera_rate"] = (
            per_frame * sum(rig.camera_hz.values()) / 10.0 if per_frame is not None else None
        )
    return out


def goals(result: dict) -> dict[str, dict]:
    """Each goal's measured figure and whether it is met (a missing figure is not)."""
    cpu = result["cpu"]
    measured = {
        "event_to_command_p99_ms": result["phone"]["event_to_command_stamp"].get("p99_ms"),
        "frame_to_screen_p99_ms": result["frames"]["frame_to_shown_all"].get("p99_ms"),
        "cpu_percent_per_client": max(cpu[str(n)]["cpu_percent_per_client"] for n in CLIENTS[1:]),
    }
    return {
        k: {"limit": GOALS[k], "measured": v, "met": v is not None and v <= GOALS[k]}
        for k, v in measured.items()
    }


def headlines(result: dict) -> list[Headline]:
    """The two headline figures, each against its bare baseline from the same windows'
    turns: p99 over all of ours's windows against p99 over all of the baseline's."""
    return [
        Headline(
            "phone event -> robot command p99",
            result["phone"]["event_to_command_stamp"].get("p99_ms"),
            result["phone_baseline"]["event_to_put"].get("p99_ms"),
            "the phone page over a bare WebSocket (same TLS) to a bare Zenoh put",
            "<= 2",
            unit="ms",
        ),
        Headline(
            "camera frame -> drawn on screen p99",
            result["frames"]["frame_to_shown_all"].get("p99_ms"),
            result["frames_baseline"]["frame_to_shown_all"].get("p99_ms"),
            "a bare page drawing the same JPEGs over a bare WebSocket (same TLS)",
            "<= 1.5",
            unit="ms",
        ),
    ]


def fmt(value: float | int | None) -> str:
    if value is None:
        return "-"
    return f"{value:.2f}" if isinstance(value, float) else str(value)


def fmt_kb(sizes: dict[str, float | None]) -> str:
    return ", ".join(f"{c} {v / 1000:.0f} kB" if v else f"{c} -" for c, v in sizes.items())


def print_report(result: dict) -> None:
    phone, frames, cpu = result["phone"], result["frames"], result["cpu"]
    rows = [
        ("phone event -> read by the web process", phone["event_to_web_process"]),
        ("read by the web process -> phone/sample", phone["web_process_to_phone_sample_received"]),
        ("phone event -> phone/sample received", phone["event_to_phone_sample_received"]),
        ("phone event -> input state received", phone["event_to_input_state_received"]),
        ("phone event -> robot command sent", phone["event_to_command_stamp"]),
        ("phone event -> robot command received", phone["event_to_command_received"]),
        ("phone event -> command at the driver", phone["event_to_command_received_by_driver"]),
        ("baseline: phone event -> bare Zenoh put", result["phone_baseline"]["event_to_put"]),
        (
            "baseline: phone event -> put received",
            result["phone_baseline"]["event_to_put_received"],
        ),
    ]
    for cam in frames["frame_to_shown"]:
        rows.append((f"{cam} frame -> received on the bus", frames["frame_to_bus_received"][cam]))
        rows.append((f"{cam} frame received -> shown", frames["bus_received_to_shown"][cam]))
        rows.append((f"{cam} frame -> shown on the console", frames["frame_to_shown"][cam]))
        bare = result["frames_baseline"]
        rows.append(
            (f"baseline: {cam} frame received -> shown", bare["bus_received_to_shown"][cam])
        )
        rows.append((f"baseline: {cam} frame -> shown on a bare page", bare["frame_to_shown"][cam]))
    print(f"web process on the default rig, Chromium on loopback (load average at start "
          f"{result['load_average_at_start']:.1f}); latencies in ms:")  # fmt: skip
    print(f"  {'figure':<44}{'p50':>8}{'p99':>8}{'max':>8}{'n':>7}")
    for name, p in rows:
        print(f"  {name:<44}{fmt(p.get('p50_ms')):>8}{fmt(p.get('p99_ms')):>8}"
              f"{fmt(p.get('max_ms')):>8}{p['n']:>7}")  # fmt: skip
    print(f"  page clock offset {fmt(phone['page_clock_offset_ms'])} ms, measured within "
          f"+-{fmt((phone['page_clock_rtt_ms'] or 0) / 2)} ms; {phone['held_samples']} held "
          f"samples of {phone['page_messages_sent']} the page sent")  # fmt: skip
    print("  one console drew " + ", ".join(
        f"{c} {v:.1f} fps" for c, v in frames["shown_fps"].items())
        + f"; JPEGs of {fmt_kb(frames['jpeg_bytes_mean'])}; its socket's extensions: "
        f"{frames['socket_extensions'] or 'none'}")  # fmt: skip
    print("web process CPU (% of one core) by consoles open, and what each console drew:")
    print(f"  {'consoles':<10}{'CPU %':>8}{'per console':>13}{'ms a frame':>12}"
          f"{'at camera rate':>16}{'machine busy %':>16}  fps drawn per console")  # fmt: skip
    for n in CLIENTS:
        got = cpu[str(n)]
        drawn = "; ".join("/".join(f"{v:.1f}" for v in fps.values()) for fps in got["shown_fps"])
        print(f"  {n:<10}{got['cpu_percent']:>8.1f}{fmt(got.get('cpu_percent_per_client')):>13}"
              f"{fmt(got.get('cpu_ms_per_frame_shown')):>12}"
              f"{fmt(got.get('cpu_percent_per_client_at_camera_rate')):>16}"
              f"{got['machine_busy_percent']:>16.0f}  {drawn or '-'}")  # fmt: skip
    print(f"  (fps as {'/'.join(frames['shown_fps'])}; per console: over the 0-console CPU; "
          "at camera rate: per console, were it drawn every frame)")  # fmt: skip
    at_rate = [cpu[str(n)]["cpu_percent_per_client_at_camera_rate"] for n in CLIENTS[1:]]
    for key, goal in result["goals"].items():
        note = ""
        if key == "cpu_percent_per_client" and None not in at_rate:
            note = f" (at the cameras' rate {max(at_rate):.2f})"
        print(f"goal {key} <= {goal['limit']:g}: {fmt(goal['measured'])}, "
              f"{'met' if goal['met'] else 'NOT met'}{note}")  # fmt: skip


def run(args: argparse.Namespace) -> tuple[int, dict]:
    """The three phases on one rig and one browser; exit code 1 if a figure is missing."""
    if not 2 <= args.seconds <= 60:
        raise BenchError("--seconds must be 2 to 60")  # a console keeps its last 5000 frames
    if args.pairs < 1:
        raise BenchError("--pairs must be at least 1")
    if not Path(args.browser).exists():
        raise BenchError(f"{args.browser} is missing: apt-get install chromium")
    from playwright.sync_api import Error as PlaywrightError
    from playwright.sync_api import sync_playwright

    data = Path(args.data or tempfile.mkdtemp(prefix="teledemo-bench-web-"))
    data.mkdir(parents=True, exist_ok=True)
    result: dict = {"data": str(data), "load_average_at_start": os.getloadavg()[0]}
    rig = Rig(args, data)
    bare = None
    try:
        rig.come_up()
        bare = BareServer(rig)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=args.browser)
            phases = phone_phases(rig, bare, browser, args.seconds, args.pairs)
            result["phone"], result["phone_baseline"] = phases
            phases = frames_phases(rig, bare, browser, args.seconds, args.pairs)
            result["frames"], result["frames_baseline"] = phases
            result["cpu"] = cpu_phases(rig, browser, args.seconds)
            browser.close()
    except PlaywrightError as exc:
        raise BenchError(f"the browser: {exc}; the rig's log: {rig.log_path}", code=1) from exc
    finally:
        if bare is not None:
            bare.close()
        rig.close()
    result["goals"] = goals(result)
    print_report(result)
    result["headlines"] = headlines(result)
    missing = not (result["phone"]["event_to_command_received"]["n"]
                   and result["frames"]["frame_to_shown_all"]["n"])  # fmt: skip
    return (1 if missing else 0), result
