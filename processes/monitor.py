"""monitor: a live view of the rig: per-topic rate, latency and drops, every process's
state, the recording and the free disk; on a terminal also the operator's episode keys;
and a Foxglove WebSocket server that bridges the rig's topics as they happen.

On a terminal (stdout a TTY) it draws a dashboard (rich) that redraws in place, with what
needs the operator (a camera below its rate, a stale stream, a stalled or dead process, a
nearly full disk) in bold red; with stdin a TTY too, keys start, stop, label and discard
episodes with the same requests as `teledemo episode` (see KEYS), and show each reply.
Under the supervisor
(no TTY) it prints the same figures as plain text every `log_interval_s`.

Rates are measured over the last view interval against launch.yaml's (the logger's
`expected_rates`); latency is receive time minus the message's `stamp_ns` (its capture
time at the source; across machines this includes their clock offset); drops are gaps in
each publisher's seq.

The Foxglove server (foxglove-sdk, `ws://HOST:8765` by default on 127.0.0.1) sends every
topic in the same Foxglove schemas the logger writes (schemas/recorded.py), so Foxglove
connected to it shows the rig live with the shipped layout.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import logging
import math
import os
import re
import select
import sys
import termios
import time
import tty
from typing import Any

from rich import box
from rich.console import Console, Group
from rich.live import Live
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from teledemo.common import node as node_lib
from teledemo.common.bus import Bus, Liveliness, SubMaster
from teledemo.common.codec import Message
from teledemo.common.config import LaunchConfig, expected_rates
from teledemo.common.episode_client import EpisodeClient, NoAnswer, describe
from teledemo.schemas import (
    EpisodeReply,
    EpisodeStatus,
    Heartbeat,
    LogEntry,
    recorded,
    topics,
)

KEYS = (
    ("s", "start"),
    ("e", "stop: success"),
    ("f", "stop: failure"),
    ("l", "label success/failure"),
    ("d", "discard (press twice)"),
    ("t", "task text"),
    ("r", "reset scene"),
    ("q", "quit"),
)
"""The dashboard's keys, in the order its help line shows them."""
GIB = 1 << 30
LATENCY_ALPHA = 0.2
"""Weight of each new message in a topic's smoothed latency (about the last 5 messages)."""
HIDDEN_PREFIXES = ("heartbeat/", "log/")
"""Topics the dashboard's topic table leaves out: the process table shows heartbeats,
the events list shows warnings from the logs."""


@dataclasses.dataclass
class MonitorConfig:
    """Live terminal view of topic rates, drops and the episode state."""

    interval_s: float = 1.0
    """Redraw interval of the dashboard (and the window its rates are measured over)."""
    log_interval_s: float = 10.0
    """Print interval when stdout is not a terminal."""
    stale_s: float = 2.0
    """A stream (or heartbeat) older than this is stale (a process: STALLED)."""
    rate_warn_ratio: float = 0.9
    """A camera or the robot state below this share of its expected rate is flagged."""
    latency_warn_ms: float = 200.0
    """A stream whose smoothed latency (stamp to receive) is above this is flagged."""
    disk_warn_bytes: int = GIB
    """Flag the logger's disk below this many free bytes ..."""
    disk_warn_ratio: float = 0.05
    """... or below this share of its size free (0 turns that test off)."""
    answer_timeout_s: float = 3.0
    """How long a key's request waits for the logger's answer before it is reported lost."""
    foxglove_port: int = 8765
    """Port of the live Foxglove WebSocket server; 0 turns it off."""
    foxglove_host: str = "127.0.0.1"
    """Where it listens: 127.0.0.1 is this machine only; 0.0.0.0 opens it to the LAN."""


CONFIG_CLASS = MonitorConfig


