"""3Dconnexion spacemice (6-DOF) over Linux evdev, read with `inputs`.

The kernel exposes them as event devices reporting REL_X..REL_RZ (older models) or
ABS_X..ABS_RZ (newer ones), about +-350 at full push, and BTN_0/BTN_1 for the two
buttons. Each published axis (x, y, z, roll, pitch, yaw in the robot's frame) takes one
evdev code with its own sign and scale, so any mounting or model can be matched. A
relative axis that stops reporting for `stale_s` is taken as released.
"""

from __future__ import annotations

import dataclasses
import time

from teledemo.processes.input_devices.evdev import EvdevDevice, find_devices
from teledemo.processes.input_devices.gamepad import apply_deadzone
from teledemo.schemas import InputState


@dataclasses.dataclass
class SpaceAxis:
    code: str
    sign: float = 1.0
    scale: float = 1.0


def _default_axes() -> dict[str, SpaceAxis]:
    # The puck's own frame: X right, Y toward the user, Z down (pushing down is +Z).
    return {
        "x": SpaceAxis("REL_Y", -1.0),
        "y": SpaceAxis("REL_X", -1.0),
        "z": SpaceAxis("REL_Z", -1.0),
        "roll": SpaceAxis("REL_RY", -1.0),
        "pitch": SpaceAxis("REL_RX", -1.0),
        "yaw": SpaceAxis("REL_RZ", -1.0),
    }


@dataclasses.dataclass
class SpacemouseConfig:
    """Spacemouse: device path, per-axis code/sign/scale, full-scale count, buttons."""

    path: str = "auto"
    axes: dict[str, SpaceAxis] = dataclasses.field(default_factory=_default_axes)
    full_scale: float = 350.0
    deadzone: float = 0.05
    stale_s: float = 0.1
    buttons: dict[str, str] = dataclasses.field(
        default_factory=lambda: {"BTN_0": "enable", "BTN_1": "gripper_toggle"}
    )
    retry_s: float = 1.0


class SpacemouseDevice(EvdevDevice):
    """Raw values are filed per code as (value, time, relative)."""

    def __init__(self, cfg: SpacemouseConfig):
        self.cfg = cfg
        super().__init__(
            "spacemouse",
            cfg.path,
            lambda: find_devices(
                ["*3Dconnexion*-event-*", "*SpaceMouse*-event-*"],
                ["3dconnexion", "spacemouse", "spacenavigator", "space navigator"],
            ),
            cfg.retry_s,
        )

    def _on_event(self, ev_type: str, code: str, value: int) -> None:
        with self._lock:
            if ev_type in ("Relative", "Absolute"):
                relative = ev_type == "Relative"
                self._raw[code.replace("ABS_", "REL_")] = (value, time.monotonic(), relative)
            elif ev_type == "Key" and code in self.cfg.buttons:
                name = self.cfg.buttons[code]
                self.buttons.set(name, value != 0)

    def read(self) -> InputState:
        now = time.monotonic()
        connected, raw, held = self._snapshot()
        axes = {}
        for name, axis in self.cfg.axes.items():
            value, stamp, relative = raw.get(axis.code, (0, now, False))
            if not connected or (relative and now - stamp > self.cfg.stale_s):
                value = 0
            scaled = max(-1.0, min(1.0, axis.sign * axis.scale * value / self.cfg.full_scale))
            axes[name] = apply_deadzone(scaled, self.cfg.deadzone)
        buttons = {b: connected and b in held for b in self.cfg.buttons.values()}
        return InputState(device="spacemouse", connected=connected, axes=axes, buttons=buttons)
