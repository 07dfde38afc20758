"""A LeRobot teleoperator (a leader arm: so101_leader, koch_leader, ...) as an input device.

LeRobot builds and drives it: its registry picks the class by `type`, every other key of
the section goes to that type's own config (port, id, calibration_dir, use_degrees, ...),
and its `get_action()` is read once a tick, as fast as the bus answers up to `rate_hz`.
The state carries that dict as it is in `joints` (`shoulder_pan.pos`: degrees, ...), so
the mapper's joint-target mode can match the follower's joints by name.

Calibration is LeRobot's file for this type and id, used as it is: a missing file is a
ConfigError naming it and the command that makes it; motors that disagree with the file
get the file's calibration written (what LeRobot's own "press ENTER to use the file"
does), never a prompt. A read that keeps failing, or a port that vanished, makes the
state connected=False and the device retries every `reconnect_interval_s`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import time
from typing import Any, ClassVar

from teledemo.processes.drivers import lerobot_devices
from teledemo.schemas import InputState

log = logging.getLogger(__name__)
DEVICE = "leader"
"""The device name (topic input/leader) whose joints the mapper's joint-target follows."""


@dataclasses.dataclass
class LeaderConfig:
    """A LeRobot teleoperator: its type, teledemo's read loop keys, and LeRobot's own keys
    (every other key of the section, passed to that type's config unchanged)."""

    PASS_THROUGH: ClassVar[str] = "lerobot"

    type: str = "so101_leader"
    """LeRobot teleoperator type name, as `lerobot-teleoperate --teleop.type` takes it."""
    rate_hz: float = 100.0
    """Reads per second at most; each tick is one bus read, with no wait beyond this cap."""
    max_read_failures: int = 3
    """Reads failing in a row before the leader counts as gone (connected=False, reconnect)."""
    reconnect_interval_s: float = 1.0
    lerobot: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Every other key of the section, as LeRobot's config of `type` names it (port, id,
    calibration_dir, use_degrees, ...)."""

    def __post_init__(self) -> None:
        for key in ("rate_hz", "reconnect_interval_s"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{key} must be a positive number, got {value}")
        if self.max_read_failures < 1:
            raise ValueError(f"max_read_failures must be at least 1, got {self.max_read_failures}")


def make_teleop(cfg: LeaderConfig, where: str = "input.leader") -> Any:
    """The LeRobot teleoperator, not yet connected (building it opens no port), with its
    calibration file checked: a bad key or type, or a missing file, is a ConfigError
    naming `where`.KEY or the file and the command that makes it."""
    config = lerobot_devices.lerobot_config("teleop", cfg.type, cfg.lerobot, where)
    teleop = lerobot_devices.make_device("teleop", cfg.type, config, where)
    if getattr(teleop, "bus", None) is not None:  # a motor bus: LeRobot's calibration file
        lerobot_devices.require_calibration("teleop", cfg.type, config, teleop, where)
    return teleop


class LeaderDevice:
    """Reads the teleoperator once a tick in wait(); read() returns the last reading."""

    def __init__(self, cfg: LeaderConfig):
        self.cfg = cfg
        self.quit = False
        self.teleop = make_teleop(cfg)
        self.port = str(cfg.lerobot.get("port", ""))
        self.connected = False
        self.joints: dict[str, float] = {}
        self.stamp_ns = 0
        self.failures = 0
        self._next_read = time.monotonic()
        self._next_connect = time.monotonic()
        self._said = ""
        self._connect()

    def _say(self, text: str) -> None:
        if text != self._said:  # once, not every retry
            log.warning("%s", text)
            self._said = text

    def _connect(self) -> None:
        self._next_connect = time.monotonic() + self.cfg.reconnect_interval_s
        if self.port and not os.path.exists(self.port):
            self._say(f"leader {self.cfg.type}: port {self.port} does not exist; retrying")
            return
        try:
            self.teleop.connect(calibrate=False)
            if not self.teleop.is_calibrated:
                # The motors hold another calibration than the file: use the file.
                self.teleop.bus.disable_torque()
                self.teleop.bus.write_calibration(self.teleop.calibration)
                log.info(
                    "leader %s: motors' calibration differed from %s: wrote the file's",
                    self.cfg.type, self.teleop.calibration_fpath,
                )  # fmt: skip
        except Exception as exc:  # LeRobot raises ConnectionError, serial errors, OSError...
            self._disconnect()
            self._say(f"leader {self.cfg.type} on {self.port}: cannot connect: {exc}; retrying")
            return
        self.connected, self.failures, self._said = True, 0, ""
        log.info("leader %s connected on %s", self.cfg.type, self.port)

    def _disconnect(self) -> None:
        """Let the port go; the next connect starts from a new teleoperator, since one
        whose port vanished fails to disconnect and stays "connected" to it."""
        with contextlib.suppress(Exception):
            self.teleop.disconnect()
        self.teleop = make_teleop(self.cfg)
        self.connected = False

    def wait(self, timeout: float) -> bool:
        """Sleep until the next read (or reconnect) is due, at most `timeout`, then read
        the bus once: True when there is something new to publish."""
        now = time.monotonic()
        due = self._next_read if self.connected else self._next_connect
        if due - now > timeout:
            time.sleep(max(0.0, timeout))
            return False
        if due > now:
            time.sleep(due - now)
        if not self.connected:
            self._connect()
            if not self.connected:
                return False
        self._next_read = max(self._next_read + 1.0 / self.cfg.rate_hz, time.monotonic())
        try:
            action = self.teleop.get_action()
        except Exception as exc:  # a bad packet, or the port went away
            self.failures += 1
            if self.failures >= self.cfg.max_read_failures or (
                self.port and not os.path.exists(self.port)
            ):
                log.warning("leader %s lost (%s: %s): reconnecting", self.cfg.type,
                            type(exc).__name__, exc)  # fmt: skip
                self._disconnect()
                self.joints = {}
                return True  # connected=False goes out at once
            return False
        self.stamp_ns = time.time_ns()
        self.failures = 0
        self.joints = {str(k): float(v) for k, v in action.items()}
        return True

    def read(self) -> InputState:
        return InputState(
            device=DEVICE,
            connected=self.connected,
            joints=dict(self.joints),
            stamp_ns=self.stamp_ns if self.connected else 0,
        )

    def close(self) -> None:
        if self.connected:
            with contextlib.suppress(Exception):  # the port may be gone already
                self.teleop.disconnect()
