"""The launch.yaml section of the episode logger (processes/logger.py):
its config dataclass, importable without the process."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass
class LoggerConfig:
    """Episode recorder: where, how big the chunks are, how many episodes at most."""

    data_dir: str = ""
    """Empty uses the rig's data_dir."""
    max_episodes: int = 0
    """Refuse to start an episode once this many are saved in this run; 0 is no limit."""
    exit_at_limit: bool = False
    """Exit (code 0) once max_episodes are saved. `teledemo launch --episodes N` sets it
    and gives the logger's process entry shutdown_on_exit, so that ends the run."""
    run: str = ""
    """The launch run this logger records for (set by `teledemo launch --episodes`):
    written into each episode's metadata as `launch_run`; a logger restarted within the
    run counts the episodes already saved under it toward max_episodes."""
    chunk_size: int = 1 << 20
    """Largest MCAP chunk. The open chunk lives in memory, so it is also closed every
    flush_interval_s."""
    flush_interval_s: float = 0.5
    """How often the open chunk is closed, written and fsynced: what a SIGKILL or a power
    cut can lose of the open episode at most."""
    status_interval_s: float = 1.0
    late_window_s: float = 0.3
    """After a stop, how long messages captured before it are still taken into the
    episode (frames on their way from a camera running behind)."""


CONFIG_CLASS = LoggerConfig
