"""The emulated Feetech bus against LeRobot's own SO-101 code, unchanged: SOFollower and
SOLeader over FeetechMotorsBus (scservo_sdk, LeRobot 0.4.4) or SerialMotorsBus (rustypot,
LeRobot 0.7.1), whichever this interpreter has. Plus the wire protocol itself, byte by byte."""

from __future__ import annotations

import os
import termios
import time
from importlib.metadata import version

import pytest

from teledemo.common.servo_emulator import (
    ACTION,
    PING,
    READ,
    REG_WRITE,
    SYNC_READ,
    SYNC_WRITE,
    WRITE,
    EmulatedArm,
    checksum,
    instruction_packet,
    status_packet,
)
from tests.servo_rig import (
    CALIBRATION,
    RigCalibration,
    angle_error_deg,
    leader_positions,
    ticks_to_lerobot,
)

from .harness import wait_until

LEROBOT_0_4 = version("lerobot").startswith("0.4.")
JOINTS = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]


def wait_for(condition, timeout: float, what: str):
    return wait_until(what, condition, timeout, between=lambda: time.sleep(0.01))


def follower(port, rig: RigCalibration, **config):
    from lerobot.robots.so_follower import SO101Follower, SO101FollowerConfig

    return SO101Follower(
        SO101FollowerConfig(
            port=str(port), id=rig.follower_id, calibration_dir=rig.follower_dir, **config
        )
    )


def leader(port, rig: RigCalibration):
    from lerobot.teleoperators.so_leader import SO101Leader, SO101LeaderConfig

    return SO101Leader(
        SO101LeaderConfig(port=str(port), id=rig.leader_id, calibration_dir=rig.leader_dir)
    )


def as_lerobot(positions: dict[int, int]) -> dict[str, float]:
    return {f"{JOINTS[i - 1]}.pos": ticks_to_lerobot(i, v) for i, v in positions.items()}


def assert_close(got: dict[str, float], expected: dict[str, float], tolerance: float) -> None:
    assert set(got) == set(expected)
    for key in expected:
        assert angle_error_deg(got[key], expected[key]) <= tolerance, (key, got, expected)


# -- the wire protocol, without LeRobot ---------------------------------------------------


def test_packets_checksums_and_status():
    arm = EmulatedArm("/nonexistent/bus", ids=[1, 2], calibration=CALIBRATION)
    ping = instruction_packet(1, PING)
    assert ping == bytes([0xFF, 0xFF, 1, 2, PING, ~(1 + 2 + PING) & 0xFF])
    assert arm.handle(ping) == [status_packet(1, 0)]
    assert arm.handle(instruction_packet(3, PING)) == []  # no servo 3 on this bus

    model = arm.handle(instruction_packet(2, READ, bytes([3, 2])))[0]
    assert model[:5] == bytes([0xFF, 0xFF, 2, 4, 0])
    assert int.from_bytes(model[5:7], "little") == 777
    assert model[-1] == checksum(model[2:-1])

    # Homing offset -1470 is sign-magnitude with bit 11 as its sign.
    offset = arm.handle(instruction_packet(1, READ, bytes([31, 2])))[0]
    assert int.from_bytes(offset[5:7], "little") == 1470 | 0x800

    # Sync write: no status; sync read: one status per servo asked, in the order asked.
    goals = (
        bytes([42, 2, 2]) + (2100).to_bytes(2, "little") + bytes([1]) + (2000).to_bytes(2, "little")
    )
    assert arm.handle(instruction_packet(0xFE, SYNC_WRITE, goals)) == []
    assert arm.register(1, "Goal_Position") == 2000
    replies = arm.handle(instruction_packet(0xFE, SYNC_READ, bytes([42, 2, 2, 1])))
    assert [r[2] for r in replies] == [2, 1]
    assert [int.from_bytes(r[5:7], "little") for r in replies] == [2100, 2000]

    # A write is acknowledged; a broadcast write is not; Model_Number is read-only.
    assert arm.handle(instruction_packet(1, WRITE, bytes([3, 0, 0]))) == [status_packet(1, 0)]
    assert arm.register(1, "Model_Number") == 777
    assert arm.handle(instruction_packet(0xFE, WRITE, bytes([7, 5]))) == []
    assert arm.register(2, "Return_Delay_Time") == 5


