"""The watch: what the rig is doing, as the operator needs it: per-topic rate, latency and
drops, every process's state, the recording and the logger's free disk.

Three views show it: the monitor process (plain text every `log_interval_s`, and each
process that comes, stops or dies logged at once), `teledemo monitor` (a terminal
dashboard with the operator's keys) and the web console. Each runs `run()` with its view.

Rates are measured over the last view interval against each publisher's configured rate
(`expected_rates`); latency is receive time minus the message's `stamp_ns` (its capture
time at the source; across machines this includes their clock offset); drops are gaps in
each publisher's seq; skew is each camera frame's distance to the nearest robot state. A
stream is judged with launch.yaml's `sync:` thresholds, the same the logger's sync report
flags an episode with, so the operator learns of a bad episode while recording it. Each
machine's clock offset to the launcher's, as its agent measures it (clock/offset/<machine>),
is shown with its uncertainty, and warned of past `sync.max_clock_offset_ms`.

A process whose liveliness token goes is reported as stopped when its supervisor said so
(a ProcessStatus: it was being stopped, or it exited with 0), and as died otherwise.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import time
from typing import Protocol

import numpy as np

from teledemo.common import node as node_lib
from teledemo.common.bus import Bus, Liveliness, SubMaster
from teledemo.common.config import LaunchConfig, expected_rates
from teledemo.schemas import (
    CameraFrame,
    ClockOffset,
    EpisodeStatus,
    Heartbeat,
    ProcessStatus,
    RobotState,
    topics,
)
from teledemo.schemas.codec import Message

LATENCY_ALPHA = 0.2
"""Weight of each new message in a topic's smoothed latency (about the last 5 messages)."""
SKEW_SAMPLES = 300
"""Robot state stamps kept to match camera frames against (10 s at 30 Hz)."""
DEATH_GRACE_S = 1.0
"""How long a vanished token waits for its supervisor's word that the stop was orderly
(its status and the token travel on different sessions) before it is called a death."""


GIB = 1 << 30


@dataclasses.dataclass
class WatchConfig:
    """What the watch measures over and warns at: the monitor's, the dashboard's and the web
    console's figures alike."""

    interval_s: float = 1.0
    """Redraw interval of the dashboard (and the window its rates are measured over)."""
    log_interval_s: float = 10.0
    """Print interval of the plain-text view (the monitor process, and `teledemo monitor`
    when stdout is not a terminal); its rates are measured over this window."""
    stale_s: float = 2.0
    """A stream (or heartbeat) older than this is stale (a process: STALLED)."""
    disk_warn_bytes: int = GIB
    """Flag the logger's disk below this many free bytes ..."""
    disk_warn_ratio: float = 0.05
    """... or below this share of its size free (0 turns that test off)."""


def exit_kind(status: ProcessStatus | None) -> str:
    """What a process's last supervisor status says of its exit: "stopped" (it was being
    stopped, or it ended by itself with status 0), "died" (it ended otherwise), or ""
    (nothing yet: still running, or no supervisor)."""
    if status is None:
        return ""
    if status.state == "stopping":
        return "stopped"
    if status.state in ("stopped", "restarting", "failed"):
        return "stopped" if status.returncode == 0 else "died"
    return ""


