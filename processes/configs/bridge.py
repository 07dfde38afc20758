"""The launch.yaml section of the Foxglove live view (processes/bridge.py):
its config dataclass, importable without the process."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass
class BridgeConfig:
    """Foxglove live view: a WebSocket server bridging every topic of the rig."""

    host: str = "127.0.0.1"
    """Where it listens: 127.0.0.1 is this machine only; 0.0.0.0 opens it to the LAN."""
    port: int = 8765
    """Its TCP port (0: any free port, logged at start)."""


CONFIG_CLASS = BridgeConfig