def test_dynamics_bounded_speed_only_with_torque():
    arm = EmulatedArm("/nonexistent/bus", ids=[1], calibration=CALIBRATION)
    start = arm.register(1, "Present_Position")
    target = start + 1000
    goal = bytes([42]) + target.to_bytes(2, "little")
    t0 = time.monotonic_ns()
    arm.handle(instruction_packet(1, WRITE, goal), t0)
    arm.handle(instruction_packet(1, PING), t0 + 500_000_000)
    assert arm.register(1, "Present_Position") == start  # torque off: the goal does nothing

    arm.handle(instruction_packet(1, WRITE, bytes([41, 254])), t0)  # acceleration 25400 ticks/s²
    arm.handle(instruction_packet(1, WRITE, bytes([40, 1])), t0)  # torque on: holds where it is
    assert arm.register(1, "Goal_Position") == start
    arm.handle(instruction_packet(1, WRITE, goal), t0)
    arm.servos[1].advance(0, 0.1)
    moved = arm.servos[1].get("Present_Position") - start
    assert 0 < moved < 0.1 * 3000  # on its way, no faster than the top speed
    arm.servos[1].advance(0, 1.0)
    assert arm.servos[1].get("Present_Position") == target


# -- LeRobot's SO-101 against the emulated bus --------------------------------------------


@pytest.mark.slow
@pytest.mark.lerobot
def test_follower_connects_calibrated_and_observes(emulated_follower, calibration_dir):
    robot = follower(emulated_follower.path, calibration_dir)
    robot.connect(calibrate=False)
    try:
        assert robot.is_calibrated
        observation = robot.get_observation()
        assert_close(observation, as_lerobot(emulated_follower.present_positions()), 0.1)
        # configure() ran: position mode, LeRobot's PID and acceleration, torque on, locked.
        for servo_id in range(1, 7):
            assert emulated_follower.register(servo_id, "Torque_Enable") == 1
            assert emulated_follower.register(servo_id, "Lock") == 1
            assert emulated_follower.register(servo_id, "Operating_Mode") == 0
            assert emulated_follower.register(servo_id, "P_Coefficient") == 16
            assert emulated_follower.register(servo_id, "Acceleration") == 254
            assert emulated_follower.register(servo_id, "Return_Delay_Time") == 0
        assert emulated_follower.register(6, "Max_Torque_Limit") == 500
    finally:
        robot.disconnect()
    assert emulated_follower.register(1, "Torque_Enable") == 0  # disconnect frees the arm


@pytest.mark.lerobot
def test_factory_servos_are_not_calibrated(tmp_path, calibration_dir):
    with EmulatedArm(tmp_path / "factory", calibration=None) as arm:
        robot = follower(arm.path, calibration_dir)
        robot.connect(calibrate=False)
        try:
            assert not robot.is_calibrated
        finally:
            robot.disconnect()


@pytest.mark.slow
@pytest.mark.lerobot
def test_send_action_moves_the_servos_over_time(emulated_follower, calibration_dir):
    robot = follower(emulated_follower.path, calibration_dir)
    robot.connect(calibrate=False)
    try:
        start = robot.get_observation()
        goal = {
            key: value + (30.0 if key != "gripper.pos" else 20.0) for key, value in start.items()
        }
        sent = robot.send_action(goal)
        assert sent == goal
        # A sync write has no reply: the emulator logs it once it has read it off the port.
        writes = wait_for(lambda: emulated_follower.goal_writes, 1.0, "the goal write")
        assert set(writes[-1][1]) == set(range(1, 7))
        first = robot.get_observation()
        # 30° is about 340 ticks: at most 3000 ticks/s, it takes longer than 0.1 s.
        assert angle_error_deg(first["shoulder_pan.pos"], start["shoulder_pan.pos"]) < 20
        wait_for(
            lambda: all(
                angle_error_deg(v, goal[k]) < 0.2 for k, v in robot.get_observation().items()
            ),
            3.0,
            "the follower to reach its goal",
        )
    finally:
        robot.disconnect()


