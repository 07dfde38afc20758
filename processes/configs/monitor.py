"""The launch.yaml section of the monitor (processes/monitor.py):
its config dataclass, importable without the process."""

from __future__ import annotations

import dataclasses

GIB = 1 << 30


@dataclasses.dataclass
class MonitorConfig:
    """Live view of topic rates, drops, processes and the episode state."""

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


CONFIG_CLASS = MonitorConfig
