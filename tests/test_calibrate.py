"""`teledemo calibrate`: LeRobot's own calibration flow, answered at the terminal as an
operator would, on the emulated SO-101 arms."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from teledemo.common.servo_emulator import (
    SO101_CALIBRATION,
    SO101_MOTORS,
    ServoCalibration,
    write_lerobot_calibration,
)

from .test_cli import loaded

pytestmark = [pytest.mark.lerobot, pytest.mark.slow]


class Terminal:
    """`teledemo calibrate ...` with its stdin and stdout on pipes, read as they come."""

    def __init__(self, *args: str):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "teledemo.tools.cli", "calibrate", *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        self.out = ""
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while chunk := self.proc.stdout.read(1):
            self.out += chunk

    def wait_for(self, text: str, seconds: float = 90) -> None:
        deadline = time.monotonic() + seconds
        while text.lower() not in self.out.lower():
            assert self.proc.poll() is None, f"exited before {text!r}:\n{self.out}\n{self.stderr()}"
            assert time.monotonic() < deadline, f"no {text!r} in:\n{self.out}"
            time.sleep(0.02)

    def press_enter(self) -> None:
        self.proc.stdin.write("\n")
        self.proc.stdin.flush()

    def stderr(self) -> str:
        return self.proc.stderr.read() if self.proc.poll() is not None else ""

    def finish(self) -> int:
        code = self.proc.wait(timeout=60)
        self._reader.join(timeout=5)
        return code


def test_calibrate_help_explains_the_flow_and_imports_no_lerobot():
    help_text, modules = loaded("calibrate", "--help")
    assert "--robot TYPE" in help_text and "--teleop TYPE" in help_text
    assert "--calibration-dir" in help_text and "<id>.json" in help_text
    assert "middle of its range" in help_text
    assert not [m for m in modules if m.split(".")[0] == "lerobot"]


def test_a_leader_is_calibrated_by_lerobots_flow(tmp_path, emulated_leader):
    """The leader's scripted hands swing its joints while LeRobot records their ranges: the
    file holds the ranges seen and the homing offsets LeRobot wrote to the servos."""
    folder = tmp_path / "calibration"
    term = Terminal(
        "--teleop",
        "so101_leader",
        "--port",
        str(emulated_leader.path),
        "--id",
        "new_leader",
        "--calibration-dir",
        str(folder),
    )
    term.wait_for("middle of")
    term.press_enter()
    term.wait_for("Press ENTER to stop")
    recording = time.monotonic()
    while time.monotonic() - recording < 2.0:  # the operator moves the joints for 2 s
        time.sleep(0.05)
    term.press_enter()
    assert term.finish() == 0, term.out + term.stderr()
    path = folder / "new_leader.json"
    assert f"calibration of so101_leader 'new_leader': {path}" in term.out
    saved = json.loads(path.read_text())
    assert list(saved) == SO101_MOTORS
    for servo_id, motor in enumerate(SO101_MOTORS, start=1):
        cal = saved[motor]
        assert cal["id"] == servo_id
        assert emulated_leader.register(servo_id, "Homing_Offset") == cal["homing_offset"]
        if motor == "wrist_roll":  # a full turn, not recorded
            assert (cal["range_min"], cal["range_max"]) == (0, 4095)
        else:  # 2 s of a swing from where ENTER made it a half turn (2047 after homing)
            assert cal["range_min"] < 2047 + 50 and cal["range_max"] > 2047 - 50
            # The least any joint swings in 2 s, its window centred on a turning point, is
            # the gripper's: half its 339-tick amplitude.
            assert cal["range_max"] - cal["range_min"] > 150


def test_an_existing_file_kept_at_the_prompt_is_written_to_the_robot(tmp_path, emulated_follower):
    moved = {
        i: ServoCalibration(c.homing_offset, c.range_min + 30, c.range_max - 30)
        for i, c in SO101_CALIBRATION.items()
    }
    folder = tmp_path / "calibration"
    path = write_lerobot_calibration(folder / "arm.json", moved)
    term = Terminal(
        "--robot",
        "so101_follower",
        "--port",
        str(emulated_follower.path),
        "--id",
        "arm",
        "--calibration-dir",
        str(folder),
    )
    term.wait_for("Press ENTER to use provided calibration file")
    term.press_enter()
    assert term.finish() == 0, term.out + term.stderr()
    assert f"calibration of so101_follower 'arm': {path}" in term.out
    for servo_id, cal in moved.items():
        limits = [
            emulated_follower.register(servo_id, name)
            for name in ("Min_Position_Limit", "Max_Position_Limit")
        ]
        assert limits == [cal.range_min, cal.range_max]


def test_a_port_that_is_not_there_is_a_clear_error(tmp_path):
    term = Terminal("--robot", "so101_follower", "--port", str(tmp_path / "nothing"), "--id", "a")
    assert term.finish() == 1
    err = term.stderr()
    assert f"error: so101_follower on {tmp_path / 'nothing'}: " in err and "port" in err


def test_an_unknown_type_names_the_known_ones():
    term = Terminal("--teleop", "so101_lead", "--port", "/dev/null", "--id", "a")
    assert term.finish() == 2
    err = term.stderr()
    assert "'so101_lead' is not a LeRobot teleop type" in err and "so101_leader" in err


def test_the_file_path_defaults_to_lerobots_calibration_folder(tmp_path, emulated_follower):
    """With HF_LEROBOT_CALIBRATION set, the file goes under it as LeRobot lays it out."""
    root = tmp_path / "root"
    expected = Path(root) / "robots" / "so_follower" / "arm.json"
    write_lerobot_calibration(expected, SO101_CALIBRATION)
    env = {**os.environ, "HF_LEROBOT_CALIBRATION": str(root), "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "teledemo.tools.cli",
            "calibrate",
            "--robot",
            "so101_follower",
            "--port",
            str(emulated_follower.path),
            "--id",
            "arm",
        ],
        input="\n",
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert f"calibration of so101_follower 'arm': {expected}" in proc.stdout
