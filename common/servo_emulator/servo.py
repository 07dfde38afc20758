"""One emulated STS3215: its control table, factory values and motion (toward the goal
with torque on, along a scripted hand trajectory with torque off), and its faults."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

from teledemo.common.servo_emulator.calibration import ServoCalibration
from teledemo.common.servo_emulator.protocol import decode_sign_magnitude, encode_sign_magnitude

MODEL_NUMBER = 777  # STS3215, as both LeRobot and rustypot expect


RESOLUTION = 4096


MAX_SPEED = 3000.0
"""Ticks/s with Goal_Velocity 0: the STS3215's no-load speed (about 0.22 s per 60° at 7.4 V)."""


# The STS/SMS control table: name -> (address, size), as LeRobot's tables.py and rustypot
# declare it. Addresses 0..39 are EEPROM, 40.. SRAM.
CONTROL_TABLE: dict[str, tuple[int, int]] = {
    "Firmware_Major_Version": (0, 1),
    "Firmware_Minor_Version": (1, 1),
    "Model_Number": (3, 2),
    "ID": (5, 1),
    "Baud_Rate": (6, 1),
    "Return_Delay_Time": (7, 1),
    "Response_Status_Level": (8, 1),
    "Min_Position_Limit": (9, 2),
    "Max_Position_Limit": (11, 2),
    "Max_Temperature_Limit": (13, 1),
    "Max_Voltage_Limit": (14, 1),
    "Min_Voltage_Limit": (15, 1),
    "Max_Torque_Limit": (16, 2),
    "Phase": (18, 1),
    "Unloading_Condition": (19, 1),
    "LED_Alarm_Condition": (20, 1),
    "P_Coefficient": (21, 1),
    "D_Coefficient": (22, 1),
    "I_Coefficient": (23, 1),
    "Minimum_Startup_Force": (24, 2),
    "CW_Dead_Zone": (26, 1),
    "CCW_Dead_Zone": (27, 1),
    "Protection_Current": (28, 2),
    "Angular_Resolution": (30, 1),
    "Homing_Offset": (31, 2),
    "Operating_Mode": (33, 1),
    "Protective_Torque": (34, 1),
    "Protection_Time": (35, 1),
    "Overload_Torque": (36, 1),
    "Velocity_closed_loop_P_proportional_coefficient": (37, 1),
    "Over_Current_Protection_Time": (38, 1),
    "Velocity_closed_loop_I_integral_coefficient": (39, 1),
    "Torque_Enable": (40, 1),
    "Acceleration": (41, 1),
    "Goal_Position": (42, 2),
    "Goal_Time": (44, 2),
    "Goal_Velocity": (46, 2),
    "Torque_Limit": (48, 2),
    "Lock": (55, 1),
    "Present_Position": (56, 2),
    "Present_Velocity": (58, 2),
    "Present_Load": (60, 2),
    "Present_Voltage": (62, 1),
    "Present_Temperature": (63, 1),
    "Status": (65, 1),
    "Moving": (66, 1),
    "Present_Current": (69, 2),
    "Moving_Velocity_Threshold": (80, 1),
    "DTs": (81, 1),
    "Velocity_Unit_factor": (82, 1),
    "Hts": (83, 1),
    "Maximum_Velocity_Limit": (84, 1),
    "Maximum_Acceleration": (85, 1),
    "Acceleration_Multiplier": (86, 1),
}


SIGN_BITS = {"Homing_Offset": 11, "Goal_Position": 15, "Goal_Velocity": 15}


SIGN_BITS |= {"Present_Position": 15, "Present_Velocity": 15, "Present_Load": 10}


READ_ONLY = [(0, 5), (56, 71)]
"""Address ranges a write leaves alone: model and firmware, and the present-state block."""


# A factory STS3215 (12 V), before LeRobot's configure() writes its own settings.
FACTORY = {
    "Firmware_Major_Version": 3,
    "Firmware_Minor_Version": 10,
    "Model_Number": MODEL_NUMBER,
    "Baud_Rate": 0,  # 1 Mbaud
    "Return_Delay_Time": 0,
    "Response_Status_Level": 1,
    "Min_Position_Limit": 0,
    "Max_Position_Limit": RESOLUTION - 1,
    "Max_Temperature_Limit": 70,
    "Max_Voltage_Limit": 140,
    "Min_Voltage_Limit": 40,
    "Max_Torque_Limit": 1000,
    "Phase": 0x0C,
    "Unloading_Condition": 44,
    "LED_Alarm_Condition": 47,
    "P_Coefficient": 32,
    "D_Coefficient": 32,
    "I_Coefficient": 0,
    "Minimum_Startup_Force": 16,
    "CW_Dead_Zone": 1,
    "CCW_Dead_Zone": 1,
    "Protection_Current": 500,
    "Angular_Resolution": 1,
    "Protective_Torque": 20,
    "Protection_Time": 200,
    "Overload_Torque": 80,
    "Velocity_closed_loop_P_proportional_coefficient": 10,
    "Over_Current_Protection_Time": 200,
    "Velocity_closed_loop_I_integral_coefficient": 200,
    "Torque_Limit": 1000,
    "Present_Voltage": 120,
    "Present_Temperature": 30,
    "Moving_Velocity_Threshold": 2,
    "DTs": 5,
    "Velocity_Unit_factor": 1,
    "Maximum_Velocity_Limit": 254,
    "Maximum_Acceleration": 254,
    "Acceleration_Multiplier": 0,
}