@pytest.mark.slow
@pytest.mark.lerobot
def test_leader_get_action_follows_the_script(emulated_leader, calibration_dir):
    teleop = leader(emulated_leader.path, calibration_dir)
    teleop.connect(calibrate=False)
    try:
        assert teleop.is_calibrated
        assert emulated_leader.register(1, "Torque_Enable") == 0  # a leader is moved by hand
        actions = []
        asked = time.monotonic_ns()
        for _ in range(20):
            actions.append(teleop.get_action())
            time.sleep(0.05)
        reads = emulated_leader.position_reads[-20:]
        assert len(reads) == 20
        previous_stamps = [asked] + [stamp for stamp, _ in reads[:-1]]
        for action, previous, (stamp, answered) in zip(
            actions, previous_stamps, reads, strict=True
        ):
            # The answer is stamped when it went out, the position sampled when the read came in.
            # LeRobot sends a read only once it has the previous answer, so the sample was taken
            # after the previous answer (or the first request) and before this one's stamp. Each
            # joint's value must be one its script passes through in that window; a 0.1 ms grid
            # misses none, as no joint moves a whole tick in 0.1 ms.
            start, end = ((s - emulated_leader.started_ns) / 1e9 for s in (previous, stamp))
            steps = int((end - start) / 1e-4) + 1
            window = [leader_positions(max(start, end - k * 1e-4)) for k in range(steps + 1)]
            for servo_id, ticks in answered.items():
                passed = [positions[servo_id] for positions in window]
                assert min(passed) <= ticks <= max(passed), (servo_id, ticks, passed[0], passed[-1])
            assert_close(action, as_lerobot(answered), 0.01)
        # The hand moves: one second of the script spans many degrees.
        pan = [a["shoulder_pan.pos"] for a in actions]
        assert max(pan) - min(pan) > 10
    finally:
        teleop.disconnect()


# -- faults, and the error LeRobot raises for each ------------------------------------------


@pytest.mark.slow
@pytest.mark.lerobot
@pytest.mark.parametrize("fault", ["no_reply", "corrupt_checksum"])
def test_lost_or_corrupt_status(emulated_follower, calibration_dir, fault):
    robot = follower(emulated_follower.path, calibration_dir)
    robot.connect(calibrate=False)
    try:
        # One spoiled status packet: 0.4.4 reads once and raises; 0.7.1 tries again
        # (num_read_retries, 2 by default) and gets the position.
        emulated_follower.set_fault(fault, ids=[3], count=1)
        if LEROBOT_0_4:
            with pytest.raises(ConnectionError):
                robot.get_observation()
        else:
            assert set(robot.get_observation()) == {f"{j}.pos" for j in JOINTS}
        # A servo whose every status is spoiled fails the read under both.
        emulated_follower.set_fault(fault, ids=[3])
        with pytest.raises(ConnectionError, match="sync read"):
            robot.get_observation()
        emulated_follower.clear_faults()
        robot.get_observation()
    finally:
        emulated_follower.clear_faults()
        robot.disconnect()


@pytest.mark.slow
@pytest.mark.lerobot
def test_missing_servo_fails_the_handshake(emulated_follower, calibration_dir):
    emulated_follower.set_fault("missing", ids=[4])
    robot = follower(emulated_follower.path, calibration_dir)
    with pytest.raises(RuntimeError, match="Missing motor IDs"):
        robot.connect(calibrate=False)
    emulated_follower.clear_faults()


