"""The launch.yaml section of the mapper (processes/mapper.py):
its config dataclass, importable without the process."""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

from teledemo.common.episode_client import (
    EVENT_ACTIONS,
)

CARTESIAN_AXES = ("x", "y", "z", "roll", "pitch", "yaw")


DEFAULT_BINDINGS: dict[str, dict[str, dict[str, str]]] = {
    "cartesian-delta": {
        "gamepad": {"x": "ly", "y": "-lx", "z": "ry", "yaw": "-rx"},
        "*": {a: a for a in CARTESIAN_AXES},
    },
    "diff-drive": {
        "gamepad": {"linear": "ly", "angular": "-lx", "pan": "-rx", "tilt": "ry"},
        "*": {"linear": "x", "angular": "y"},  # W/S drive, A/D turn
    },
    "joint-delta": {
        "gamepad": {"0": "lx", "1": "ly", "2": "ry", "3": "rx", "4": "dpad_y", "5": "dpad_x"},
        "*": {str(i): a for i, a in enumerate(CARTESIAN_AXES)},
    },
}


DEFAULT_GRIPPER_BINDING = {"gamepad": "triggers"}
"""joint-delta with joint_names: what moves gripper_joint unless the bindings say, per
device; other devices move it with its index's binding like any joint."""


DEFAULT_EVENTS: dict[str, dict[str, str]] = {
    "gamepad": {"a": "start", "b": "stop_success", "x": "discard", "y": "label_failure"},
    "*": {
        "episode_toggle": "toggle",
        "episode_end": "stop",
        "episode_rerecord": "rerecord",
        "episode_discard": "discard",
        "label_success": "label_success",
        "label_failure": "label_failure",
        "quit": "stop_if_recording",
    },
}


@dataclasses.dataclass
class MapperConfig:
    """Input-to-command mapping: mode, scales, bindings, smoothing, dead-man switch."""

    mode: Literal["cartesian-delta", "diff-drive", "joint-delta", "joint-target"] = (
        "cartesian-delta"
    )
    rate_hz: float = 30.0
    """Least command rate; a new input is mapped as soon as it arrives. Any rate: the
    robot integrates the velocities at its own. Keep 1 / rate_hz below the robot's
    command timeout, or it holds between commands."""
    pos_scale: float = 0.25
    """cartesian-delta: end-effector speed in m/s at full deflection."""
    rot_scale: float = 1.0
    """cartesian-delta: angular speed in rad/s at full deflection."""
    linear_max: float = 0.5
    angular_max: float = 1.5
    joint_scale: float = 1.0
    """joint-delta: joint speed at full deflection, in the robot's joint units per second
    (rad/s on the sim arm, deg/s on a LeRobot arm with use_degrees)."""
    joints: int = 6
    """joint-delta without joint_names: how many joints the command has."""
    joint_names: list[str] = dataclasses.field(default_factory=list)
    """joint-delta: the robot's joint names (RobotState.joint_names), sent with every
    command; bindings may name them, and an index binding means the i-th name. Empty: the
    sim arm, `joints` joints in its own order, gripper as the separate 0..1 value."""
    gripper_joint: str = "gripper.pos"
    """joint-delta with joint_names: the joint the gamepad's triggers move (RT up, LT
    down: the axis `triggers`, rt - lt) when the bindings do not say otherwise."""
    joint_map: dict[str, str] = dataclasses.field(default_factory=dict)
    """joint-target: {follower joint: leader joint} where the names differ; others match
    by the same name."""
    joint_offsets: dict[str, float] = dataclasses.field(default_factory=dict)
    """joint-target: {follower joint: value} added to the leader's (after the sign)."""
    joint_signs: dict[str, float] = dataclasses.field(default_factory=dict)
    """joint-target: {follower joint: 1 or -1}, for a joint mounted the other way round."""
    engage_distance: float = 5.0
    """joint-target: follow at once only when every joint is this close to the leader, in
    the follower's joint units (degrees on a LeRobot arm with use_degrees)."""
    engage_speed: float = 20.0
    """joint-target: otherwise the target starts at the follower's pose and the gap to the
    leader closes at this speed (joint units per second, each joint), then it follows."""
    leader_timeout_s: float = 0.1
    """joint-target: no new leader reading for this long: stop sending, the driver holds."""
    robot_timeout_s: float = 0.25
    """joint-target: no follower state for this long: stop sending, engage again after."""
    pan_tilt_max: float = 1.0
    gripper_speed: float = 1.5
    """Gripper travel per second while a trigger is fully pressed (0 open .. 1 closed)."""
    input_timeout_s: float = 0.25
    deadzone: float = 0.0
    """Extra deadzone applied here, after the device's own."""
    smoothing: Literal["none", "ema", "moving-average"] = "ema"
    smoothing_strength: float = 0.3
    """ema: weight kept from the previous value per 1/30 s, in [0, 1) (time-based, so
    the same however often the device reports)."""
    smoothing_window: int = 4
    """moving-average: samples averaged."""
    deadman: dict[str, bool] = dataclasses.field(
        default_factory=lambda: {"gamepad": True, "spacemouse": True, "phone": True}
    )
    """Per device: motion only while its enable button is held. Unlisted devices: off."""
    enable_button: dict[str, str] = dataclasses.field(
        default_factory=lambda: {"gamepad": "lb", "*": "enable"}
    )
    bindings: dict[str, dict[str, str]] = dataclasses.field(default_factory=dict)
    """Per device, {command axis: "[-]device axis"}; replaces that device's defaults."""
    events: dict[str, dict[str, str]] = dataclasses.field(default_factory=dict)
    """Per device, {button: action}; replaces that device's default episode buttons."""

    def __post_init__(self) -> None:
        for key in ("rate_hz", "pos_scale", "rot_scale", "linear_max", "angular_max",
                    "joint_scale", "input_timeout_s", "engage_distance", "engage_speed",
                    "leader_timeout_s", "robot_timeout_s"):  # fmt: skip
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{key} must be a positive number, got {value}")
        if not 0.0 <= self.smoothing_strength < 1.0:
            raise ValueError(f"smoothing_strength must be in [0, 1), got {self.smoothing_strength}")
        for joint, sign in self.joint_signs.items():
            if sign not in (1.0, -1.0):
                raise ValueError(f"joint_signs.{joint} must be 1 or -1, got {sign}")
        if len(set(self.joint_names)) != len(self.joint_names):
            raise ValueError(f"joint_names has a name twice: {self.joint_names}")
        if self.mode == "joint-delta" and self.joint_names:
            for device, bindings in self.bindings.items():
                for joint in bindings:
                    if not joint.isdigit() and joint not in self.joint_names:
                        raise ValueError(
                            f"bindings.{device}.{joint}: not one of joint_names "
                            f"({', '.join(self.joint_names)})"
                        )
        for device, events in self.events.items():
            for button, action in events.items():
                if action not in EVENT_ACTIONS:
                    raise ValueError(f"events.{device}.{button}: unknown action {action!r}")


def per_device(table: dict, device: str, default=None):
    return table.get(device, table.get("*", default))


def episode_buttons(cfg: MapperConfig, device: str) -> dict[str, str]:
    """A device's {button: episode action} (episode_client.EVENT_ACTIONS): the config's
    events for it, or the defaults."""
    return cfg.events.get(device) or per_device(DEFAULT_EVENTS, device)


CONFIG_CLASS = MapperConfig
