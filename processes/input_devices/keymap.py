"""The key map shared by the X11 keyboard and the terminal backends."""

from __future__ import annotations

import dataclasses


def _default_axis_keys() -> dict[str, list[str]]:
    # [key for +1, key for -1]; x is forward, y is left, z is up (the robot's base frame).
    # In diff-drive mode W/S drive (x) and A/D turn (y).
    return {
        "x": ["w", "s"],
        "y": ["a", "d"],
        "z": ["r", "f"],
        "roll": ["l", "j"],
        "pitch": ["i", "k"],
        "yaw": ["q", "e"],
    }


def _default_button_keys() -> dict[str, str]:
    return {
        "enable": "space",
        "gripper_toggle": "g",
        "episode_toggle": "enter",
        "episode_end": "right",
        "episode_rerecord": "left",
        "episode_discard": "backspace",
        "label_success": "y",
        "label_failure": "n",
        "quit": "esc",
        "control_takeover": "t",  # a policy rig: take over, hand back, pause or resume
        "control_handback": "h",
        "control_pause": "p",
    }


@dataclasses.dataclass
class KeyMapConfig:
    """Key names: a single character, or space, enter, esc, backspace, tab, up, down,
    left, right (and, for X11, any pynput Key name)."""

    axes: dict[str, list[str]] = dataclasses.field(default_factory=_default_axis_keys)
    buttons: dict[str, str] = dataclasses.field(default_factory=_default_button_keys)

    def __post_init__(self) -> None:
        for axis, keys in self.axes.items():
            if len(keys) != 2:
                raise ValueError(f"axes.{axis} needs [plus_key, minus_key], got {keys}")

    def state(self, held: set[str]) -> tuple[dict[str, float], dict[str, bool]]:
        axes = {
            axis: float((plus in held) - (minus in held))
            for axis, (plus, minus) in self.axes.items()
        }
        buttons = {name: key in held for name, key in self.buttons.items()}
        return axes, buttons