class FoxgloveBridge:
    """Forwards bus messages to Foxglove's live server, in the logger's Foxglove schemas."""

    def __init__(self, host: str, port: int, name: str):
        import foxglove

        self._foxglove = foxglove
        self.server = foxglove.start_server(name=name, host=host, port=port)
        self.channels: dict[str, object] = {}
        self.by_topic: dict[str, list] = {}  # bus topic -> its Foxglove channels

    def forward(self, topic: str, recv_ns: int, msg: Message) -> None:
        known = self.by_topic.get(topic)
        if known and not any(ch.has_sinks() for ch in known):
            return  # nobody subscribed: skip the conversion (a camera frame costs most)
        out = self.by_topic.setdefault(topic, [])
        for rec in recorded.records(topic, msg):
            channel = self.channels.get(rec.topic)
            if channel is None:
                channel = self._foxglove.Channel(
                    rec.topic, schema=rec.schema, message_encoding=rec.message_encoding
                )
                self.channels[rec.topic] = channel
            if channel not in out:
                out.append(channel)
            channel.log(rec.data, log_time=recv_ns)

    def close(self) -> None:
        self.server.stop()


class Presence:
    """Which processes hold a liveliness token (on any machine), and their comings and
    goings."""

    def __init__(self, bus: Bus):
        self.tokens = Liveliness(bus, topics.ALIVE_ALL)

    def snapshot(self) -> dict[tuple[str, str], bool]:
        return {
            key: up
            for topic, up in self.tokens.alive().items()
            if (key := topics.parse_alive(topic))
        }

    def take_events(self) -> list[str]:
        """Comings and goings since the last call: logged at once, not with the table."""
        events = []
        for topic, up, was in self.tokens.take_changes():
            key = topics.parse_alive(topic)
            if key is None:
                continue
            if up and was is False:
                events.append(f"process {key[1]} on {key[0]} is back")
            elif not up:
                events.append(f"process {key[1]} on {key[0]} died (its liveliness token is gone)")
        return events

    def close(self) -> None:
        self.tokens.close()


@dataclasses.dataclass
class TopicRow:
    topic: str
    rate_hz: float
    expected_hz: float | None
    latency_ms: float | None
    dropped: int
    new_drops: int
    """Dropped since the previous view."""
    invalid: int
    age_s: float
    problem: str = ""
    """Why this stream needs the operator ("below rate", "stale", ...), or empty."""


@dataclasses.dataclass
class ProcessRow:
    process: str
    machine: str
    state: str
    """alive, STALLED (token held, no heartbeat for stale_s), DIED or "not seen"."""
    hb_age_s: float | None = None
    cpu_percent: float | None = None
    rss_bytes: int | None = None
    loop_hz: float | None = None


@dataclasses.dataclass
class Snapshot:
    """Everything one view shows, measured once for both the dashboard and the log text."""

    status: EpisodeStatus | None
    """The logger's latest status, if fresh (within stale_s)."""
    status_recv_ns: int
    topics: list[TopicRow]
    processes: list[ProcessRow]
    warnings: list[str]


def fmt_bytes(n: float) -> str:
    for unit, size in (("TiB", 1 << 40), ("GiB", GIB), ("MiB", 1 << 20)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n / 1024:.0f} KiB"


def _percent(part: float, whole: float) -> str:
    share = 100 * part / whole
    return f"{share:.0f}%" if share >= 10 else f"{share:.1f}%"


def disk_problem(status: EpisodeStatus, cfg: MonitorConfig) -> str:
    """Why the logger's disk needs the operator (nearly full), or empty."""
    free, total = status.disk_free_bytes, status.disk_total_bytes
    if free < 0:
        return ""
    low_ratio = total > 0 and free < cfg.disk_warn_ratio * total
    if free < cfg.disk_warn_bytes or low_ratio:
        share = f" ({_percent(free, total)})" if total > 0 else ""
        return f"disk nearly full: {fmt_bytes(free)} free{share} where the logger writes"
    return ""


def recording_line(status: EpisodeStatus | None, status_recv_ns: int = 0) -> str:
    """RECORDING episode N (duration) task, or the logger's state."""
    if status is None:
        return "logger not seen"
    if status.state == "recording":
        duration = status.duration_s
        if status_recv_ns:  # the status comes once a second: count on from it
            duration += max(0.0, (time.time_ns() - status_recv_ns) / 1e9)
        return f"RECORDING episode {status.episode_index} ({duration:.1f} s) {status.task}"
    return f"logger {status.state}"