class Presence:
    """Which processes hold a liveliness token (on any machine), and their comings,
    stops and deaths, told apart by what their supervisors publish (ProcessStatus)."""

    def __init__(self, bus: Bus):
        self.tokens = Liveliness(bus, topics.ALIVE_ALL)
        self.status: dict[tuple[str, str], ProcessStatus] = {}
        self.stopped: set[tuple[str, str]] = set()
        """Gone, and their supervisor said it was on purpose."""
        self._gone: dict[tuple[str, str], float] = {}
        """Gone and not yet judged: when the token went."""

    def observe(self, msg: Message) -> None:
        if isinstance(msg, ProcessStatus):
            self.status[(msg.machine, msg.process)] = msg

    def snapshot(self) -> dict[tuple[str, str], bool]:
        return {
            key: up
            for topic, up in self.tokens.alive().items()
            if (key := topics.parse_alive(topic))
        }

    def gone(self) -> dict[tuple[str, str], str]:
        """Processes whose token went that did not die: stopped, or leaving (not judged
        yet: within DEATH_GRACE_S of the token going)."""
        return {
            **{key: "leaving" for key in self._gone},
            **{key: "stopped" for key in self.stopped},
        }

    def take_events(self) -> list[tuple[int, str]]:
        """(log level, text) of comings, stops and deaths since the last call: logged at
        once, not with the table. A token that went is judged by its supervisor's last
        status, or as a death once DEATH_GRACE_S passed without a word."""
        events: list[tuple[int, str]] = []
        for topic, up, was in self.tokens.take_changes():
            key = topics.parse_alive(topic)
            if key is None:
                continue
            if not up:
                self._gone[key] = time.monotonic()
                continue
            if key in self._gone:  # back before it was judged: restarted at once
                self._judge(key, events, final=True)
            self.stopped.discard(key)
            if was is False:
                events.append((logging.INFO, f"process {key[1]} on {key[0]} is back"))
        for key in list(self._gone):
            self._judge(key, events)
        return events

    def _judge(self, key: tuple[str, str], events: list, final: bool = False) -> None:
        """A gone token: stopped or died by its supervisor's word, or died once the
        grace is over (or `final`) without one."""
        kind = exit_kind(self.status.get(key))
        if not kind and not final and time.monotonic() - self._gone[key] < DEATH_GRACE_S:
            return
        del self._gone[key]
        if kind == "stopped":
            self.stopped.add(key)
            events.append((logging.INFO, f"process {key[1]} on {key[0]} stopped"))
        else:
            text = f"process {key[1]} on {key[0]} died (its liveliness token is gone)"
            events.append((logging.WARNING, text))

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
    """alive, STALLED (token held, no heartbeat for stale_s), stopped, leaving, DIED or
    "not seen"."""
    hb_age_s: float | None = None
    cpu_percent: float | None = None
    rss_bytes: int | None = None
    loop_hz: float | None = None
    lateness_ms: tuple[float, float] | None = None
    """p99 and max of how late its loop's recent ticks began; None: no fixed-rate loop."""
    missed_deadlines: int | None = None
    scheduling: str = ""
    """How it is scheduled: 'FIFO 55', 'nice -15', 'normal'; '... (refused)' when the OS
    refused its launch.yaml `realtime:`."""
    scheduling_refused: str = ""


def short_scheduling(hb: Heartbeat) -> str:
    what = hb.scheduling.split(",")[0].replace("SCHED_", "").replace("normal nice", "nice")
    return f"{what} (refused)" if hb.scheduling_refused else what


@dataclasses.dataclass
class ClockRow:
    """A machine's clock against the launcher's, as its agent last measured it."""

    machine: str
    reference: str
    offset_ms: float
    uncertainty_ms: float
    age_s: float
    """Since the measurement arrived: agents measure every few seconds."""
    problem: str = ""


def clock_rows(sm: SubMaster, max_offset_ms: float, stale_s: float) -> list[ClockRow]:
    rows = []
    for topic, msg in sorted(sm.latest.items()):
        if not isinstance(msg, ClockOffset) or topic != topics.clock_offset_topic(msg.machine):
            continue
        row = ClockRow(msg.machine, msg.reference, msg.offset_ns / 1e6,
                       msg.uncertainty_ns / 1e6, sm.age_s(topic))  # fmt: skip
        if abs(row.offset_ms) > max_offset_ms:
            row.problem = "OFF"
        elif row.age_s > stale_s:
            row.problem = "STALE"
        rows.append(row)
    return rows


@dataclasses.dataclass
class Snapshot:
    """Everything one view shows, measured once for both the dashboard and the log text."""

    status: EpisodeStatus | None
    """The logger's latest status, if fresh (within stale_s)."""
    status_recv_ns: int
    topics: list[TopicRow]
    processes: list[ProcessRow]
    warnings: list[str]
    clocks: list[ClockRow] = dataclasses.field(default_factory=list)


def fmt_bytes(n: float) -> str:
    for unit, size in (("TiB", 1 << 40), ("GiB", GIB), ("MiB", 1 << 20)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n / 1024:.0f} KiB"


def _percent(part: float, whole: float) -> str:
    share = 100 * part / whole
    return f"{share:.0f}%" if share >= 10 else f"{share:.1f}%"


