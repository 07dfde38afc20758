"""Gamepads (Xbox and DualSense layouts) over Linux evdev, read with `inputs`.

Published axes: lx, ly, rx, ry (sticks, up and right positive, in [-1, 1]), lt, rt
(triggers, [0, 1]), dpad_x, dpad_y. Buttons: a, b, x, y (by position: a is the bottom
one, cross on a DualSense), lb, rb, select, start, mode, lstick, rstick. Unplugged, the
state is all zero with connected=False until the pad comes back.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from teledemo.processes.input_devices.evdev import EvdevDevice, find_devices
from teledemo.schemas import InputState

# axis name: (evdev code, raw min, raw max, flip) for each layout
LAYOUTS: dict[str, dict[str, tuple[str, int, int, bool]]] = {
    "xbox": {
        "lx": ("ABS_X", -32768, 32767, False),
        "ly": ("ABS_Y", -32768, 32767, True),
        "rx": ("ABS_RX", -32768, 32767, False),
        "ry": ("ABS_RY", -32768, 32767, True),
        "lt": ("ABS_Z", 0, 1023, False),
        "rt": ("ABS_RZ", 0, 1023, False),
        "dpad_x": ("ABS_HAT0X", -1, 1, False),
        "dpad_y": ("ABS_HAT0Y", -1, 1, True),
    },
    "dualsense": {
        "lx": ("ABS_X", 0, 255, False),
        "ly": ("ABS_Y", 0, 255, True),
        "rx": ("ABS_RX", 0, 255, False),
        "ry": ("ABS_RY", 0, 255, True),
        "lt": ("ABS_Z", 0, 255, False),
        "rt": ("ABS_RZ", 0, 255, False),
        "dpad_x": ("ABS_HAT0X", -1, 1, False),
        "dpad_y": ("ABS_HAT0Y", -1, 1, True),
    },
}
BUTTONS: dict[str, dict[str, str]] = {
    # xpad reports X as BTN_NORTH and Y as BTN_WEST; hid-playstation is positional.
    "xbox": {"BTN_SOUTH": "a", "BTN_EAST": "b", "BTN_NORTH": "x", "BTN_WEST": "y"},
    "dualsense": {"BTN_SOUTH": "a", "BTN_EAST": "b", "BTN_WEST": "x", "BTN_NORTH": "y"},
}
COMMON_BUTTONS = {
    "BTN_TL": "lb", "BTN_TR": "rb", "BTN_SELECT": "select", "BTN_START": "start",
    "BTN_MODE": "mode", "BTN_THUMBL": "lstick", "BTN_THUMBR": "rstick",
}  # fmt: skip
TRIGGERS = ("lt", "rt")


@dataclasses.dataclass
class GamepadConfig:
    """Gamepad: device path (auto finds the first pad), layout and deadzone."""

    path: str = "auto"
    layout: Literal["xbox", "dualsense"] = "xbox"
    deadzone: float = 0.1
    retry_s: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.deadzone < 1.0:
            raise ValueError(f"deadzone must be in [0, 1), got {self.deadzone}")


def apply_deadzone(value: float, deadzone: float) -> float:
    """Zero inside the deadzone, rescaled outside so full deflection is still 1."""
    mag = abs(value)
    if mag <= deadzone:
        return 0.0
    return (1.0 if value > 0 else -1.0) * min(1.0, (mag - deadzone) / (1.0 - deadzone))


def normalize(raw: int, lo: int, hi: int, flip: bool, trigger: bool) -> float:
    if trigger:
        value = (raw - lo) / (hi - lo)
        return min(1.0, max(0.0, value))
    value = 2.0 * (raw - lo) / (hi - lo) - 1.0
    value = min(1.0, max(-1.0, value))
    return -value if flip else value


class GamepadDevice(EvdevDevice):
    def __init__(self, cfg: GamepadConfig):
        self.cfg = cfg
        self.axes_map = LAYOUTS[cfg.layout]
        self.code_to_axis = {code: name for name, (code, *_r) in self.axes_map.items()}
        self.code_to_button = BUTTONS[cfg.layout] | COMMON_BUTTONS
        self.button_names = sorted(self.code_to_button.values())
        self.centres = {name: self._centre(name) for name in self.axes_map}
        super().__init__(
            "gamepad",
            cfg.path,
            lambda: find_devices(["*-event-joystick"], ["gamepad", "controller", "x-box", "xbox"]),
            cfg.retry_s,
        )

    def _centre(self, name: str) -> int:
        _code, lo, hi, _flip = self.axes_map[name]
        return lo if name in TRIGGERS else round((lo + hi) / 2)

    def _on_event(self, ev_type: str, code: str, value: int) -> None:
        with self._lock:
            if ev_type == "Absolute" and code in self.code_to_axis:
                self._raw[self.code_to_axis[code]] = value
            elif ev_type == "Key" and code in self.code_to_button:
                name = self.code_to_button[code]
                self.buttons.set(name, value != 0)

    def read(self) -> InputState:
        connected, raw, held = self._snapshot()
        axes = {}
        for name, (_code, lo, hi, flip) in self.axes_map.items():
            value = normalize(raw.get(name, self.centres[name]), lo, hi, flip, name in TRIGGERS)
            axes[name] = apply_deadzone(value, self.cfg.deadzone) if connected else 0.0
        buttons = {b: connected and b in held for b in self.button_names}
        return InputState(device="gamepad", connected=connected, axes=axes, buttons=buttons)
