"""teledemo monitor: the rig's live dashboard on this terminal, with episode control keys.

    teledemo monitor [--config launch.yaml] [--set KEY=VALUE ...] [--task T]

It joins the rig of launch.yaml (its prefix and `zenoh:` section; `--set` overrides as for
`teledemo launch`) and shows, redrawn every second:
  - each topic's rate against the rate launch.yaml expects, its latency (receive time
    minus the message's capture stamp, smoothed), and messages dropped (gaps in seq);
  - each process: alive, STALLED (no heartbeat) or DIED, its machine, CPU and memory;
  - each machine's clock offset to the launcher's and its uncertainty, as its agent
    measures it;
  - the recording: state, episode index, its duration and task, and the logger's disk;
  - in bold red what needs you: a camera below its rate, a stale stream, a stalled or
    dead process, a nearly full disk (thresholds: the `monitor:` section of launch.yaml).

Keys (the same requests as `teledemo episode`; each reply shows on the screen):
  s  start an episode         e  stop it as a success     f  stop it as a failure
  l  label the episode success, press again for failure (while or just after recording)
  d  discard it (press twice) t  type the task for the next episodes (Enter, Esc)
  r  reset the scene (sim)    q  quit (Ctrl-C too)

It runs next to the rig, as one more watcher: it measures with the monitor's own code
(common/watch.py) and draws that as a dashboard (rich, full screen, redrawn in
place), with what needs the operator in bold red. The Foxglove live view is the rig's
bridge process. Without a terminal it prints the monitor's plain-text table instead.
"""

from __future__ import annotations

import argparse
import collections
import logging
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
from teledemo.common import watch
from teledemo.common.config import LaunchConfig
from teledemo.common.episode_client import EpisodeClient, NoAnswer, describe
from teledemo.common.subcommands import add_rig_arguments
from teledemo.common.watch import (
    Snapshot,
    clock_text,
    disk_line,
    disk_problem,
    lateness_text,
    num_text,
    recording_line,
)
from teledemo.processes.configs.monitor import MonitorConfig
from teledemo.schemas import EpisodeReply, EpisodeStatus, LogEntry, WebStatus, topics
from teledemo.schemas.codec import Message

NAME = "monitor-cli"
"""Its process name on the bus (heartbeat, liveliness), apart from the rig's monitor."""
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
HIDDEN_PREFIXES = ("heartbeat/", "log/")
"""Topics the dashboard's topic table leaves out: the process table shows heartbeats,
the events list shows warnings from the logs."""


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
        self,
        node: node_lib.Node,
        cfg: MonitorConfig,
        answer_timeout_s: float = 3.0,
        task: str = "",
        keys: bool | None = None,
    ):
        self.node = node
        self.cfg = cfg
        self.answer_timeout_s = answer_timeout_s
        """How long a key's request waits for its reply before it is reported unanswered."""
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
        self.web: WebStatus | None = None
        self.web_text = ""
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
        if isinstance(msg, WebStatus) and topic == topics.WEB_STATUS:
            if self.web is not None and (self.web.url, self.web.token_file) == (
                msg.url,
                msg.token_file,
            ):
                return False
            self.web, self.web_text = msg, web_line(msg)  # reads the token file once
            return True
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
            self.episodes.send_reset(timeout_s=self.answer_timeout_s)
            self.answer = ("reset: sent, waiting for the answer", "yellow")

    def request(self, action: str, task: str = "", success: bool | None = None) -> None:
        """Send an episode request the way `teledemo episode` does; its reply is shown
        when it comes (poll())."""
        self.episodes.send(action, task=task, success=success, timeout_s=self.answer_timeout_s)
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
        if status is not None and status.labelled_this_run:
            share = 100 * status.succeeded_this_run / status.labelled_this_run
            lines.append(Text(f"success {status.succeeded_this_run}/{status.labelled_this_run} "
                              f"labelled ({share:.0f}%), {status.saved_this_run} saved"))  # fmt: skip
        lines.append(Text(f"next task: {self.task_text()}"))
        if self.web_text:
            lines.append(Text(self.web_text, style="cyan"))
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
                row.topic, f"{row.rate_hz:.1f}", num_text(row.expected_hz, "g", 0),
                num_text(row.latency_ms, ".1f", 0), str(row.dropped), str(row.invalid),
                num_text(row.age_s, ".1f", 0), row.problem, style=style,
            )  # fmt: skip
        procs = Table(box=box.SIMPLE_HEAD, pad_edge=False)
        for name, justify in (("process", "left"), ("machine", "left"), ("state", "left"),
                              ("heartbeat s", "right"), ("cpu %", "right"),
                              ("memory MB", "right"), ("loop Hz", "right"),
                              ("late p99/max ms", "right"), ("missed", "right"),
                              ("scheduling", "left")):  # fmt: skip
            procs.add_column(name, justify=justify)
        for p in snap.processes:
            style = {"STALLED": "bold red", "DIED": "bold red", "not seen": "yellow"}.get(
                p.state, ""
            )
            mem = None if p.rss_bytes is None else p.rss_bytes / 1e6
            procs.add_row(
                p.process, p.machine, p.state, num_text(p.hb_age_s, ".1f", 0),
                num_text(p.cpu_percent, ".0f", 0), num_text(mem, ".0f", 0), num_text(p.loop_hz, ".1f", 0),
                lateness_text(p), num_text(p.missed_deadlines, "d", 0), p.scheduling or "-", style=style,
            )  # fmt: skip
        parts: list[Any] = [header, recording, table, procs]
        for c in snap.clocks:
            parts.append(Text(clock_text(c), style="bold red" if c.problem else ""))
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


def web_line(status: WebStatus) -> str:
    """The console's address with its token when this machine can read the token file
    (the token never travels on the bus), else where to find it."""
    try:
        with open(status.token_file) as f:
            token = f.read().strip()
    except OSError:
        return f"web console: {status.url} (token: {status.token_file} on the web machine)"
    return f"web console: {status.url}?token={token}  phone: {status.phone_url}?token={token}"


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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_rig_arguments(parser)
    parser.add_argument(
        "--task", default="", help="task of the episodes started with `s` (default: rig.task)"
    )
    parser.add_argument(
        "--answer-timeout",
        type=float,
        default=3.0,
        help="seconds a key waits for the logger's (or driver's) answer (default: %(default)s)",
    )


def run(args: argparse.Namespace) -> int:
    node_lib.setup_logging()

    def monitor_section(launch: LaunchConfig) -> str:
        """The rig's monitor section (thresholds, intervals), if launch.yaml has a monitor."""
        return next((p.name for p in launch.processes if p.module == "monitor"), "monitor")

    node, cfg = node_lib.open_node(NAME, MonitorConfig, args.config, args.set, monitor_section)
    with node:
        if _isatty(sys.stdout):
            with Dashboard(node, cfg, args.answer_timeout, task=args.task) as dash:
                watch.run(node, cfg, dash)
        else:
            watch.run(node, cfg)
    return 0
