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
import time

from teledemo.common import node as node_lib
from teledemo.common.bus import SubMaster
from teledemo.common.codec import Message
from teledemo.schemas import EpisodeStatus, recorded, topics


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

    def forward(self, topic: str, recv_ns: int, msg: Message) -> None:
        for rec in recorded.records(topic, msg):
            channel = self.channels.get(rec.topic)
            if channel is None:
                channel = self._foxglove.Channel(
                    rec.topic, schema=rec.schema, message_encoding=rec.message_encoding
                )
                self.channels[rec.topic] = channel
            channel.log(rec.data, log_time=recv_ns)

    def close(self) -> None:
        self.server.stop()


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
            text = render(sm, rates, cfg.stale_s)
            print("\x1b[H\x1b[2J" + text if tty else text, flush=True)
        if bridge:
            bridge.close()


if __name__ == "__main__":
    main()