def disk_problem(status: EpisodeStatus, cfg: WatchConfig) -> str:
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

    def __init__(self, launch: LaunchConfig, cfg: WatchConfig):
        self.cfg = cfg
        self.expected = expected_rates(launch)
        self.sync = launch.sync
        self.declared = [spec.name for spec in launch.processes]
        self.latency_ms: dict[str, float] = {}
        self._state_stamps: collections.deque[int] = collections.deque(maxlen=SKEW_SAMPLES)
        self._frame_stamps: dict[str, list[int]] = {}
        """Per camera, the stamps of the frames received since the last view."""
        self._counts: dict[str, int] = {}
        self._drops: dict[str, int] = {}
        self._t = self._started = time.monotonic()

    def observe(self, topic: str, recv_ns: int, msg: Message) -> None:
        """One message as received: its stamp-to-receive latency goes into the average;
        robot states and camera frames are kept for the skew between them."""
        if not msg.stamp_ns:
            return
        if isinstance(msg, RobotState) and topic == topics.ROBOT_STATE:
            self._state_stamps.append(msg.stamp_ns)
        elif isinstance(msg, CameraFrame) and topic == topics.camera_topic(msg.camera):
            self._frame_stamps.setdefault(topic, []).append(msg.stamp_ns)
        latency = (recv_ns - msg.stamp_ns) / 1e6
        prev = self.latency_ms.get(topic)
        self.latency_ms[topic] = (
            latency if prev is None else prev + LATENCY_ALPHA * (latency - prev)
        )

    def snapshot(
        self,
        sm: SubMaster,
        alive: dict[tuple[str, str], bool],
        gone: dict[tuple[str, str], str] | None = None,
    ) -> Snapshot:
        """Measure one view and start the next interval. `alive`: each token and whether
        it is held; `gone`: the state of those not held that did not die (Presence)."""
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
                elif row.rate_hz < self.sync.min_rate_ratio * expected:
                    row.problem = "SLOW"
                    warnings.append(f"{topic}: {row.rate_hz:.1f} Hz, expected {expected:g} Hz")
                elif row.latency_ms is not None and row.latency_ms > self.sync.max_latency_ms:
                    row.problem = "LATE"
                    warnings.append(f"{topic}: latency {row.latency_ms:.0f} ms")
            if expected and settled and row.new_drops > 0:
                row.problem = row.problem or "DROPS"
                warnings.append(f"{topic}: {row.new_drops} dropped in the last {dt:.0f} s")
            rows.append(row)
            self._counts[topic] = received
            self._drops[topic] = dropped
        self._t = now
        if settled:
            warnings += self.skew_warnings()
        self._frame_stamps = {}
        processes = self.processes(sm, alive, gone or {})
        for p in processes:
            if p.state in ("STALLED", "DIED"):
                warnings.append(f"process {p.process} on {p.machine}: {p.state}")
            if p.scheduling_refused:
                refused = p.scheduling_refused.split(" (")[0]
                warnings.append(f"process {p.process} on {p.machine}: {refused} (its log says why)")
        clocks = clock_rows(sm, self.sync.max_clock_offset_ms, 3 * cfg.stale_s)
        for c in clocks:
            if c.problem == "OFF":
                warnings.append(
                    f"clock of {c.machine}: {c.offset_ms:+.1f} ms from {c.reference}'s "
                    f"(> {self.sync.max_clock_offset_ms:g} ms: set it with chrony or PTP)"
                )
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
            clocks=clocks,
        )

    def skew_warnings(self) -> list[str]:
        """Cameras whose frames of this interval lie far from every robot state: the p99 of
        each frame's distance to the nearest state, against sync.max_skew_p99_ms (as the
        episode's sync report judges it). Frames newer than the newest state wait a view."""
        if len(self._state_stamps) < 2:
            return []
        states = np.array(sorted(self._state_stamps))
        out = []
        for topic, stamps in sorted(self._frame_stamps.items()):
            frames = np.array([s for s in stamps if states[0] <= s <= states[-1]])
            if len(frames) < 5:
                continue
            i = np.clip(np.searchsorted(states, frames), 1, len(states) - 1)
            nearest = np.minimum(np.abs(frames - states[i - 1]), np.abs(states[i] - frames))
            p99 = float(np.percentile(nearest, 99)) / 1e6
            if p99 > self.sync.max_skew_p99_ms:
                out.append(
                    f"{topic}: frames {p99:.0f} ms from the nearest robot state (p99; "
                    f"over {self.sync.max_skew_p99_ms:g} ms: a camera clock or stamp is off)"
                )
        return out

    def processes(
        self,
        sm: SubMaster,
        alive: dict[tuple[str, str], bool],
        gone: dict[tuple[str, str], str],
    ) -> list[ProcessRow]:
        """alive, STALLED (token held, no heartbeat for stale_s: hung or stopped), stopped
        or leaving (see Presence.gone), DIED; a process of launch.yaml that never appeared
        is "not seen"."""
        rows = []
        for (machine, process), up in sorted(alive.items(), key=lambda kv: kv[0][::-1]):
            hb = sm[topics.heartbeat_topic(process)]
            age = sm.age_s(topics.heartbeat_topic(process))
            if not up:
                state = gone.get((machine, process), "DIED")
            elif process == topics.AGENT:  # an agent has no loop to stall: its token says it
                state = "alive"
            else:
                state = "alive" if age <= self.cfg.stale_s else "STALLED"
            row = ProcessRow(process, machine, state)
            if isinstance(hb, Heartbeat):
                row.hb_age_s, row.cpu_percent = age, hb.cpu_percent
                row.rss_bytes = hb.rss_bytes
                row.loop_hz = hb.loop_hz or None  # 0: no fixed-rate loop
                if row.loop_hz:
                    row.lateness_ms = (hb.lateness_p99_ms, hb.lateness_max_ms)
                    row.missed_deadlines = hb.missed_deadlines
                row.scheduling, row.scheduling_refused = short_scheduling(hb), hb.scheduling_refused
            rows.append(row)
        seen = {process for _machine, process in alive}
        rows += [ProcessRow(name, "-", "not seen") for name in self.declared if name not in seen]
        return rows


