"""The launch.yaml section of the web console (processes/web.py):
its config dataclass, importable without the process."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

from teledemo.processes.configs.monitor import MonitorConfig


@dataclasses.dataclass
class WebConfig:
    """Operator console and phone teleop over HTTPS (aiohttp)."""

    MACHINE_FOLDERS: ClassVar[dict[str, str]] = {"tls_dir": "web-tls"}
    """Keys that, left empty, name a folder beside the launch file of the machine it runs on
    (the launcher's or the agent's), so that its certificate and token outlive a run and a
    phone stays paired (common/config.py: fill_machine_folders)."""

    host: str = "127.0.0.1"
    """Where it listens. 127.0.0.1: this machine only. 0.0.0.0: every machine that can
    reach this one (a phone on the LAN needs it); anyone there with the token can drive the
    robot, so keep the token to yourself (README: Web console)."""
    port: int = 8443
    """Its TCP port (0: any free port, printed at start)."""
    cert: str = ""
    """Your own certificate (PEM), with `key`; empty: a self-signed one made in tls_dir."""
    key: str = ""
    tls_dir: str = ""
    """Where the made certificate, its key and the token are kept (empty: `web-tls/`
    beside the launch file; `teledemo launch` fills it in)."""
    cert_days: int = 90
    """How long a made certificate is valid."""
    renew_days: int = 14
    """A made certificate this close to lapsing (or not naming this machine's addresses)
    is made again, at start and while running."""
    token: str = ""
    """The pairing token; empty: made on first start and kept in tls_dir/token."""
    allowed_origins: list[str] = dataclasses.field(default_factory=list)
    """Origins besides the page's own (https://HOST:PORT) whose sockets are accepted."""
    control_rate_hz: float = 100.0
    """Per page, control messages a second (phone samples, episode buttons); beyond, they
    are dropped and counted. Engaging the e-stop is never limited."""
    control_burst: int = 20
    max_clients: int = 8
    """Open pages at once; one more is refused with 503."""
    server_priority: int = 45
    """SCHED_FIFO priority of the server's thread alone, which carries phone samples and
    e-stops to the bus (below the control path's 50-60; the monitor's loop in this process
    stays a normal thread). 0: normal. Refused by the OS, it runs normal and says so."""
    qr: bool = True
    """Print a QR code of the phone page's URL (with the token) at start."""
    monitor: MonitorConfig = dataclasses.field(default_factory=MonitorConfig)
    """The monitor's settings for the console's figures (interval_s: its refresh)."""


CONFIG_CLASS = WebConfig