def disk_line(status: EpisodeStatus | None) -> str:
    if status is None or status.disk_free_bytes < 0:
        return "disk: unknown"
    total = status.disk_total_bytes
    share = f" ({_percent(status.disk_free_bytes, total)})" if total > 0 else ""
    of = f" of {fmt_bytes(total)}" if total > 0 else ""
    return f"disk: {fmt_bytes(status.disk_free_bytes)} free{of}{share}"


class Watch:
    """What the monitor measures between two views: rates over the interval, smoothed
    latency per topic, drops since the last view; and what of that needs the operator."""

    def __init__(self, launch: LaunchConfig, cfg: MonitorConfig):
        self.cfg = cfg
        self.expected = expected_rates(launch)
        self.declared = [spec.name for spec in launch.processes]
        self.latency_ms: dict[str, float] = {}
        self._counts: dict[str, int] = {}
        self._drops: dict[str, int] = {}
        self._t = self._started = time.monotonic()

    def observe(self, topic: str, recv_ns: int, msg: Message) -> None:
        """One message as received: its stamp-to-receive latency goes into the average."""
        if not msg.stamp_ns:
            return
        latency = (recv_ns - msg.stamp_ns) / 1e6
        prev = self.latency_ms.get(topic)
        self.latency_ms[topic] = (
            latency if prev is None else prev + LATENCY_ALPHA * (latency - prev)
        )

    def snapshot(self, sm: SubMaster, alive: dict[tuple[str, str], bool]) -> Snapshot:
        """Measure one view and start the next interval."""
        cfg = self.cfg
        now = time.monotonic()
        dt = max(now - self._t, 1e-6)
        settled = now - self._started >= cfg.stale_s  # no warnings while still connecting
        rows, warnings = [], []
        for topic in sorted(set(sm.stats) | set(self.expected)):
            st = sm.stats.get(topic)
            received = st.received if st else 0
            dropped = st.dropped + st.overflow if st else 0
            expected = self.expected.get(topic)
            row = TopicRow(
                topic=topic,
                rate_hz=(received - self._counts.get(topic, 0)) / dt,
                expected_hz=expected,
                latency_ms=self.latency_ms.get(topic),
                dropped=dropped,
                new_drops=dropped - self._drops.get(topic, 0),
                invalid=st.invalid if st else 0,
                age_s=sm.age_s(topic),
            )
            if expected and settled:
                if row.age_s > cfg.stale_s:
                    row.problem = "no messages" if not st else "STALE"
                    warnings.append(
                        f"{topic}: no messages yet"
                        if not st
                        else f"{topic}: STALE, nothing for {row.age_s:.1f} s"
                    )
                elif row.rate_hz < cfg.rate_warn_ratio * expected:
                    row.problem = "SLOW"
                    warnings.append(f"{topic}: {row.rate_hz:.1f} Hz, expected {expected:g} Hz")
                elif row.latency_ms is not None and row.latency_ms > cfg.latency_warn_ms:
                    row.problem = "LATE"
                    warnings.append(f"{topic}: latency {row.latency_ms:.0f} ms")
            rows.append(row)
            self._counts[topic] = received
            self._drops[topic] = dropped
        self._t = now
        processes = self.processes(sm, alive)
        for p in processes:
            if p.state in ("STALLED", "DIED"):
                warnings.append(f"process {p.process} on {p.machine}: {p.state}")
        status = sm[topics.EPISODE_STATUS]
        fresh = isinstance(status, EpisodeStatus) and sm.fresh(topics.EPISODE_STATUS, cfg.stale_s)
        if fresh and (problem := disk_problem(status, cfg)):
            warnings.append(problem)
        if fresh and status.state == "error" and status.message:
            warnings.append(f"logger: {status.message}")
        return Snapshot(
            status=status if fresh else None,
            status_recv_ns=sm.recv_ns.get(topics.EPISODE_STATUS, 0),
            topics=rows,
            processes=processes,
            warnings=warnings,
        )

    def processes(self, sm: SubMaster, alive: dict[tuple[str, str], bool]) -> list[ProcessRow]:
        """alive, STALLED (token held, no heartbeat for stale_s: hung or stopped), DIED;
        a process of launch.yaml that never appeared is "not seen"."""
        rows = []
        for (machine, process), up in sorted(alive.items(), key=lambda kv: kv[0][::-1]):
            hb = sm[topics.heartbeat_topic(process)]
            age = sm.age_s(topics.heartbeat_topic(process))
            if process == topics.AGENT:  # an agent has no loop to stall: its token says it
                state = "alive" if up else "DIED"
            else:
                state = "alive" if up and age <= self.cfg.stale_s else "STALLED" if up else "DIED"
            row = ProcessRow(process, machine, state)
            if isinstance(hb, Heartbeat):
                row.hb_age_s, row.cpu_percent = age, hb.cpu_percent
                row.rss_bytes = hb.rss_bytes
                row.loop_hz = hb.loop_hz or None  # 0: no fixed-rate loop
            rows.append(row)
        seen = {process for _machine, process in alive}
        rows += [ProcessRow(name, "-", "not seen") for name in self.declared if name not in seen]
        return rows


