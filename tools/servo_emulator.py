"""Emulate a Feetech STS3215 servo bus (an SO-101 arm) on a pseudo-terminal.

`teledemo emulate-arm` serves one arm (or a leader and a follower) on ptys behind stable
symlinks, so LeRobot's own `FeetechMotorsBus` / `SerialMotorsBus` (scservo_sdk in 0.4.4,
rustypot in 0.7.1) opens the symlink as it would a USB adapter at 1 Mbaud. It speaks the
Feetech protocol (Dynamixel protocol 1 framing): ping, read, write, reg write / action, sync
read, sync write and broadcast ping, with status packets and checksums. Each servo keeps the
STS3215 control table (model 777, sign-magnitude homing offset and positions, limits, torque,
lock, PID, ...). With torque on, the present position moves toward the goal at a bounded speed
and acceleration; with torque off, a leader's servos follow a scripted human trajectory.

Timing: a reply is written whole when its last byte would have reached the adapter on a real
1 Mbaud bus: the request's arrival plus 10 µs per byte of request and reply plus the servo's
Return_Delay_Time (2 µs units). The emulator sleeps only for what its own processing has not
already used, so replies are never early and never waited on per byte.

Faults (`EmulatedArm.set_fault`): `no_reply` (servos act but their status packets are lost),
`corrupt_checksum` (status packets with a wrong checksum), `missing` (servos gone from the bus);
`unplug()` closes the pty and removes the symlink, `replug()` opens a new pty at the same path.
The servos keep their registers across an unplug: only the port goes, as with a USB cable.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import fcntl
import json
import math
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import tty
from collections.abc import Callable, Iterable, Mapping
from multiprocessing.connection import Connection
from pathlib import Path

# Instructions (Feetech protocol 0, the Dynamixel protocol 1 framing).
PING, READ, WRITE, REG_WRITE, ACTION, SYNC_READ, SYNC_WRITE = (
    0x01,
    0x02,
    0x03,
    0x04,
    0x05,
    0x82,
    0x83,
)
BROADCAST_ID = 0xFE

BYTE_TIME_S = 10e-6
"""One byte on the wire at 1 Mbaud: 8 data bits plus start and stop."""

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


def encode_sign_magnitude(value: int, sign_bit: int) -> int:
    magnitude = min(abs(int(value)), (1 << sign_bit) - 1)
    return magnitude | (1 << sign_bit) if value < 0 else magnitude


def decode_sign_magnitude(raw: int, sign_bit: int) -> int:
    magnitude = raw & ((1 << sign_bit) - 1)
    return -magnitude if raw & (1 << sign_bit) else magnitude


def checksum(body: bytes | bytearray) -> int:
    """Feetech checksum: the inverted low byte of the sum of ID..last parameter."""
    return ~sum(body) & 0xFF


def instruction_packet(servo_id: int, instruction: int, params: bytes = b"") -> bytes:
    """An instruction packet as a host sends it (tests and benches use it to probe)."""
    body = bytes([servo_id, len(params) + 2, instruction]) + params
    return b"\xff\xff" + body + bytes([checksum(body)])


def status_packet(servo_id: int, error: int, params: bytes = b"", corrupt: bool = False) -> bytes:
    """A servo's status packet: FF FF ID LEN ERR PARAMS CHK, LEN = len(PARAMS) + 2."""
    body = bytes([servo_id, len(params) + 2, error]) + params
    return b"\xff\xff" + body + bytes([checksum(body) ^ (0xFF if corrupt else 0)])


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


