"""The launch.yaml section of a LeRobot robot's driver (processes/lerobot_robot.py):
its config dataclass, importable without the process."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar

from teledemo.processes.drivers import lerobot_devices
from teledemo.schemas import topics


@dataclasses.dataclass
class LeRobotRobotConfig:
    """A LeRobot robot, by type name, in teledemo's safety loop; other keys are LeRobot's."""

    PASS_THROUGH: ClassVar[str] = "lerobot"

    type: str
    """LeRobot's robot type name (its RobotConfig registry): so101_follower, koch_follower..."""
    rate_hz: float = 100.0
    """Control rate: a goal write and a joint read per tick."""
    command_timeout_s: float = 0.2
    """The longest a command stays in force, in s (less if its valid_for_s says so)."""
    max_joint_speed: float = 180.0
    """The fastest any joint's goal moves, in the robot's joint units per s (deg/s with
    use_degrees; the gripper's 0..100 per s; a goal written between ticks may use what
    the last period left unused); each clamp is counted as a velocity hit."""
    max_joint_speeds: dict[str, float] = dataclasses.field(default_factory=dict)
    """Per joint by LeRobot name (`gripper.pos`: 100), in place of max_joint_speed."""
    estop_disables_torque: bool = False
    """The e-stop also frees the motors (the arm can then fall); else they hold."""
    reconnect_interval_s: float = 1.0
    """How often to try the port again once it is gone."""
    bus_errors_until_lost: int = 5
    """Ticks in a row whose read or write fails before the robot counts as gone (a servo
    that stopped answering) even though its port is still there."""
    lerobot: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Every other key of the section, as LeRobot's config of `type` names it."""

    POSITIVE_KEYS: ClassVar[tuple[str, ...]] = (
        "rate_hz", "command_timeout_s", "max_joint_speed", "reconnect_interval_s",
    )  # fmt: skip

    def __post_init__(self) -> None:
        for key in self.POSITIVE_KEYS:
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{key} must be a finite number > 0, not {value!r}")
        for name, value in self.max_joint_speeds.items():
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"max_joint_speeds.{name} must be a finite number > 0")
        if self.bus_errors_until_lost < 1:
            raise ValueError("bus_errors_until_lost must be at least 1")

    def published_rates(self) -> dict[str, float]:
        """robot/state goes out once per control tick (none while the robot is gone)."""
        return {topics.ROBOT_STATE: self.rate_hz}

    def device_config(self, where: str) -> Any:
        """LeRobot's config of this robot, or a ConfigError naming `where`.KEY."""
        return lerobot_devices.lerobot_config("robot", self.type, self.lerobot, where)


CONFIG_CLASS = LeRobotRobotConfig