def _num(value: float | None, fmt: str, width: int) -> str:
    return f"{'-':>{width}}" if value is None or math.isinf(value) else f"{value:>{width}{fmt}}"


def render(snap: Snapshot) -> str:
    """The plain-text view, for logs (no TTY)."""
    head = recording_line(snap.status, snap.status_recv_ns)
    lines = [
        f"{head} | {disk_line(snap.status)}",
        f"{'topic':<24}{'rate Hz':>9}{'dropped':>9}{'invalid':>9}{'age s':>8}{'lat ms':>8}{'expect':>8}",
    ]
    for row in snap.topics:
        lines.append(
            f"{row.topic:<24}{row.rate_hz:>9.1f}{row.dropped:>9}{row.invalid:>9}"
            f"{_num(row.age_s, '.1f', 8)}{_num(row.latency_ms, '.1f', 8)}"
            f"{_num(row.expected_hz, 'g', 8)}{'  ' + row.problem if row.problem else ''}"
        )
    lines.append(
        f"{'process':<16}{'machine':<14}{'state':<9}{'hb age s':>9}{'cpu %':>7}{'rss MB':>8}{'loop Hz':>9}"
    )
    for p in snap.processes:
        mem = None if p.rss_bytes is None else p.rss_bytes / 1e6
        lines.append(
            f"{p.process:<16}{p.machine:<14}{p.state:<9}{_num(p.hb_age_s, '.1f', 9)}"
            f"{_num(p.cpu_percent, '.0f', 7)}{_num(mem, '.0f', 8)}{_num(p.loop_hz, '.1f', 9)}"
        )
    lines += [f"WARNING {w}" for w in snap.warnings]
    return "\n".join(lines)


class EventLog(logging.Handler):
    """Keeps this process's recent log lines for the dashboard, which owns the screen."""

    def __init__(self, events: collections.deque):
        super().__init__(logging.INFO)
        self.events = events

    def emit(self, record: logging.LogRecord) -> None:
        self.events.append((record.levelno, record.getMessage()))


_ESCAPE_SEQUENCE = re.compile(r"\x1b(\[[0-9;?]*[ -/]*[@-~]|O.)")


