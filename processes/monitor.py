"""monitor: a live view of the rig: per-topic rate, drops and age, and recording; and a
Foxglove WebSocket server that bridges the rig's topics as they happen.

On a terminal it redraws a table in place; under the supervisor (no TTY) it prints the
table every `log_interval_s`. Drops are counted from gaps in each publisher's seq.
The Foxglove server (foxglove-sdk, `ws://HOST:8765` by default on 127.0.0.1) sends every
topic in the same Foxglove schemas the logger writes (schemas/recorded.py), so Foxglove
connected to it shows the rig live with the shipped layout.
"""

from __future__ import annotations

import dataclasses
import sys
import threading
import time

import zenoh

from teledemo.common import node as node_lib
from teledemo.common.bus import Bus, SubMaster
from teledemo.common.codec import Message
from teledemo.schemas import EpisodeStatus, Heartbeat, recorded, topics


@dataclasses.dataclass
class MonitorConfig:
    """Live terminal view of topic rates, drops and the episode state."""

    interval_s: float = 1.0
    log_interval_s: float = 10.0
    """Print interval when stdout is not a terminal."""
    stale_s: float = 2.0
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
    goings. Zenoh calls back on its own thread: only a dict and a list change there."""

    def __init__(self, bus: Bus):
        self.bus = bus
        self.lock = threading.Lock()
        self.alive: dict[tuple[str, str], bool] = {}
        self.events: list[str] = []
        self.sub = bus.session.liveliness().declare_subscriber(
            bus.key(topics.ALIVE_ALL), self._on_change, history=True
        )

    def _on_change(self, sample: zenoh.Sample) -> None:
        parts = self.bus.topic(str(sample.key_expr)).split("/")
        if len(parts) != 3:
            return
        key = (parts[1], parts[2])
        up = sample.kind == zenoh.SampleKind.PUT
        with self.lock:
            was = self.alive.get(key)
            self.alive[key] = up
            if up and was is False:
                self.events.append(f"process {key[1]} on {key[0]} is back")
            elif not up:
                self.events.append(
                    f"process {key[1]} on {key[0]} died (its liveliness token is gone)"
                )

    def snapshot(self) -> tuple[dict[tuple[str, str], bool], list[str]]:
        with self.lock:
            events, self.events = self.events, []
            return dict(self.alive), events

    def close(self) -> None:
        self.sub.undeclare()


def render_processes(alive: dict[tuple[str, str], bool], sm: SubMaster, stale_s: float) -> str:
    """alive, STALLED (token held, no heartbeat for stale_s: hung or stopped) or DIED."""
    lines = [
        f"{'process':<16}{'machine':<14}{'state':<9}{'hb age s':>9}{'cpu %':>7}{'rss MB':>8}{'loop Hz':>9}"
    ]
    for (machine, process), up in sorted(alive.items(), key=lambda kv: kv[0][::-1]):
        hb = sm[topics.heartbeat_topic(process)]
        age = sm.age_s(topics.heartbeat_topic(process))
        state = "alive" if up and age <= stale_s else "STALLED" if up else "DIED"
        if isinstance(hb, Heartbeat):
            figures = (
                f"{age:>9.1f}{hb.cpu_percent:>7.0f}{hb.rss_bytes / 1e6:>8.0f}{hb.loop_hz:>9.1f}"
            )
        else:
            figures = f"{'-':>9}{'-':>7}{'-':>8}{'-':>9}"
        lines.append(f"{process:<16}{machine:<14}{state:<9}{figures}")
    return "\n".join(lines)


def render(sm: SubMaster, rates: dict[str, float], stale_s: float) -> str:
    status = sm[topics.EPISODE_STATUS]
    if isinstance(status, EpisodeStatus) and sm.fresh(topics.EPISODE_STATUS, stale_s):
        if status.state == "recording":
            rec = f"RECORDING episode {status.episode_index} ({status.duration_s:.1f} s) {status.task}"
        else:
            rec = f"logger {status.state}"
    else:
        rec = "logger not seen"
    lines = [rec, f"{'topic':<24}{'rate Hz':>9}{'dropped':>9}{'invalid':>9}{'age s':>8}"]
    for topic in sorted(sm.stats):
        st = sm.stats[topic]
        age = sm.age_s(topic)
        flag = "  STALE" if age > stale_s else ""
        lines.append(
            f"{topic:<24}{rates.get(topic, 0.0):>9.1f}{st.dropped + st.overflow:>9}"
            f"{st.invalid:>9}{age:>8.1f}{flag}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    node, cfg = node_lib.start("monitor", MonitorConfig, argv)
    with node:  # closes the bus on any exit, exceptions included
        bridge = None
        if cfg.foxglove_port:
            try:
                bridge = FoxgloveBridge(cfg.foxglove_host, cfg.foxglove_port, node.launch.rig.name)
                node.log.info(
                    "Foxglove live view: ws://%s:%d", cfg.foxglove_host, bridge.server.port
                )
            except Exception as exc:  # a busy port must not take the monitor down
                node.log.error(
                    "Foxglove live view not started on %s:%d: %s (monitor.foxglove_port)",
                    cfg.foxglove_host, cfg.foxglove_port, exc,
                )  # fmt: skip
        sm = SubMaster(node.bus, ["**"], queued=["**"] if bridge else [])
        presence = Presence(node.bus)
        tty = sys.stdout.isatty()
        interval = cfg.interval_s if tty else cfg.log_interval_s
        last_counts: dict[str, int] = {}
        last_t = time.monotonic()
        while node.running:
            deadline = last_t + interval
            while node.running and time.monotonic() < deadline:
                sm.update(timeout=0.02)
                for topic, recv_ns, msg in sm.drain():
                    try:
                        bridge.forward(topic, recv_ns, msg)
                    except Exception as exc:  # one odd message must not stop the view
                        node.log.warning("%s: not forwarded to Foxglove: %s", topic, exc)
                node.heartbeat(invalid_messages=sm.invalid_total)
            now = time.monotonic()
            rates = {
                t: (s.received - last_counts.get(t, 0)) / (now - last_t)
                for t, s in sm.stats.items()
            }
            last_counts = {t: s.received for t, s in sm.stats.items()}
            last_t = now
            alive, events = presence.snapshot()
            for event in events:
                (node.log.info if event.endswith("is back") else node.log.warning)(event)
            text = render(sm, rates, cfg.stale_s) + "\n" + render_processes(alive, sm, cfg.stale_s)
            print("\x1b[H\x1b[2J" + text if tty else text, flush=True)
        presence.close()
        if bridge:
            bridge.close()


if __name__ == "__main__":
    main()