BAUD_RATES = {0: 1_000_000, 1: 500_000, 2: 250_000, 3: 128_000, 4: 115_200, 5: 57_600}


BAUD_RATES |= {6: 38_400, 7: 19_200}


# A trajectory a human hand gives one servo: encoder ticks as a function of time (s) since
# the arm started.
HandTrajectory = Callable[[float], float]


class Servo:
    """One STS3215: its control table and the motion of its shaft."""

    def __init__(
        self,
        servo_id: int,
        calibration: ServoCalibration | None,
        position: float | None = None,
        hand: HandTrajectory | None = None,
    ) -> None:
        self.memory = bytearray(128)
        for name, value in FACTORY.items():
            self.set(name, value)
        self.set("ID", servo_id)
        if calibration is not None:
            self.set("Homing_Offset", calibration.homing_offset)
            self.set("Min_Position_Limit", calibration.range_min)
            self.set("Max_Position_Limit", calibration.range_max)
        self.hand = hand
        offset = self.get("Homing_Offset")
        if position is None:
            low, high = self.get("Min_Position_Limit"), self.get("Max_Position_Limit")
            position = (low + high) / 2 + offset
        self.encoder = float(hand(0.0) if hand else position)
        self.velocity = 0.0
        self.pending_write: tuple[int, bytes] | None = None
        self._refresh_present()
        self.set("Goal_Position", self.get("Present_Position"))

    @property
    def id(self) -> int:
        return self.memory[5]

    def get(self, name: str) -> int:
        addr, size = CONTROL_TABLE[name]
        raw = int.from_bytes(self.memory[addr : addr + size], "little")
        return decode_sign_magnitude(raw, SIGN_BITS[name]) if name in SIGN_BITS else raw

    def set(self, name: str, value: int) -> None:
        addr, size = CONTROL_TABLE[name]
        raw = encode_sign_magnitude(value, SIGN_BITS[name]) if name in SIGN_BITS else int(value)
        self.memory[addr : addr + size] = raw.to_bytes(size, "little")

    def read(self, addr: int, length: int) -> bytes:
        return bytes(self.memory[addr : addr + length])

    def write(self, addr: int, data: bytes) -> None:
        """A write as the firmware takes it: read-only bytes stay, torque on latches the goal."""
        torque_before = self.memory[40]
        for i, byte in enumerate(data):
            a = addr + i
            if a < len(self.memory) and not any(lo <= a < hi for lo, hi in READ_ONLY):
                self.memory[a] = byte
        if not torque_before and self.memory[40]:
            # Switching torque on holds the shaft where it is, not at a stale goal.
            self.set("Goal_Position", self.get("Present_Position"))
        self._refresh_present()

    def goal_encoder(self) -> float:
        goal = self.get("Goal_Position")
        low, high = self.get("Min_Position_Limit"), self.get("Max_Position_Limit")
        if low or high:
            goal = min(max(goal, low), high)
        return goal + self.get("Homing_Offset")

    def advance(self, elapsed_s: float, dt: float) -> None:
        """Move the shaft over `dt` seconds, ending `elapsed_s` after the arm started."""
        if self.memory[40] and self.get("Operating_Mode") == 0:
            self._servo_toward_goal(dt)
        elif self.hand is not None:
            before = self.encoder
            self.encoder = float(self.hand(elapsed_s))
            self.velocity = (self.encoder - before) / dt if dt > 0 else 0.0
        else:
            self.velocity = 0.0
        self._refresh_present()

    def _servo_toward_goal(self, dt: float) -> None:
        goal = self.goal_encoder()
        speed = abs(self.get("Goal_Velocity")) or MAX_SPEED
        accel = self.memory[41] * 100.0  # Acceleration, in 100 ticks/s²; 0 = no ramp
        steps = max(1, math.ceil(dt / 0.002))
        h = dt / steps
        for _ in range(steps):
            error = goal - self.encoder
            if abs(error) < 0.5 and abs(self.velocity) * h < 0.5:
                self.encoder, self.velocity = goal, 0.0
                return
            wanted = math.copysign(
                min(speed, math.sqrt(2 * accel * abs(error)) if accel else speed), error
            )
            if accel:
                dv = max(-accel * h, min(accel * h, wanted - self.velocity))
                self.velocity += dv
            else:
                self.velocity = wanted
            step = self.velocity * h
            if abs(step) >= abs(error) and math.copysign(1, step) == math.copysign(1, error):
                self.encoder, self.velocity = goal, 0.0
                return
            self.encoder += step

    def _refresh_present(self) -> None:
        present = round(self.encoder - self.get("Homing_Offset")) % RESOLUTION
        self.set("Present_Position", present)
        self.set("Present_Velocity", round(self.velocity))
        self.memory[66] = 1 if abs(self.velocity) > 0 else 0


@dataclasses.dataclass
class Fault:
    kind: str
    """`no_reply`, `corrupt_checksum` or `missing`."""
    ids: frozenset[int] | None
    """Servos it touches; None: all of them."""
    remaining: int | None
    """Status packets (for `missing`: instructions) it still spoils; None: until cleared."""


FAULT_KINDS = ("no_reply", "corrupt_checksum", "missing")