class Dashboard:
    """The terminal view (rich.live, full screen) and the operator's keys (stdin in
    cbreak mode, read without blocking from the monitor's loop)."""

    def __init__(
        self, node: node_lib.Node, cfg: MonitorConfig, task: str = "", keys: bool | None = None
    ):
        self.node = node
        self.cfg = cfg
        self.console = Console()
        self.keys_on = _isatty(sys.stdin) if keys is None else keys
        self.episodes = EpisodeClient(node.bus)
        self.task = task
        self.editing: str | None = None
        """The task text being typed (after `t`), or None."""
        self.answer: tuple[str, str] = ("", "")
        """The last answer to a key (text, rich style)."""
        self.label_next = True
        self.discard_until = 0.0
        self.events: collections.deque = collections.deque(maxlen=6)
        self.snapshot: Snapshot | None = None
        self._saved_tty: list | None = None
        self._live: Any = None
        self._muted: list[logging.Handler] = []
        self._event_log = EventLog(self.events)

    def __enter__(self) -> Dashboard:
        root = logging.getLogger()
        # Log lines written to the terminal would tear the screen: show them as events.
        self._muted = [
            h
            for h in root.handlers
            if isinstance(h, logging.StreamHandler) and _isatty(getattr(h, "stream", None))
        ]
        for h in self._muted:
            root.removeHandler(h)
        root.addHandler(self._event_log)
        if self.keys_on:
            fd = sys.stdin.fileno()
            self._saved_tty = termios.tcgetattr(fd)
            tty.setcbreak(fd)  # keys one by one, not echoed; Ctrl-C still stops us
        self._live = Live(
            self.render(), console=self.console, screen=True, auto_refresh=False,
            redirect_stdout=False, redirect_stderr=False,
        )  # fmt: skip
        self._live.__enter__()
        return self

    def __exit__(self, *_exc: object) -> None:
        try:
            if self._live is not None:
                self._live.__exit__(None, None, None)
        finally:
            if self._saved_tty is not None:
                termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, self._saved_tty)
            root = logging.getLogger()
            root.removeHandler(self._event_log)
            for h in self._muted:
                root.addHandler(h)

    # -- what arrives and what is pressed --------------------------------------------

    def on_message(self, topic: str, msg: Message) -> bool:
        """Take what the logger saved or lost and the rig's warnings; True if the view
        changed. (Replies to the keys come in poll().)"""
        if isinstance(msg, EpisodeStatus) and topic == topics.EPISODE_STATUS:
            if msg.state == "saved":
                text = f"saved: episode {msg.episode_index} -> {msg.path} "
                self.answer = (text + f"(finalized in {msg.finalize_ms:.0f} ms)", "bold green")
                return True
            if msg.state == "error":
                self.answer = (f"error: {msg.message}", "bold red")
                return True
            return False  # the recording panel shows the rest
        if (
            isinstance(msg, LogEntry)
            and msg.level >= logging.WARNING
            and msg.name != self.node.name
        ):
            self.events.append((msg.level, f"{msg.name}: {msg.message}"))
            return True
        return False

    def poll(self) -> bool:
        """Read what was typed and the replies to earlier keys (never waits); True if the
        view changed."""
        changed = False
        for _request, reply in self.episodes.replies():
            self.answer = reply_line(reply)
            changed = True
        if not self.keys_on:
            return changed
        fd = sys.stdin.fileno()
        while select.select([fd], [], [], 0)[0]:
            data = os.read(fd, 256).decode(errors="ignore")
            if not data:  # the terminal is gone
                self.keys_on = False
                break
            if self.editing is None:  # arrows and function keys (End is ESC [ F) are no keys
                data = _ESCAPE_SEQUENCE.sub("", data)
            for ch in data:
                self.key(ch)
            changed = True
        return changed

    def key(self, ch: str) -> None:
        """One key press: an episode request, a step of typing the task, or quit."""
        if self.editing is not None:
            if ch in "\r\n":
                self.task, self.editing = self.editing.strip(), None
                self.answer = (f"task for the next episode: {self.task_text()}", "bold")
            elif ch == "\x1b":
                self.editing = None
                self.answer = ("task unchanged", "")
            elif ch in "\x7f\b":
                self.editing = self.editing[:-1]
            elif ch.isprintable():
                self.editing += ch
            return
        ch = ch.lower()
        if ch == "q":
            self.node.running = False
        elif ch == "t":
            self.editing = self.task
        elif ch == "s":
            self.label_next = True
            self.request("start", task=self.task)
        elif ch == "e":
            self.request("stop", success=True)
        elif ch == "f":
            self.request("stop", success=False)
        elif ch == "l":
            self.request("label", success=self.label_next)
            self.label_next = not self.label_next
        elif ch == "d":
            if time.monotonic() < self.discard_until:
                self.discard_until = 0.0
                self.request("discard")
            else:
                self.discard_until = time.monotonic() + 3.0
                self.answer = ("press d again within 3 s to discard the episode", "bold yellow")
        elif ch == "r":
            self.episodes.send_reset(timeout_s=self.cfg.answer_timeout_s)
            self.answer = ("reset: sent, waiting for the answer", "yellow")

    def request(self, action: str, task: str = "", success: bool | None = None) -> None:
        """Send an episode request the way `teledemo episode` does; its reply is shown
        when it comes (poll())."""
        self.episodes.send(action, task=task, success=success,
                           timeout_s=self.cfg.answer_timeout_s)  # fmt: skip
        label = "" if success is None else " (success)" if success else " (failure)"
        self.answer = (f"{action}{label}: sent, waiting for the answer", "yellow")

    def task_text(self) -> str:
        return self.task or f"{self.node.launch.rig.task} (rig default)"

    # -- drawing ----------------------------------------------------------------------

    def show(self, snapshot: Snapshot | None = None) -> None:
        if snapshot is not None:
            self.snapshot = snapshot
        if self._live is not None:
            self._live.update(self.render(), refresh=True)

    def render(self) -> Group:
        rig = self.node.launch.rig
        snap = self.snapshot
        header = Text.assemble(
            ("teledemo monitor", "bold"),
            f"  rig {rig.name}  prefix {rig.prefix}  {time.strftime('%H:%M:%S')}",
        )
        if snap is None:
            return Group(header, Text("connecting ..."), self.help())
        status = snap.status
        rec = recording_line(status, snap.status_recv_ns)
        rec_style = (
            "bold red" if rec.startswith("RECORDING") else "yellow" if status is None else ""
        )
        lines = [Text(rec, style=rec_style)]
        if status is not None and status.state != "recording" and status.episode_index >= 0:
            lines.append(Text(f"last episode {status.episode_index} {status.path}"))
        disk = disk_line(status)
        lines.append(
            Text(disk, style="bold red" if status and disk_problem(status, self.cfg) else "")
        )
        lines.append(Text(f"next task: {self.task_text()}"))
        recording = Panel(Group(*lines), title="recording", box=box.ROUNDED, expand=True)

        table = Table(box=box.SIMPLE_HEAD, pad_edge=False)
        for name, justify in (("topic", "left"), ("rate Hz", "right"), ("expected", "right"),
                              ("latency ms", "right"), ("dropped", "right"),
                              ("invalid", "right"), ("age s", "right"), ("", "left")):  # fmt: skip
            table.add_column(name, justify=justify)
        for row in snap.topics:
            if row.topic.startswith(HIDDEN_PREFIXES):
                continue
            style = "bold red" if row.problem else "yellow" if row.new_drops > 0 else ""
            table.add_row(
                row.topic, f"{row.rate_hz:.1f}", _num(row.expected_hz, "g", 0),
                _num(row.latency_ms, ".1f", 0), str(row.dropped), str(row.invalid),
                _num(row.age_s, ".1f", 0), row.problem, style=style,
            )  # fmt: skip
        procs = Table(box=box.SIMPLE_HEAD, pad_edge=False)
        for name, justify in (("process", "left"), ("machine", "left"), ("state", "left"),
                              ("heartbeat s", "right"), ("cpu %", "right"),
                              ("memory MB", "right"), ("loop Hz", "right")):  # fmt: skip
            procs.add_column(name, justify=justify)
        for p in snap.processes:
            style = {"STALLED": "bold red", "DIED": "bold red", "not seen": "yellow"}.get(
                p.state, ""
            )
            mem = None if p.rss_bytes is None else p.rss_bytes / 1e6
            procs.add_row(
                p.process, p.machine, p.state, _num(p.hb_age_s, ".1f", 0),
                _num(p.cpu_percent, ".0f", 0), _num(mem, ".0f", 0), _num(p.loop_hz, ".1f", 0),
                style=style,
            )  # fmt: skip
        parts: list[Any] = [header, recording, table, procs]
        if snap.warnings:
            text = Text("\n".join(snap.warnings), style="bold red")
            parts.append(Panel(text, title="WARNINGS", border_style="bold red", expand=True))
        if self.events:
            parts.append(
                Text("\n".join(m for _lvl, m in self.events), style="dim", overflow="ellipsis")
            )
        answer, style = self.answer
        if answer:
            parts.append(Text(f"> {answer}", style=style))
        parts.append(self.help())
        return Group(*parts)

    def help(self) -> Text:
        if self.editing is not None:
            return Text(f"task: {self.editing}_   (Enter sets it, Esc cancels)", style="bold")
        if not self.keys_on:
            return Text("keys off: stdin is not a terminal", style="dim")
        out = Text()
        for key, what in KEYS:
            out.append(f"[{key}]", style="bold cyan")
            out.append(f" {what}  ")
        return out