class EmulatedArm:
    """An arm of STS3215 servos on one emulated bus, behind the symlink `path`.

    `start()` opens the pty and serves it from a thread until `stop()`. `hands` makes servos
    follow a human trajectory while their torque is off (a leader arm). Every goal a host
    writes is logged in `goal_writes` (stamped when the write arrived) and every
    Present_Position a host reads in `position_reads` (stamped when the answer was written),
    each as (time.monotonic_ns(), {id: present-position ticks}).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        ids: Iterable[int] = range(1, 7),
        calibration: Mapping[int, ServoCalibration] | None = SO101_CALIBRATION,
        hands: Mapping[int, HandTrajectory] | None = None,
        positions: Mapping[int, float] | None = None,
        log_size: int = 200_000,
    ) -> None:
        """`calibration` None leaves the servos as from the factory (offset 0, full range).
        `positions`: encoder ticks to start at (default: the middle of each range)."""
        self.path = Path(path)
        self.servos = {
            i: Servo(
                i,
                calibration.get(i) if calibration else None,
                (positions or {}).get(i),
                (hands or {}).get(i),
            )
            for i in ids
        }
        self.goal_writes: collections.deque[tuple[int, dict[int, int]]] = collections.deque(
            maxlen=log_size
        )
        self.position_reads: collections.deque[tuple[int, dict[int, int]]] = collections.deque(
            maxlen=log_size
        )
        self.requests = 0
        self._faults: list[Fault] = []
        self._baud: int | None = None
        self._lock = threading.Lock()
        self.started_ns = time.monotonic_ns()
        """When the hands' trajectories start (time.monotonic_ns())."""
        self._t0 = self.started_ns / 1e9
        self._last_advance = self._t0
        self._master: int | None = None
        self._wake_r, self._wake_w = -1, -1
        self._thread: threading.Thread | None = None
        self._commands: collections.deque[tuple[str, threading.Event]] = collections.deque()
        self._stopping = False

    # -- control, from any thread ---------------------------------------------------------

    def start(self) -> EmulatedArm:
        self._wake_r, self._wake_w = os.pipe()
        self._open_port()
        self._thread = threading.Thread(
            target=self._serve, name=f"servo-bus {self.path.name}", daemon=True
        )
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._thread is None:
            return
        self._stopping = True
        os.write(self._wake_w, b"x")
        self._thread.join(timeout=5)
        self._thread = None
        self._close_port()
        os.close(self._wake_r)
        os.close(self._wake_w)

    def __enter__(self) -> EmulatedArm:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def unplug(self) -> None:
        """The port vanishes: the pty is closed (the host's reads and writes fail) and the
        symlink removed."""
        self._command("unplug")

    def replug(self) -> None:
        """The port returns: a new pty behind the same symlink."""
        self._command("replug")

    @property
    def plugged(self) -> bool:
        return self._master is not None

    @property
    def device(self) -> str | None:
        """The pty slave the symlink points at now, None while unplugged."""
        return os.readlink(self.path) if self.plugged else None

    def set_fault(
        self, kind: str, ids: Iterable[int] | None = None, count: int | None = None
    ) -> None:
        """Inject a fault on `ids` (None: every servo) for `count` status packets (None:
        until `clear_faults()`)."""
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault {kind!r}: one of {', '.join(FAULT_KINDS)}")
        with self._lock:
            self._faults.append(Fault(kind, frozenset(ids) if ids is not None else None, count))

    def clear_faults(self) -> None:
        with self._lock:
            self._faults.clear()

    def present_positions(self) -> dict[int, int]:
        """Each servo's Present_Position now, in ticks."""
        with self._lock:
            self._advance(time.monotonic())
            return {i: s.get("Present_Position") for i, s in self.servos.items()}

    def register(self, servo_id: int, name: str) -> int:
        with self._lock:
            self._advance(time.monotonic())
            return self.servos[servo_id].get(name)

    # -- the bus, in the serving thread ---------------------------------------------------

    def handle(
        self, packet: bytes, now_ns: int | None = None, baud: int | None = None
    ) -> list[bytes]:
        """Carry out one instruction packet (checksum already verified) sent at `baud` (None:
        whatever the servos are set to); return the status packets the servos send back, in
        bus order. A servo set to another baud rate sees noise, not a packet."""
        now_ns = time.monotonic_ns() if now_ns is None else now_ns
        with self._lock:
            self._baud = baud
            self.requests += 1
            self._advance(now_ns / 1e9)
            return self._handle(packet, now_ns)

    def _handle(self, packet: bytes, now_ns: int) -> list[bytes]:
        target, instruction, params = packet[2], packet[4], packet[5:-1]
        if instruction == SYNC_WRITE:
            addr, length = params[0], params[1]
            goals: dict[int, int] = {}
            for k in range(2, len(params) - length + 1, length + 1):
                servo = self._present(params[k])
                if servo is not None:
                    data = params[k + 1 : k + 1 + length]
                    servo.write(addr, data)
                    if addr <= 42 < addr + length:
                        goals[servo.id] = servo.get("Goal_Position")
            if goals:
                self.goal_writes.append((now_ns, goals))
            return []
        if instruction == SYNC_READ:
            addr, length = params[0], params[1]
            replies, values = [], {}
            for servo_id in params[2:]:
                servo = self._present(servo_id)
                if servo is None:
                    continue
                if addr <= 56 and addr + length >= 58:
                    values[servo_id] = servo.get("Present_Position")
                replies.append(self._status(servo, servo.read(addr, length)))
            if values:
                self.position_reads.append((now_ns, values))
            return [r for r in replies if r]
        if target == BROADCAST_ID:
            servos = [s for s in (self._present(i) for i in list(self.servos)) if s is not None]
            if instruction == PING:  # a scan: every servo answers, in id order
                return [r for s in servos if (r := self._status(s))]
            for servo in servos:
                self._execute(servo, instruction, params, now_ns)
            return []
        servo = self._present(target)
        if servo is None:
            return []
        reply_id = servo.id
        reply = self._execute(servo, instruction, params, now_ns)
        if reply is None:
            return []
        level = servo.get("Response_Status_Level")
        if instruction not in (PING, READ) and level == 0:
            return []
        status = self._status(servo, reply, reply_id)
        return [status] if status else []

    def _execute(self, servo: Servo, instruction: int, params: bytes, now_ns: int) -> bytes | None:
        """One servo's part of an instruction; the parameters of its status, None if it sends
        none (an instruction it does not know)."""
        if instruction == PING:
            return b""
        if instruction == READ:
            addr, length = params[0], params[1]
            if addr <= 56 and addr + length >= 58:
                self.position_reads.append((now_ns, {servo.id: servo.get("Present_Position")}))
            return servo.read(addr, length)
        if instruction == WRITE:
            servo_id = servo.id
            servo.write(params[0], params[1:])
            if params[0] <= 42 < params[0] + len(params) - 1:
                self.goal_writes.append((now_ns, {servo.id: servo.get("Goal_Position")}))
            if servo.id != servo_id:  # a new ID; the status still comes from the old one
                self.servos[servo.id] = self.servos.pop(servo_id)
            return b""
        if instruction == REG_WRITE:
            servo.pending_write = (params[0], bytes(params[1:]))
            return b""
        if instruction == ACTION:
            if servo.pending_write is not None:
                addr, data = servo.pending_write
                servo.pending_write = None
                servo.write(addr, data)
                if addr <= 42 < addr + len(data):
                    self.goal_writes.append((now_ns, {servo.id: servo.get("Goal_Position")}))
            return b""
        return None

    def _present(self, servo_id: int) -> Servo | None:
        """The servo `servo_id` if it is on the bus and not faulted out."""
        servo = self.servos.get(servo_id)
        if servo is None or self._fault("missing", servo_id):
            return None
        if self._baud is not None and BAUD_RATES.get(servo.get("Baud_Rate")) != self._baud:
            return None
        return servo

    def _fault(self, kind: str, servo_id: int) -> bool:
        for fault in self._faults:
            if fault.kind == kind and (fault.ids is None or servo_id in fault.ids):
                if fault.remaining is not None:
                    fault.remaining -= 1
                    if fault.remaining <= 0:
                        self._faults.remove(fault)
                return True
        return False

    def _status(self, servo: Servo, params: bytes = b"", reply_id: int | None = None) -> bytes:
        """The servo's status packet, from `reply_id` (default: its id), spoiled as the faults
        say (empty: lost)."""
        if self._fault("no_reply", servo.id):
            return b""
        corrupt = self._fault("corrupt_checksum", servo.id)
        return status_packet(servo.id if reply_id is None else reply_id, 0, params, corrupt)

    def _advance(self, now: float) -> None:
        dt = now - self._last_advance
        if dt < 0:
            return
        self._last_advance = now
        for servo in self.servos.values():
            servo.advance(now - self._t0, dt)

    # -- the pty --------------------------------------------------------------------------

    def _command(self, name: str) -> None:
        done = threading.Event()
        self._commands.append((name, done))
        os.write(self._wake_w, b"x")
        if not done.wait(timeout=5):
            raise TimeoutError(f"emulated bus {self.path} did not {name}")

    def _open_port(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        device = os.ttyname(slave)
        # The host opens the slave itself; holding it open here would keep an exclusive
        # lock (TIOCEXCL, set by rustypot) alive across the host's reconnects.
        os.close(slave)
        os.set_blocking(master, False)
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        tmp.unlink(missing_ok=True)
        os.symlink(device, tmp)
        os.replace(tmp, self.path)
        self._master = master

    def _close_port(self) -> None:
        if self._master is None:
            return
        self.path.unlink(missing_ok=True)
        os.close(self._master)
        self._master = None

    def _host_baud(self) -> int | None:
        """The baud rate the host set on its end of the pty (None if it cannot be read).
        TCGETS2 gives the rate as a number, custom rates (BOTHER: 250k, 128k) included."""
        try:
            termios2 = fcntl.ioctl(self._master, _TCGETS2, bytes(44))
        except OSError:
            return None
        return struct.unpack_from("I", termios2, 40)[0]

    def _serve(self) -> None:
        buffer = bytearray()
        while not self._stopping:
            while self._commands:
                name, done = self._commands.popleft()
                if name == "unplug":
                    self._close_port()
                    buffer.clear()
                elif name == "replug" and self._master is None:
                    self._open_port()
                done.set()
            fds = [self._wake_r] + ([self._master] if self._master is not None else [])
            ready, _, broken = select.select(fds, [], fds, 1.0)
            if self._wake_r in ready:
                os.read(self._wake_r, 64)
            if self._master is None or self._master not in ready + broken:
                continue
            try:
                chunk = os.read(self._master, 4096)
            except BlockingIOError:
                continue
            except OSError:  # no host has the port open: wait for one
                time.sleep(0.002)
                continue
            arrived = time.monotonic()
            buffer += chunk
            for packet in _split_packets(buffer):
                self._answer(packet, arrived)

    def _answer(self, packet: bytes, arrived: float) -> None:
        arrived_ns = int(arrived * 1e9)
        replies = self.handle(packet, arrived_ns, self._host_baud())
        if not replies:
            return
        reply = b"".join(replies)
        first = next(iter(self.servos.values()), None)
        delay = 2e-6 * (first.get("Return_Delay_Time") if first else 0)
        due = arrived + (len(packet) + len(reply)) * BYTE_TIME_S + delay
        wait = due - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        try:
            os.write(self._master, reply)
        except OSError:
            return  # the host closed the port between its request and our reply
        with self._lock:
            # A position read is stamped with when its answer went out, not when it came.
            if self.position_reads and self.position_reads[-1][0] == arrived_ns:
                self.position_reads[-1] = (time.monotonic_ns(), self.position_reads[-1][1])


_TCGETS2 = 0x802C542A  # Linux ioctl: struct termios2 (44 bytes), c_ospeed at offset 40


def _split_packets(buffer: bytearray) -> list[bytes]:
    """Take every complete, well-formed instruction packet off the front of `buffer`; bytes
    that cannot start one, and packets with a wrong checksum, are dropped as a servo's parser
    drops them. An incomplete packet stays for the next read."""
    packets = []
    while True:
        start = buffer.find(b"\xff\xff")
        if start < 0:
            del buffer[: max(0, len(buffer) - 1)]
            return packets
        del buffer[:start]
        if len(buffer) < 4:
            return packets
        if buffer[2] == 0xFF:  # FF FF FF ...: the header starts one byte later
            del buffer[0]
            continue
        total = buffer[3] + 4
        if buffer[3] < 2:
            del buffer[:2]
            continue
        if len(buffer) < total:
            return packets
        packet = bytes(buffer[:total])
        del buffer[:total]
        if checksum(packet[2:-1]) == packet[-1]:
            packets.append(packet)


# -- scripted hands: a leader arm moved by a person -----------------------------------------


def _centre_and_span(cal: ServoCalibration) -> tuple[float, float]:
    return (cal.range_min + cal.range_max) / 2, cal.range_max - cal.range_min


def still_script(calibration: Mapping[int, ServoCalibration]) -> dict[int, HandTrajectory]:
    """Hands that hold every joint in the middle of its range."""
    hands = {}
    for servo_id, cal in calibration.items():
        centre, _ = _centre_and_span(cal)
        hands[servo_id] = lambda t, e=centre + cal.homing_offset: e
    return hands


def wave_script(calibration: Mapping[int, ServoCalibration]) -> dict[int, HandTrajectory]:
    """Hands that swing each joint from the middle of its range, a sine of a quarter of the
    range (at most 600 ticks, about 53°) with a period of 3 s + 0.5 s per servo id: smooth,
    at most about 1300 ticks/s, like an operator moving the leader steadily."""
    hands = {}
    for servo_id, cal in calibration.items():
        centre, span = _centre_and_span(cal)
        amplitude = min(span / 4, 600.0)
        omega = 2 * math.pi / (3.0 + 0.5 * servo_id)
        base = centre + cal.homing_offset
        hands[servo_id] = lambda t, b=base, a=amplitude, w=omega: b + a * math.sin(w * t)
    return hands


def sweep_script(calibration: Mapping[int, ServoCalibration]) -> dict[int, HandTrajectory]:
    """Hands that sweep each joint back and forth at a constant 400 ticks/s over a quarter of
    its range (at most 600 ticks), each joint a fraction of a sweep behind the one before:
    some joint is always moving, so every read of the arm differs from the one 10 ms earlier
    (what `bench leader-follower` needs to tell which read a follower goal came from)."""
    hands = {}
    for servo_id, cal in calibration.items():
        centre, span = _centre_and_span(cal)
        amplitude = min(span / 4, 600.0)
        period = 4 * amplitude / 400.0
        phase = period * (servo_id - 1) / (2 * len(calibration))
        base = centre + cal.homing_offset

        def hand(t: float, b=base, a=amplitude, p=period, f=phase) -> float:
            x = ((t + f) / p) % 1.0  # triangle: centre, up to +a, down to -a, back
            return b + a * (4 * x if x < 0.25 else 2 - 4 * x if x < 0.75 else 4 * x - 4)

        hands[servo_id] = hand
    return hands


SCRIPTS: dict[str, Callable[[Mapping[int, ServoCalibration]], dict[int, HandTrajectory]]] = {
    "wave": wave_script,
    "sweep": sweep_script,
    "still": still_script,
}
"""Named human trajectories for a leader arm, built from its calibration."""


def leader_arm(
    path: str | os.PathLike,
    script: str = "wave",
    calibration: Mapping[int, ServoCalibration] = SO101_CALIBRATION,
    **kwargs,
) -> EmulatedArm:
    """An SO-101 leader: torque off, its joints moved by the named script."""
    if script not in SCRIPTS:
        raise ValueError(f"unknown leader script {script!r}: one of {', '.join(SCRIPTS)}")
    return EmulatedArm(path, calibration=calibration, hands=SCRIPTS[script](calibration), **kwargs)


# -- an arm served from a process of its own ------------------------------------------------


HARDWARE_PRIORITY = 70
"""SCHED_FIFO priority of an emulator, above every process of a rig (launch.yaml's highest
is 60): the servos it stands for have processors of their own, so a real-time process
waiting on them (LeRobot's bus code polls for the reply) must not starve them."""


def run_as_hardware(reset_on_fork: bool = False) -> bool:
    """Take HARDWARE_PRIORITY (for the calling thread and those it starts) where the OS
    allows; else stay a normal process, as the rig's may be too. True if it was taken.
    With `reset_on_fork` the threads and processes it starts from then on run normal."""
    policy = os.SCHED_FIFO | (os.SCHED_RESET_ON_FORK if reset_on_fork else 0)
    try:
        os.sched_setscheduler(0, policy, os.sched_param(HARDWARE_PRIORITY))
        return True
    except OSError:
        return False


def _serve_arm(conn: Connection) -> None:
    """The child of `ArmProcess`: serves the arm and carries out its parent's calls until
    it says stop or goes away."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent's Ctrl-C is the parent's
    run_as_hardware()
    path, script, kwargs = conn.recv()
    arm = (leader_arm(path, script, **kwargs) if script else EmulatedArm(path, **kwargs)).start()
    conn.send(arm.started_ns)
    while True:
        try:
            name, args = conn.recv()
        except EOFError:
            break
        if name == "stop":
            break
        try:
            value = getattr(arm, name)
            conn.send(("ok", value(*args) if callable(value) else list(value)))
        except Exception as exc:  # handed back to the caller, raised there
            conn.send(("error", exc))
    arm.stop()
    conn.send(("ok", None))


class ArmProcess:
    """An `EmulatedArm` served from a process of its own, with the same controls: the
    emulator then shares no interpreter lock with the code under test, whose timing stays
    its own. `script` names a leader's hand trajectory (`SCRIPTS`); None: a follower."""

    def __init__(self, path: str | os.PathLike, script: str | None = None, **kwargs) -> None:
        self.path = Path(path)
        self._setup = (str(self.path), script, kwargs)
        self._conn: Connection | None = None
        self._process: subprocess.Popen | None = None
        self._lock = threading.Lock()

    def start(self) -> ArmProcess:
        ours, theirs = socket.socketpair()
        self._process = subprocess.Popen(
            [sys.executable, "-m", __name__, "--control-fd", str(theirs.fileno())],
            pass_fds=[theirs.fileno()],
        )
        theirs.close()
        self._conn = Connection(ours.detach())
        self._conn.send(self._setup)
        if not self._conn.poll(30):
            raise TimeoutError(f"emulated arm at {self.path} did not start")
        self.started_ns: int = self._conn.recv()
        """When the hands' trajectories start (time.monotonic_ns(), the same clock here)."""
        return self

    def stop(self) -> None:
        if self._process is None:
            return
        if self._process.poll() is None:
            try:
                self._call("stop")
            except (EOFError, OSError):
                pass
        try:
            self._process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()
        self._conn.close()
        self._process = None

    def __enter__(self) -> ArmProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _call(self, name: str, *args):
        with self._lock:
            self._conn.send((name, args))
            status, value = self._conn.recv()
        if status == "error":
            raise value
        return value

    def unplug(self) -> None:
        self._call("unplug")

    def replug(self) -> None:
        self._call("replug")

    def set_fault(
        self, kind: str, ids: Iterable[int] | None = None, count: int | None = None
    ) -> None:
        self._call("set_fault", kind, None if ids is None else list(ids), count)

    def clear_faults(self) -> None:
        self._call("clear_faults")

    def present_positions(self) -> dict[int, int]:
        return self._call("present_positions")

    def register(self, servo_id: int, name: str) -> int:
        return self._call("register", servo_id, name)

    @property
    def device(self) -> str | None:
        return os.readlink(self.path) if self.path.is_symlink() else None

    @property
    def goal_writes(self) -> list[tuple[int, dict[int, int]]]:
        """The arm's goal write log so far (a copy)."""
        return self._call("goal_writes")

    @property
    def position_reads(self) -> list[tuple[int, dict[int, int]]]:
        """The arm's Present_Position read log so far (a copy)."""
        return self._call("position_reads")


# -- `teledemo emulate-arm` -----------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--arm", choices=["so101", "so100"], default="so101", help="arm to emulate (six STS3215)"
    )
    parser.add_argument(
        "--role",
        choices=["follower", "leader", "pair"],
        default="pair",
        help="a follower, a leader, or both (default: %(default)s)",
    )
    parser.add_argument(
        "--dir", default=".", help="folder for the port symlinks `follower` and `leader`"
    )
    parser.add_argument(
        "--script",
        choices=sorted(SCRIPTS),
        default="wave",
        help="how the emulated hand moves the leader (default: %(default)s)",
    )
    parser.add_argument(
        "--calibration-dir",
        help="also write LeRobot calibration files matching the emulated servos here (use it as "
        "HF_LEROBOT_CALIBRATION): robots/so_follower/ID.json and teleoperators/so_leader/ID.json",
    )
    parser.add_argument("--robot-id", default="emulated_follower", help="follower calibration id")
    parser.add_argument("--teleop-id", default="emulated_leader", help="leader calibration id")


def run(args: argparse.Namespace) -> int:
    run_as_hardware()
    folder = Path(args.dir)
    folder.mkdir(parents=True, exist_ok=True)
    roles = ["follower", "leader"] if args.role == "pair" else [args.role]
    arms = []
    for role in roles:
        path = folder / role
        arm = leader_arm(path, args.script) if role == "leader" else EmulatedArm(path)
        arms.append((role, arm.start()))
    if args.calibration_dir:
        root = Path(args.calibration_dir)
        for role in roles:
            kind, name, ident = (
                ("robots", "so_follower", args.robot_id)
                if role == "follower"
                else ("teleoperators", "so_leader", args.teleop_id)
            )
            written = write_lerobot_calibration(root / kind / name / f"{ident}.json")
            print(f"calibration: {written}", flush=True)
    for role, arm in arms:
        print(f"{role}: {arm.path.absolute()} -> {arm.device}", flush=True)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(0.5):
        pass
    for _, arm in arms:
        arm.stop()
    return 0


if __name__ == "__main__":  # the process of an ArmProcess
    from teledemo.tools.servo_emulator import _serve_arm as serve

    serve(Connection(int(sys.argv[sys.argv.index("--control-fd") + 1])))
