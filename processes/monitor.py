"""monitor: a minimal live view of the rig: per-topic rate, drops and age, and recording.

On a terminal it redraws a table in place; under the supervisor (no TTY) it prints the
table every `log_interval_s`. Drops are counted from gaps in each publisher's seq.
"""

from __future__ import annotations

import dataclasses
import sys
import time

from teledemo.common import node as node_lib
from teledemo.common.bus import SubMaster
from teledemo.schemas import EpisodeStatus, topics


@dataclasses.dataclass
class MonitorConfig:
    """Live terminal view of topic rates, drops and the episode state."""

    interval_s: float = 1.0
    log_interval_s: float = 10.0
    """Print interval when stdout is not a terminal."""
    stale_s: float = 2.0


CONFIG_CLASS = MonitorConfig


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
        sm = SubMaster(node.bus, ["**"])
        tty = sys.stdout.isatty()
        interval = cfg.interval_s if tty else cfg.log_interval_s
        last_counts: dict[str, int] = {}
        last_t = time.monotonic()
        while node.running:
            deadline = last_t + interval
            while node.running and time.monotonic() < deadline:
                sm.update(timeout=0.05)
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


if __name__ == "__main__":
    main()
