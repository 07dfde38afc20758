"""Fixtures for tests on emulated SO-101 arms: Feetech STS3215 buses on ptys
(`teledemo.common.servo_emulator`), each served from a process of its own, and the LeRobot
calibration files that match their registers.

tests/conftest.py imports the fixtures, so every test can name them as arguments.

- `emulated_follower`: an `ArmProcess` at `<tmp>/follower` (`.path` is the port), torque off,
  each joint in the middle of its calibrated range.
- `emulated_leader`: an `ArmProcess` at `<tmp>/leader` whose joints follow the `wave` script
  (`leader_positions(t)` gives the present positions it reports t seconds after it started).
- `calibration_dir`: a `RigCalibration`: LeRobot calibration JSON for `FOLLOWER_ID` and
  `LEADER_ID` under a tmp root, which `HF_LEROBOT_CALIBRATION` points at for this test (for
  processes started from it; a process that has imported lerobot already needs `calibration_dir=`,
  as `.follower_dir` / `.leader_dir` give it).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from pathlib import Path

import pytest

from teledemo.common.servo_emulator import (
    SCRIPTS,
    SO101_CALIBRATION,
    SO101_MOTORS,
    ArmProcess,
    ServoCalibration,
    write_lerobot_calibration,
)

FOLLOWER_ID = "emulated_follower"
LEADER_ID = "emulated_leader"
LEADER_SCRIPT = "wave"
CALIBRATION = SO101_CALIBRATION
"""The registers both emulated arms start with, and what the calibration files hold."""


@dataclasses.dataclass(frozen=True)
class RigCalibration:
    root: Path
    """What HF_LEROBOT_CALIBRATION is set to: robots/so_follower/, teleoperators/so_leader/."""
    follower_dir: Path
    """`calibration_dir` for an so101_follower with id `follower_id`."""
    leader_dir: Path
    """`calibration_dir` for an so101_leader with id `leader_id`."""
    follower_id: str = FOLLOWER_ID
    leader_id: str = LEADER_ID

    @property
    def follower_file(self) -> Path:
        return self.follower_dir / f"{self.follower_id}.json"

    @property
    def leader_file(self) -> Path:
        return self.leader_dir / f"{self.leader_id}.json"


def write_rig_calibration(
    root: Path, calibration: dict[int, ServoCalibration] = CALIBRATION
) -> RigCalibration:
    """LeRobot's calibration files for the emulated follower and leader under `root`, where
    LeRobot looks for them when HF_LEROBOT_CALIBRATION is `root`."""
    rig = RigCalibration(
        root=root,
        follower_dir=root / "robots" / "so_follower",
        leader_dir=root / "teleoperators" / "so_leader",
    )
    write_lerobot_calibration(rig.follower_file, calibration)
    write_lerobot_calibration(rig.leader_file, calibration)
    return rig


def leader_positions(t: float, calibration: dict[int, ServoCalibration] = CALIBRATION) -> dict:
    """The Present_Position of each emulated leader servo t s after the leader started."""
    hands = SCRIPTS[LEADER_SCRIPT](calibration)
    return {
        servo_id: round(hand(t) - calibration[servo_id].homing_offset) % 4096
        for servo_id, hand in hands.items()
    }


def ticks_to_lerobot(servo_id: int, ticks: float, use_degrees: bool = True) -> float:
    """What LeRobot's SO-101 reports for `ticks` on servo `servo_id` under CALIBRATION:
    degrees from the middle of the range (or -100..100), the gripper in 0..100."""
    cal = CALIBRATION[servo_id]
    if SO101_MOTORS[servo_id - 1] == "gripper":
        bounded = min(max(ticks, cal.range_min), cal.range_max)
        return (bounded - cal.range_min) / (cal.range_max - cal.range_min) * 100
    if use_degrees:
        return (ticks - (cal.range_min + cal.range_max) / 2) * 360 / 4095
    bounded = min(max(ticks, cal.range_min), cal.range_max)
    return (bounded - cal.range_min) / (cal.range_max - cal.range_min) * 200 - 100


def angle_error_deg(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 360.0))


@pytest.fixture
def calibration_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> RigCalibration:
    rig = write_rig_calibration(tmp_path / "lerobot_calibration")
    monkeypatch.setenv("HF_LEROBOT_CALIBRATION", str(rig.root))
    return rig


@pytest.fixture
def emulated_follower(tmp_path: Path) -> Iterator[ArmProcess]:
    arm = ArmProcess(tmp_path / "follower", calibration=CALIBRATION).start()
    yield arm
    arm.stop()


@pytest.fixture
def emulated_leader(tmp_path: Path) -> Iterator[ArmProcess]:
    arm = ArmProcess(tmp_path / "leader", script=LEADER_SCRIPT, calibration=CALIBRATION).start()
    yield arm
    arm.stop()