def num_text(value: float | None, fmt: str, width: int) -> str:
    return f"{'-':>{width}}" if value is None or math.isinf(value) else f"{value:>{width}{fmt}}"


def lateness_text(row: ProcessRow) -> str:
    """'p99/max' lateness in ms, '-' for a process without a fixed-rate loop."""
    return "-" if row.lateness_ms is None else "{:.1f}/{:.1f}".format(*row.lateness_ms)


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
            f"{num_text(row.age_s, '.1f', 8)}{num_text(row.latency_ms, '.1f', 8)}"
            f"{num_text(row.expected_hz, 'g', 8)}{'  ' + row.problem if row.problem else ''}"
        )
    lines.append(
        f"{'process':<16}{'machine':<14}{'state':<9}{'hb age s':>9}{'cpu %':>7}{'rss MB':>8}{'loop Hz':>9}"
        f"{'late ms':>12}{'missed':>8}  sched"
    )
    for p in snap.processes:
        mem = None if p.rss_bytes is None else p.rss_bytes / 1e6
        lines.append(
            f"{p.process:<16}{p.machine:<14}{p.state:<9}{num_text(p.hb_age_s, '.1f', 9)}"
            f"{num_text(p.cpu_percent, '.0f', 7)}{num_text(mem, '.0f', 8)}{num_text(p.loop_hz, '.1f', 9)}"
            f"{lateness_text(p):>12}{num_text(p.missed_deadlines, 'd', 8)}  {p.scheduling or '-'}"
        )
    lines += [clock_text(c) for c in snap.clocks]
    lines += [f"WARNING {w}" for w in snap.warnings]
    return "\n".join(lines)


def clock_text(c: ClockRow) -> str:
    return (
        f"clock {c.machine}: {c.offset_ms:+.3f} ms ±{c.uncertainty_ms:.3f} from {c.reference}'s "
        f"({c.age_s:.1f} s ago){'  ' + c.problem if c.problem else ''}"
    )


class View(Protocol):
    """What draws the monitor's figures instead of the plain text (the dashboard)."""

    def on_message(self, topic: str, msg: Message) -> bool:
        """A message as received; True if the view changed."""

    def poll(self) -> bool:
        """Called every loop turn (keys, timeouts); True if the view changed."""

    def show(self, snapshot: Snapshot | None = None) -> None:
        """Draw a new snapshot, or redraw the last one."""


def run(node: node_lib.Node, cfg: WatchConfig, view: View | None = None) -> None:
    """The monitor's loop, for the supervised process and `teledemo monitor` alike: every
    message is measured; each interval's snapshot goes to `view` (every interval_s) or,
    without one, out as plain text every log_interval_s."""
    sm = SubMaster(node.bus, ["**"], queued=["**"])
    presence = Presence(node.bus)
    watch = Watch(node.launch, cfg)
    interval = cfg.interval_s if view else cfg.log_interval_s
    try:
        next_view = time.monotonic() + interval
        while node.running:
            sm.update(timeout=0.02)
            changed = False
            for topic, recv_ns, msg in sm.drain():
                watch.observe(topic, recv_ns, msg)
                presence.observe(msg)
                if view:
                    changed |= view.on_message(topic, msg)
            node.heartbeat(invalid_messages=sm.invalid_total)
            for level, event in presence.take_events():
                node.log.log(level, event)
                changed = True
            if view:
                changed |= view.poll()
            if time.monotonic() >= next_view:
                next_view = time.monotonic() + interval
                snap = watch.snapshot(sm, presence.snapshot(), presence.gone())
                if view:
                    view.show(snap)
                else:
                    print(render(snap), flush=True)
            elif changed and view:
                view.show()
    finally:
        presence.close()
