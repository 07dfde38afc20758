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
VELOCITY_MODES = ("cartesian-delta", "diff-drive", "joint-delta")
Source = Literal["policy", "human", "paused"]

CONTROL_ACTIONS = ("takeover", "handback", "pause", "resume", "pause_toggle")
"""What a control button asks the arbiter (mapper.events names them beside the episode
actions)."""


@dataclasses.dataclass
class TakeoverConfig:
    """A policy and an operator in one rig (mapper.takeover)."""

    policy_device: str = "policy"
    """The joint device that is the policy (its input/<device> topic)."""
    handback_s: float = 0.0
    """Give control back to the policy once the operator has let go for this long; 0:
    only on the handback button."""
    threshold: float = 0.1
    """A velocity device takes over when an axis it drives passes this (0..1, after the
    deadzones)."""
    joint_threshold: float | None = None
    """A leader arm takes over when a joint moves this far from where it was when the
    policy took control (the follower's joint units; None: the engage distance)."""
    start: Source = "policy"
    """Who is in control when the rig starts."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.handback_s) and self.handback_s >= 0):
            raise ValueError(f"handback_s must be 0 or more, got {self.handback_s}")
        if not 0 < self.threshold <= 1:
            raise ValueError(f"threshold must be in (0, 1], got {self.threshold}")
        if self.start not in ("policy", "human", "paused"):
            raise ValueError(f"start must be policy, human or paused, got {self.start!r}")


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
        "control_takeover": "takeover",
        "control_handback": "handback",
        "control_pause": "pause_toggle",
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
    engage_distance: float | None = None
    """joint-target: follow at once only when every joint is this close to the joint
    device's target, in the follower's joint units. None: by those units, ENGAGE_DEFAULTS
    (0.1 on the sim arm's radians, 5 on a LeRobot arm's degrees or -100..100 range)."""
    engage_speed: float | None = None
    """joint-target: otherwise the target starts at the follower's pose and the gap
    closes at this speed (joint units per second, each joint), then it follows. None: by
    the joint units (0.5 rad/s, 20 deg/s)."""
    leader_timeout_s: float = 0.1
    """joint-target: no new reading from a leader arm for this long: stop sending, the
    driver holds."""
    policy_timeout_s: float = 0.5
    """joint-target: the same for the policy device, whose steps come at its dataset's fps
    (10 to 30 Hz) and wait for a chunk's inference now and then."""
    robot_timeout_s: float = 0.25
    """joint-target: no follower state for this long: stop sending, engage again after."""
    pan_tilt_max: float = 1.0
    gripper_speed: float = 1.5
    """Gripper travel per second while a trigger is fully pressed (0 open .. 1 closed)."""
    input_timeout_s: float = 0.25
    deadzone: float = 0.0
    """Extra deadzone applied here, after the device's own."""
    human_mode: Literal["cartesian-delta", "diff-drive", "joint-delta"] = "cartesian-delta"
    """joint-target with a policy: what a velocity device (keyboard, gamepad, spacemouse,
    phone) commands once its operator takes over."""
    takeover: TakeoverConfig = dataclasses.field(default_factory=TakeoverConfig)
    """joint-target with a policy: when the operator takes over and hands back."""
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
                    "leader_timeout_s", "policy_timeout_s", "robot_timeout_s"):  # fmt: skip
            value = getattr(self, key)
            if value is None and key.startswith("engage_"):
                continue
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
                if action not in EVENT_ACTIONS and action not in CONTROL_ACTIONS:
                    raise ValueError(f"events.{device}.{button}: unknown action {action!r}")


ENGAGE_DEFAULTS = {"rad": (0.1, 0.5), "*": (5.0, 20.0)}
"""joint-target's (engage_distance, engage_speed) by the follower's joint units when the
config leaves them unset: radians on the sim arm; degrees, or LeRobot's -100..100 range."""


def engage_limits(cfg: MapperConfig, units: list[str]) -> tuple[float, float]:
    """(engage_distance, engage_speed) for a follower whose joints have these units."""
    unit = "rad" if units and all(u == "rad" for u in units) else "*"
    distance, speed = ENGAGE_DEFAULTS[unit]
    return (
        distance if cfg.engage_distance is None else cfg.engage_distance,
        speed if cfg.engage_speed is None else cfg.engage_speed,
    )


def per_device(table: dict, device: str, default=None):
    return table.get(device, table.get("*", default))


def episode_buttons(cfg: MapperConfig, device: str) -> dict[str, str]:
    """A device's {button: episode action} (episode_client.EVENT_ACTIONS): the config's
    events for it, or the defaults."""
    return cfg.events.get(device) or per_device(DEFAULT_EVENTS, device)


CONFIG_CLASS = MapperConfig
