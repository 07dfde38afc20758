"""The launch.yaml section of the monitor (processes/monitor.py):
its config dataclass, importable without the process."""

from __future__ import annotations

import dataclasses

from teledemo.common.watch import WatchConfig


@dataclasses.dataclass
class MonitorConfig(WatchConfig):
    """Live view of topic rates, drops, processes and the episode state."""


CONFIG_CLASS = MonitorConfig
