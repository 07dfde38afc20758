"""The emulated SO-101's calibration, and LeRobot calibration files that match it."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path

SO101_MOTORS = [
    "shoulder_pan",
    "shoulder_lift",
    "elbow_flex",
    "wrist_flex",
    "wrist_roll",
    "gripper",
]
"""The SO-101's motors by id 1..6, as LeRobot's SOFollower and SOLeader name them."""


@dataclasses.dataclass(frozen=True)
class ServoCalibration:
    """What LeRobot's calibration stores for one servo, in its registers' terms."""

    homing_offset: int
    """Homing_Offset: present position = encoder position - homing_offset."""
    range_min: int
    """Min_Position_Limit, in present-position ticks."""
    range_max: int
    """Max_Position_Limit, in present-position ticks."""


SO101_CALIBRATION: dict[int, ServoCalibration] = {
    1: ServoCalibration(homing_offset=-1470, range_min=758, range_max=3292),
    2: ServoCalibration(homing_offset=1226, range_min=612, range_max=3401),
    3: ServoCalibration(homing_offset=-1573, range_min=883, range_max=3136),
    4: ServoCalibration(homing_offset=-1306, range_min=865, range_max=3214),
    5: ServoCalibration(homing_offset=191, range_min=0, range_max=4095),
    6: ServoCalibration(homing_offset=-1075, range_min=1990, range_max=3346),
}
"""An SO-101 as `lerobot-calibrate` leaves it (the numbers of a real calibration file)."""


def lerobot_calibration(
    calibration: Mapping[int, ServoCalibration], names: list[str] = SO101_MOTORS
) -> dict[str, dict[str, int]]:
    """The JSON LeRobot writes for this calibration (`<calibration_dir>/<id>.json`)."""
    return {
        names[servo_id - 1]: {
            "id": servo_id,
            "drive_mode": 0,
            "homing_offset": cal.homing_offset,
            "range_min": cal.range_min,
            "range_max": cal.range_max,
        }
        for servo_id, cal in sorted(calibration.items())
    }


def write_lerobot_calibration(
    path: Path, calibration: Mapping[int, ServoCalibration] = SO101_CALIBRATION
) -> Path:
    """Write LeRobot's calibration JSON for `calibration` to `path` (parents created)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(lerobot_calibration(calibration), indent=4) + "\n")
    return path
