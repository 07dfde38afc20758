"""The launch.yaml section of the simulated robot (processes/sim_robot.py):
its config dataclass, importable without the process."""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar, Literal

from teledemo.schemas import topics

ARM_JOINTS = ["waist", "shoulder", "elbow", "forearm_roll", "wrist_pitch", "wrist_roll"]


@dataclasses.dataclass
class SimRobotConfig:
    """Simulated arm: model, rates, IK limits and the command watchdog."""

    robot: Literal["arm", "base"] = "arm"
    """arm: the table scene's arm (ArmSim); base: a diff-drive base (BaseSim)."""
    model: str = "arm_table"
    rate_hz: float = 30.0
    physics_hz: float = 480.0
    arm_joints: list[str] = dataclasses.field(default_factory=lambda: list(ARM_JOINTS))
    arm_actuators: list[str] = dataclasses.field(default_factory=lambda: list(ARM_JOINTS))
    gripper_actuators: list[str] = dataclasses.field(
        default_factory=lambda: ["left_finger", "right_finger"]
    )
    gripper_open: float = 0.04
    ee_site: str = "ee"
    home_keyframe: str = "home"
    command_timeout_s: float = 0.2
    """The longest a command stays in force, in s (less if its valid_for_s says so)."""
    max_ee_speed_m_s: float = 0.6
    """The hand's speed limit (m/s), whatever the command asks; each clamp is counted as a
    velocity hit."""
    max_ee_rot_speed_rad_s: float = 3.0
    """The hand's turning-speed limit (rad/s); each clamp is a velocity hit."""
    max_joint_speed_rad_s: float = 3.0
    """The fastest any arm joint turns (rad/s); each clamp is a velocity hit."""
    workspace_min: list[float] = dataclasses.field(default_factory=lambda: [0.1, -0.45, 0.0])
    workspace_max: list[float] = dataclasses.field(default_factory=lambda: [0.7, 0.45, 0.5])
    ik_damping: float = 0.01
    ik_iterations: int = 5
    ik_tolerance_m: float = 0.002
    """An end-effector target the IK misses by more than this (or ik_tolerance_rad) is out
    of the arm's reach: the hand stops short of it."""
    ik_tolerance_rad: float = 0.02
    """See ik_tolerance_m: the same for the hand's orientation."""
    object_body: str = "cube"
    """The object the task is about ("" for none): randomized at reset, watched for success."""
    object_xy_range: list[float] = dataclasses.field(default_factory=lambda: [0.05, 0.08])
    """Half-range of the object's random start offset from the model's, in x and y (m)."""
    goal_body: str = "bin"
    goal_half_size: list[float] = dataclasses.field(default_factory=lambda: [0.07, 0.07, 0.06])
    """Success: the object's centre is within this box around the goal body."""
    base_joints: list[str] = dataclasses.field(
        default_factory=lambda: ["base_x", "base_y", "base_yaw"]
    )
    base_actuators: list[str] = dataclasses.field(default_factory=lambda: ["vx", "vy", "wz"])
    max_linear: float = 0.5
    max_angular: float = 1.5

    MOVED_KEYS: ClassVar[dict[str, str]] = {
        "robot_type": "set rig.robot_type, the one name of the robot",
        "max_ee_step_m": "max_ee_speed_m_s is the limit in m/s",
        "max_ee_rot_step_rad": "max_ee_rot_speed_rad_s is the limit in rad/s",
        "max_joint_step_rad": "max_joint_speed_rad_s is the limit in rad/s",
    }

    POSITIVE_KEYS: ClassVar[tuple[str, ...]] = (
        "command_timeout_s", "max_ee_speed_m_s", "max_ee_rot_speed_rad_s",
        "max_joint_speed_rad_s", "ik_tolerance_m", "ik_tolerance_rad",
    )  # fmt: skip
    """Limits that must be finite and > 0: a negative speed limit would drive the arm
    where nobody asked, a NaN one would let NaN targets through."""

    def __post_init__(self) -> None:
        if self.rate_hz <= 0 or self.physics_hz < self.rate_hz:
            raise ValueError("need 0 < rate_hz <= physics_hz")
        for key in self.POSITIVE_KEYS:
            value = getattr(self, key)
            number = isinstance(value, (int, float)) and not isinstance(value, bool)
            if not (number and math.isfinite(value) and value > 0):
                raise ValueError(f"{key} must be a finite number > 0, not {value!r}")

    def published_rates(self) -> dict[str, float]:
        """robot/state goes out once per control tick."""
        return {topics.ROBOT_STATE: self.rate_hz}


CONFIG_CLASS = SimRobotConfig
