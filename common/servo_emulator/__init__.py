"""Emulate a Feetech STS3215 servo bus (an SO-101 arm) on a pseudo-terminal.

`teledemo emulate-arm` (tools/emulate_arm.py) serves one arm (or a leader and a follower) on ptys behind stable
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

One module a job: protocol (packets), servo (one STS3215), calibration, arm (six servos
on a pty), scripts (how a leader moves) and process (an arm in a process of its own).
"""

from teledemo.common.servo_emulator.arm import EmulatedArm
from teledemo.common.servo_emulator.calibration import (
    SO101_CALIBRATION,
    SO101_MOTORS,
    ServoCalibration,
    lerobot_calibration,
    write_lerobot_calibration,
)
from teledemo.common.servo_emulator.process import (
    HARDWARE_PRIORITY,
    ArmProcess,
    run_as_hardware,
    serve_arm,
)
from teledemo.common.servo_emulator.protocol import (
    ACTION,
    BROADCAST_ID,
    BYTE_TIME_S,
    PING,
    READ,
    REG_WRITE,
    SYNC_READ,
    SYNC_WRITE,
    WRITE,
    checksum,
    decode_sign_magnitude,
    encode_sign_magnitude,
    instruction_packet,
    split_packets,
    status_packet,
)
from teledemo.common.servo_emulator.scripts import (
    SCRIPTS,
    STEP_PERIOD_S,
    STEP_SPREAD_S,
    STEP_TICKS,
    leader_arm,
    step_script,
    step_time_s,
    step_times_s,
    still_script,
    sweep_script,
    wave_script,
)
from teledemo.common.servo_emulator.servo import (
    BAUD_RATES,
    CONTROL_TABLE,
    FACTORY,
    FAULT_KINDS,
    MAX_SPEED,
    MODEL_NUMBER,
    READ_ONLY,
    RESOLUTION,
    SIGN_BITS,
    Fault,
    HandTrajectory,
    Servo,
)

__all__ = [
    "ACTION",
    "ArmProcess",
    "BAUD_RATES",
    "BROADCAST_ID",
    "BYTE_TIME_S",
    "CONTROL_TABLE",
    "EmulatedArm",
    "FACTORY",
    "FAULT_KINDS",
    "Fault",
    "HARDWARE_PRIORITY",
    "HandTrajectory",
    "MAX_SPEED",
    "MODEL_NUMBER",
    "PING",
    "READ",
    "READ_ONLY",
    "REG_WRITE",
    "RESOLUTION",
    "SCRIPTS",
    "SIGN_BITS",
    "SO101_CALIBRATION",
    "SO101_MOTORS",
    "STEP_PERIOD_S",
    "STEP_SPREAD_S",
    "STEP_TICKS",
    "SYNC_READ",
    "SYNC_WRITE",
    "Servo",
    "ServoCalibration",
    "WRITE",
    "checksum",
    "decode_sign_magnitude",
    "encode_sign_magnitude",
    "instruction_packet",
    "leader_arm",
    "lerobot_calibration",
    "run_as_hardware",
    "serve_arm",
    "split_packets",
    "status_packet",
    "step_script",
    "step_time_s",
    "step_times_s",
    "still_script",
    "sweep_script",
    "wave_script",
    "write_lerobot_calibration",
]