@pytest.mark.slow
@pytest.mark.lerobot
def test_port_vanishes_and_returns(emulated_follower, calibration_dir):
    robot = follower(emulated_follower.path, calibration_dir)
    robot.connect(calibrate=False)
    robot.get_observation()
    emulated_follower.unplug()
    assert not os.path.lexists(emulated_follower.path)
    # What LeRobot raises when the adapter goes: 0.4.4's scservo_sdk flushes the port first
    # and gets termios.error (EIO) from tcdrain, not an OSError; 0.7.1 raises ConnectionError.
    with pytest.raises(termios.error if LEROBOT_0_4 else ConnectionError):
        robot.get_observation()
    emulated_follower.replug()
    assert emulated_follower.device is not None and os.path.exists(emulated_follower.path)
    again = follower(emulated_follower.path, calibration_dir)
    again.connect(calibrate=False)
    try:
        assert again.is_calibrated
        again.get_observation()
    finally:
        again.disconnect()


@pytest.mark.slow
@pytest.mark.lerobot
def test_emulate_arm_command(tmp_path):
    """`teledemo emulate-arm` serves a pair and the matching calibration until SIGTERM."""
    import signal
    import subprocess
    import sys

    calibration = tmp_path / "calibration"
    proc = subprocess.Popen(
        [sys.executable, "-m", "teledemo.tools.cli", "emulate-arm", "--dir", str(tmp_path)]
        + ["--calibration-dir", str(calibration), "--robot-id", "f1", "--teleop-id", "l1"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        lines = [proc.stdout.readline() for _ in range(4)]
        assert any(
            line.startswith(f"follower: {tmp_path / 'follower'} -> /dev/pts/") for line in lines
        )
        assert any(line.startswith(f"leader: {tmp_path / 'leader'} -> /dev/pts/") for line in lines)
        rig = RigCalibration(
            calibration,
            calibration / "robots" / "so_follower",
            calibration / "teleoperators" / "so_leader",
            "f1",
            "l1",
        )
        robot, teleop = follower(tmp_path / "follower", rig), leader(tmp_path / "leader", rig)
        robot.connect(calibrate=False)
        teleop.connect(calibrate=False)
        assert robot.is_calibrated and teleop.is_calibrated
        robot.send_action(teleop.get_action())
        robot.disconnect()
        teleop.disconnect()
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    assert not os.path.lexists(tmp_path / "follower")
    assert not os.path.lexists(tmp_path / "leader")


def test_reg_write_action_broadcast_ping_and_baud():
    arm = EmulatedArm("/nonexistent/bus", ids=[1, 2, 3], calibration=CALIBRATION)
    # Reg write holds a write until Action.
    assert arm.handle(instruction_packet(2, REG_WRITE, bytes([7, 9]))) == [status_packet(2, 0)]
    assert arm.register(2, "Return_Delay_Time") == 0
    assert arm.handle(instruction_packet(0xFE, ACTION)) == []
    assert arm.register(2, "Return_Delay_Time") == 9
    # A broadcast ping: every servo answers, in id order; a missing one does not.
    arm.set_fault("missing", ids=[2])
    assert arm.handle(instruction_packet(0xFE, PING)) == [status_packet(1, 0), status_packet(3, 0)]
    arm.clear_faults()
    # A servo at another baud rate sees noise.
    arm.handle(instruction_packet(3, WRITE, bytes([6, 1])))  # Baud_Rate 1: 500 kbaud
    assert arm.handle(instruction_packet(3, PING), baud=1_000_000) == []
    assert arm.handle(instruction_packet(3, PING), baud=500_000) == [status_packet(3, 0)]
    # A new ID: the status still comes from the old one.
    assert arm.handle(instruction_packet(1, WRITE, bytes([5, 9]))) == [status_packet(1, 0)]
    assert arm.handle(instruction_packet(9, PING)) == [status_packet(9, 0)]