def reply_line(reply: EpisodeReply | NoAnswer) -> tuple[str, str]:
    """A reply to a key as the dashboard shows it: text and rich style."""
    if isinstance(reply, NoAnswer):
        return str(reply), "bold red"
    return describe(reply), "bold green" if reply.ok else "bold red"


def _isatty(stream: object) -> bool:
    try:
        return bool(stream is not None and stream.isatty())  # type: ignore[attr-defined]
    except (AttributeError, ValueError):
        return False


def start_bridge(node: node_lib.Node, cfg: MonitorConfig) -> FoxgloveBridge | None:
    """The Foxglove live server, or None if off or its port is taken (logged)."""
    if not cfg.foxglove_port:
        return None
    try:
        bridge = FoxgloveBridge(cfg.foxglove_host, cfg.foxglove_port, node.launch.rig.name)
    except Exception as exc:  # a busy port must not take the monitor down
        node.log.error(
            "Foxglove live view not started on %s:%d: %s (monitor.foxglove_port)",
            cfg.foxglove_host, cfg.foxglove_port, exc,
        )  # fmt: skip
        return None
    node.log.info("Foxglove live view: ws://%s:%d", cfg.foxglove_host, bridge.server.port)
    return bridge


def run(node: node_lib.Node, cfg: MonitorConfig, task: str = "") -> None:
    """The monitor's loop, for the supervised process and `teledemo monitor` alike: the
    dashboard when stdout is a terminal, else plain text every log_interval_s. `task` is
    what the start key records (empty: rig.task)."""
    bridge = start_bridge(node, cfg)
    sm = SubMaster(node.bus, ["**"], queued=["**"])
    presence = Presence(node.bus)
    watch = Watch(node.launch, cfg)
    dash = Dashboard(node, cfg, task) if _isatty(sys.stdout) else None
    interval = cfg.interval_s if dash else cfg.log_interval_s
    try:
        with dash if dash else contextlib.nullcontext():
            next_view = time.monotonic() + interval
            while node.running:
                sm.update(timeout=0.02)
                changed = False
                for topic, recv_ns, msg in sm.drain():
                    watch.observe(topic, recv_ns, msg)
                    if dash:
                        changed |= dash.on_message(topic, msg)
                    if bridge:
                        try:
                            bridge.forward(topic, recv_ns, msg)
                        except Exception as exc:  # one odd message must not stop the view
                            node.log.warning("%s: not forwarded to Foxglove: %s", topic, exc)
                node.heartbeat(invalid_messages=sm.invalid_total)
                for event in presence.take_events():
                    (node.log.info if event.endswith("is back") else node.log.warning)(event)
                    changed = True
                if dash:
                    changed |= dash.poll()
                if time.monotonic() >= next_view:
                    next_view = time.monotonic() + interval
                    snap = watch.snapshot(sm, presence.snapshot())
                    if dash:
                        dash.show(snap)
                    else:
                        print(render(snap), flush=True)
                elif changed and dash:
                    dash.show()
    finally:
        presence.close()
        if bridge:
            bridge.close()


def main(argv: list[str] | None = None) -> None:
    node, cfg = node_lib.start("monitor", MonitorConfig, argv)
    with node:  # closes the bus on any exit, exceptions included
        run(node, cfg)


if __name__ == "__main__":
    main()
