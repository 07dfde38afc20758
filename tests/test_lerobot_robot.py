"""The LeRobot robot driver (processes/lerobot_robot.py): its config, calibration and safety,
with LeRobot's own SO-101 code, and as a real process against the emulated Feetech bus."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from teledemo.common.config import ConfigError, build
from teledemo.common.episode_client import EpisodeClient
from teledemo.common.servo_emulator import (
    SO101_CALIBRATION,
    SO101_MOTORS,
    ServoCalibration,
    write_lerobot_calibration,
)
from teledemo.processes.lerobot_robot import LeRobotRobotConfig, build_arm, lerobot_joint_names
from teledemo.schemas import EpisodeStatus, EStop, RobotCommand, RobotState, RobotStatus, topics

from .harness import RigUnderTest
from .servo_rig import FOLLOWER_ID, ticks_to_lerobot

pytestmark = pytest.mark.lerobot

WHERE = "rig.yaml: lerobot_robot"
JOINTS = [f"{m}.pos" for m in SO101_MOTORS]
DEG_UNITS = ["deg"] * 5 + ["0..100"]


def section(port: str = "/dev/ttyACM0", **keys) -> dict:
    return {"type": "so101_follower", "port": port, "id": FOLLOWER_ID, **keys}


def arm_of(keys: dict, calibration_dir: Path):
    cfg = build(LeRobotRobotConfig, {**keys, "calibration_dir": str(calibration_dir)}, WHERE)
    return build_arm(cfg, WHERE)


@pytest.fixture
def follower_calibration(tmp_path) -> Path:
    """A calibration_dir holding the emulated follower's calibration file."""
    folder = tmp_path / "calibration"
    write_lerobot_calibration(folder / f"{FOLLOWER_ID}.json", SO101_CALIBRATION)
    return folder


# -- config and calibration, no port opened -------------------------------------------------


def test_other_keys_pass_through_to_lerobots_config():
    cfg = build(
        LeRobotRobotConfig, section(use_degrees=False, max_relative_target=5, rate_hz=50), WHERE
    )
    lerobot_keys = {
        "port": "/dev/ttyACM0",
        "id": FOLLOWER_ID,
        "use_degrees": False,
        "max_relative_target": 5,
    }
    assert (cfg.type, cfg.rate_hz, cfg.lerobot) == ("so101_follower", 50.0, lerobot_keys)
    config = cfg.device_config(WHERE)
    assert type(config).__name__ == "SOFollowerRobotConfig"
    assert (config.port, config.id, config.use_degrees) == ("/dev/ttyACM0", FOLLOWER_ID, False)
    assert config.max_relative_target == 5.0 and config.cameras == {}


@pytest.mark.parametrize(
    ("keys", "message"),
    [
        (section(prot="/dev/x"), f"{WHERE}.prot: not a key of LeRobot's so101_follower config"),
        (section(use_degrees="yes"), f"{WHERE}.use_degrees: 'yes' is not a bool"),
        (section(cameras={"front": {}}), f"{WHERE}.cameras: teledemo's camera processes"),
        ({"type": "so101_follower", "id": "a"}, f"{WHERE}.port: required by LeRobot's"),
        ({**section(), "type": "so101_folower"}, f"{WHERE}.type: 'so101_folower' is not a LeRobot"),
    ],
)
def test_bad_lerobot_keys_are_named(keys, message):
    cfg = build(LeRobotRobotConfig, keys, WHERE)
    with pytest.raises(ConfigError) as err:
        cfg.device_config(WHERE)
    assert str(err.value).startswith(message), err.value
    if "not a key" in message:  # and the keys it could have been
        assert "port, disable_torque_on_disconnect, max_relative_target" in str(err.value)
    if "not a LeRobot" in message:
        assert "so100_follower, so101_follower" in str(err.value)


def test_teledemo_keys_are_checked_as_teledemo_keys():
    with pytest.raises(ConfigError, match=f"{WHERE}.rate_hz: expected a number"):
        build(LeRobotRobotConfig, section(rate_hz="fast"), WHERE)
    with pytest.raises(ConfigError, match="max_joint_speed must be a finite number > 0"):
        build(LeRobotRobotConfig, section(max_joint_speed=-1.0), WHERE)
    with pytest.raises(ConfigError, match=f"{WHERE}.type: required key is missing"):
        build(LeRobotRobotConfig, {"port": "/dev/x"}, WHERE)


def test_a_missing_calibration_names_the_file_and_the_command(tmp_path):
    with pytest.raises(ConfigError) as err:
        arm_of(section(), tmp_path / "nowhere")
    expected = tmp_path / "nowhere" / f"{FOLLOWER_ID}.json"
    assert f"{expected} does not exist" in str(err.value)
    assert (
        f"teledemo calibrate --robot so101_follower --port /dev/ttyACM0 --id {FOLLOWER_ID} "
        f"--calibration-dir {tmp_path / 'nowhere'}"
    ) in str(err.value)


def test_joint_limits_come_from_the_calibration_in_the_robots_units(follower_calibration):
    arm = arm_of(section(), follower_calibration)
    assert (arm.names, arm.units) == (JOINTS, DEG_UNITS)
    for servo_id, (low, high) in enumerate(arm.limits, start=1):
        cal = SO101_CALIBRATION[servo_id]
        if servo_id == 6:  # the gripper: 0..100 over its range
            assert (low, high) == (0.0, 100.0)
        else:  # degrees from the middle of the range, as LeRobot reads positions
            assert low == pytest.approx(ticks_to_lerobot(servo_id, cal.range_min))
            assert high == pytest.approx(ticks_to_lerobot(servo_id, cal.range_max))
    assert arm.limits[0] == pytest.approx([-111.4, 111.4], abs=0.1)  # 758..3292 ticks
    ranged = arm_of(section(use_degrees=False), follower_calibration)
    assert ranged.units == ["-100..100"] * 5 + ["0..100"]
    assert ranged.limits[:5] == pytest.approx(np.tile([-100.0, 100.0], (5, 1)))


def test_joint_commands_must_name_its_joints_and_cartesian_ones_are_refused(
    follower_calibration,
):
    arm = arm_of(section(), follower_calibration)
    target = np.zeros(6)
    assert arm.validate(RobotCommand(mode="joint_target", joint_target=target)) is None
    named = RobotCommand(mode="joint_velocity", joint_velocity=target, joint_names=JOINTS)
    assert arm.validate(named) is None
    other = ["waist", *JOINTS[1:]]
    problem = arm.validate(
        RobotCommand(mode="joint_target", joint_target=target, joint_names=other)
    )
    assert problem == f"joint_target is for joints {other}, this robot's are {JOINTS}"
    assert "shape (5,)" in arm.validate(RobotCommand(mode="joint_target", joint_target=target[:5]))
    assert arm.validate(RobotCommand(mode="ee_velocity")) == (
        "so101_follower has no kinematics in teledemo: use mapper.mode joint-delta or joint-target"
    )
    assert "not supported" in arm.validate(RobotCommand(mode="base_velocity"))


def test_joint_names_and_units_without_a_port():
    assert lerobot_joint_names("robot", "so101_follower") == (JOINTS, DEG_UNITS)
    names, units = lerobot_joint_names("robot", "so100_follower", use_degrees=False)
    assert names == JOINTS and units[0] == "-100..100"
    assert lerobot_joint_names("teleop", "so101_leader")[0] == JOINTS
    with pytest.raises(ConfigError, match=r"leader\.speed: not a key of LeRobot's so101_leader"):
        lerobot_joint_names("teleop", "so101_leader", where="leader", speed=1)


# -- against the emulated bus, in this process ----------------------------------------------


@pytest.mark.slow
def test_motors_calibrated_otherwise_get_the_files_calibration(tmp_path, emulated_follower):
    """The file and the motors disagree: the driver writes the file's to the motors with
    no prompt (stdin is closed, so a prompt would fail), and reads in the file's terms."""
    moved = {
        i: ServoCalibration(c.homing_offset, c.range_min + 40, c.range_max - 40)
        for i, c in SO101_CALIBRATION.items()
    }
    write_lerobot_calibration(tmp_path / "cal" / f"{FOLLOWER_ID}.json", moved)
    arm = arm_of(section(str(emulated_follower.path)), tmp_path / "cal")
    arm.connect()
    try:
        for servo_id, cal in moved.items():
            registers = [
                emulated_follower.register(servo_id, name)
                for name in ("Min_Position_Limit", "Max_Position_Limit")
            ]
            assert registers == [cal.range_min, cal.range_max]
        assert arm.robot.is_calibrated
    finally:
        arm.disconnect()


# -- the driver process on the bus ----------------------------------------------------------


class DriverRig(RigUnderTest):
    """The lerobot_robot process (and optionally the logger) of a rig file in tmp_path,
    on the test's loopback bus, with the emulated follower as its arm."""

    def __init__(
        self, tmp_path, zenoh_section, prefix, port, calibration_dir, logger=False, **driver
    ):
        self.data = tmp_path / "data"
        self.data.mkdir(exist_ok=True)
        processes = [{"name": "logger"}] if logger else []
        rig = {
            "rig": {"prefix": prefix, "robot_type": "so101_follower"},
            "zenoh": zenoh_section,
            "data_dir": str(self.data),
            "processes": [*processes, {"name": "lerobot_robot"}],
            "lerobot_robot": {
                **section(str(port)),
                "calibration_dir": str(calibration_dir),
                **driver,
            },
        }
        self.path = tmp_path / "rig.yaml"
        self.path.write_text(yaml.safe_dump(rig))

        def command(name: str) -> list[str]:
            return [sys.executable, "-m", f"teledemo.processes.{name}", "--config", str(self.path)]

        super().__init__(
            [command("lerobot_robot")],
            tmp_path / "lerobot_robot.log",
            prefix,
            zenoh_section,
            [topics.ROBOT_STATE, topics.ROBOT_STATUS, topics.EPISODE_STATUS],
            queued=[topics.ROBOT_STATE, topics.EPISODE_STATUS],
            name="driver-test",
        )
        if logger:  # a log of its own: close() returns the driver's alone
            with (tmp_path / "logger.log").open("w") as log:
                logger_proc = subprocess.Popen(
                    command("logger"), stdout=log, stderr=log, stdin=subprocess.DEVNULL
                )
                self.procs.append(logger_proc)
        self.states: list[tuple[float, RobotState]] = []
        self.episodes: list[EpisodeStatus] = []
        self.wait_for(
            lambda: self.state is not None and self.status is not None,
            90,
            "no robot/state and robot/status from the driver",
        )

    def pump(self) -> None:
        self.update()

    def update(self, timeout: float = 0.01) -> None:
        self.sm.update(timeout=timeout)
        for topic, _recv, msg in self.sm.drain():
            if topic == topics.ROBOT_STATE:
                self.states.append((time.monotonic(), msg))
            else:
                self.episodes.append(msg)

    def pause(self, seconds: float) -> None:
        """Take in what arrives for `seconds`."""
        self.pump_for(seconds)

    def wait_for(self, condition, seconds: float, what: str) -> None:
        self.wait_until(what, condition, seconds)

    def send(self, seconds: float, until=None, valid_for_s: float = 0.2, **command) -> None:
        """Send the command at 50 Hz for `seconds` (or until `until()` holds)."""
        end = time.monotonic() + seconds
        while time.monotonic() < end and not (until and until()):
            self.pm.send(topics.ROBOT_COMMAND, RobotCommand(valid_for_s=valid_for_s, **command))
            self.update(timeout=0.02)

    @property
    def state(self) -> RobotState | None:
        return self.sm[topics.ROBOT_STATE]

    @property
    def status(self) -> RobotStatus:
        return self.sm[topics.ROBOT_STATUS]

    def hits(self, kind: str) -> int:
        return self.status.limit_hits.get(kind, 0) if self.status else 0


def arm_degrees(emulated_follower) -> np.ndarray:
    """The emulated arm's joints as LeRobot reads them (deg; the gripper 0..100)."""
    ticks = emulated_follower.present_positions()
    return np.array([ticks_to_lerobot(i, ticks[i]) for i in range(1, 7)])


@pytest.fixture
def driver(tmp_path, zenoh_loopback, prefix, emulated_follower, follower_calibration):
    rigs = []

    def start(**keys) -> DriverRig:
        rigs.append(
            DriverRig(
                tmp_path,
                zenoh_loopback,
                prefix,
                emulated_follower.path,
                follower_calibration,
                **keys,
            )
        )
        return rigs[-1]

    yield start
    for rig in rigs:
        rig.close()


@pytest.mark.slow
def test_the_driver_follows_joint_commands_within_its_limits(driver, emulated_follower):
    rig = driver(max_joint_speed=90.0, command_timeout_s=0.2)
    start = rig.state
    assert (start.robot_type, start.joint_names, start.joint_units) == (
        "so101_follower",
        JOINTS,
        DEG_UNITS,
    )
    assert np.abs(start.joint_pos - arm_degrees(emulated_follower)).max() < 0.2

    # A joint target: reached, at no more than 90 deg/s.
    target = start.joint_pos + [30.0, -20.0, 25.0, 10.0, 40.0, 30.0]
    rig.send(
        5.0,
        lambda: np.abs(rig.state.joint_pos - target).max() < 0.5,
        mode="joint_target",
        joint_target=target,
        joint_names=JOINTS,
    )
    assert np.abs(rig.state.joint_pos - target).max() < 0.5
    assert np.abs(arm_degrees(emulated_follower) - target).max() < 0.5  # the arm itself
    goals = np.array([s.joint_target for _t, s in rig.states])
    stamps = np.array([s.stamp_ns for _t, s in rig.states]) / 1e9
    # No goal faster than 90 deg/s over any ten states, with 0.9 deg (10 ms) for how much
    # more a state's stamp may lag its goal than another's (the joint read between them).
    moved = np.abs(goals[10:] - goals[:-10]).max(axis=1)
    spans = stamps[10:] - stamps[:-10]
    assert np.all(moved <= 90.0 * spans + 0.9), np.max(moved - 90.0 * spans)
    assert moved.max() > 7.0  # it did move at the bound: 9 deg in ten ticks
    rig.wait_for(lambda: rig.hits("velocity") > 0, 2.0, "no velocity hit counted")

    # A joint velocity: 20 deg/s on the wrist roll for 1 s (each command in force for
    # 50 ms) turns it about 21 deg.
    before = rig.state.joint_pos.copy()
    speed = np.array([0, 0, 0, 0, 20.0, 0])
    rig.send(1.0, mode="joint_velocity", joint_velocity=speed, valid_for_s=0.05)
    rig.wait_for(lambda: rig.status.watchdog_active, 3.0, "the watchdog never held the arm")
    rig.pause(0.3)
    moved = rig.state.joint_pos - before
    assert moved[4] == pytest.approx(21.0, abs=3.0) and np.abs(moved[:4]).max() < 0.5
    held = rig.state.joint_pos.copy()
    rig.pause(0.5)
    assert np.abs(rig.state.joint_pos - held).max() < 0.2  # the watchdog holds it there

    # Past the calibrated range: the goal stops at its end, and the hit is counted.
    high = rig.state.joint_pos.copy()
    high[2] = 170.0  # the elbow's range ends at 99.0 deg (883..3136 ticks)
    rig.send(4.0, lambda: rig.state.joint_target[2] >= 98.9, mode="joint_target", joint_target=high)
    rig.send(0.3, mode="joint_target", joint_target=high)
    assert rig.state.joint_target[2] == pytest.approx(ticks_to_lerobot(3, 3136), abs=0.01)
    rig.wait_for(lambda: rig.hits("joint_limit") > 0, 2.0, "no joint_limit hit counted")

    # Commands for other joints, Cartesian ones, NaN: rejected and counted, nothing moves.
    still = rig.state.joint_pos.copy()
    invalid = rig.hits("invalid")
    rig.send(0.5, mode="joint_target", joint_target=still + 20, joint_names=["waist", *JOINTS[1:]])
    rig.send(0.5, mode="ee_velocity", ee_velocity=np.ones(6) * 0.1)
    rig.send(0.3, mode="joint_velocity", joint_velocity=np.full(6, np.nan))
    rig.pause(0.3)
    rig.wait_for(
        lambda: rig.hits("invalid") >= invalid + 20 and rig.hits("nonfinite") >= 5,
        2.0,
        "rejections not counted",
    )
    assert np.abs(rig.state.joint_pos - still).max() < 0.5
    log = rig.close()
    assert "so101_follower has no kinematics in teledemo" in log
    assert "this robot's are ['shoulder_pan.pos'" in log


@pytest.mark.slow
@pytest.mark.parametrize("frees", [False, True], ids=["torque-on", "torque-off"])
def test_the_estop_stops_the_arm_where_it_is_and_can_free_the_motors(
    driver, emulated_follower, frees
):
    rig = driver(estop_disables_torque=frees, max_joint_speed=30.0)
    torque = lambda: [emulated_follower.register(i, "Torque_Enable") for i in range(1, 7)]  # noqa: E731
    assert torque() == [1] * 6
    start = rig.state.joint_pos.copy()
    target = start + [40.0, 0, 0, 0, 0, 0]
    rig.send(0.5, mode="joint_target", joint_target=target)  # on its way, at 30 deg/s
    rig.pm.send(topics.ROBOT_ESTOP, EStop(engaged=True, reason="test"))
    rig.wait_for(lambda: rig.status.estop, 3.0, "the e-stop was not engaged")
    at_estop = rig.state.joint_pos.copy()
    rig.pause(0.5)  # the servo settles on the last position read
    stopped = rig.state.joint_pos.copy()
    assert 5.0 < stopped[0] - start[0] < 35.0  # it was moving and had not arrived
    assert np.abs(stopped - at_estop).max() < 1.0
    assert torque() == [0 if frees else 1] * 6  # freed or holding, on the bus itself
    estop_hits = rig.hits("estop")
    rig.send(0.5, mode="joint_target", joint_target=target)
    rig.wait_for(lambda: rig.hits("estop") > estop_hits, 2.0, "commands were not refused")
    assert np.abs(rig.state.joint_pos - stopped).max() < 0.3  # stopped where it was
    rig.pm.send(topics.ROBOT_ESTOP, EStop(engaged=False))
    rig.wait_for(lambda: not rig.status.estop, 3.0, "the e-stop did not clear")
    assert torque() == [1] * 6
    rig.pause(0.5)
    assert np.abs(rig.state.joint_pos - stopped).max() < 0.3  # cleared: held, no jump
    assert np.abs(rig.state.joint_target - rig.state.joint_pos).max() < 0.3
    log = rig.close()
    assert ("e-stop: torque off" in log and "torque on, holding" in log) == frees


@pytest.mark.slow
def test_a_servo_that_stops_answering_counts_as_lost_until_it_answers_again(
    driver, emulated_follower
):
    rig = driver(reconnect_interval_s=0.3, bus_errors_until_lost=5)
    emulated_follower.set_fault("missing", ids=[4])
    rig.wait_for(lambda: rig.status.connected is False, 10.0, "the silent servo went unnoticed")
    assert rig.hits("bus_error") >= 5 and rig.hits("port_lost") == 1
    rig.pause(0.2)
    states = len(rig.states)
    rig.pause(1.0)
    assert len(rig.states) == states  # nothing read, nothing published
    emulated_follower.clear_faults()
    rig.wait_for(
        lambda: rig.status.connected and len(rig.states) > states,
        10.0,
        "the driver did not come back with the servo",
    )
    log = rig.close()
    assert "5 failed ticks in a row" in log and "is back: holding where the arm is" in log


@pytest.mark.slow
def test_a_vanished_port_is_reported_held_and_reconnected_and_the_episode_shows_the_gap(
    tmp_path, zenoh_loopback, prefix, emulated_follower, follower_calibration
):
    rig = DriverRig(
        tmp_path,
        zenoh_loopback,
        prefix,
        emulated_follower.path,
        follower_calibration,
        logger=True,
        reconnect_interval_s=0.5,
    )
    try:
        rig.wait_for(lambda: rig.sm[topics.EPISODE_STATUS] is not None, 60, "no logger")
        episodes = EpisodeClient(rig.bus)
        assert episodes.request("start", timeout_s=10).result == "ok"
        start = rig.state.joint_pos.copy()
        target = start + [20.0, 0, 0, 0, 0, 0]
        rig.send(
            3.0,
            lambda: abs(rig.state.joint_pos[0] - target[0]) < 0.5,
            mode="joint_target",
            joint_target=target,
        )
        rig.pause(0.5)

        emulated_follower.unplug()
        unplugged = time.monotonic()
        rig.send(
            6.0,
            lambda: rig.status.connected is False,
            mode="joint_target",
            joint_target=target + 30,
        )
        assert rig.status.connected is False and rig.hits("port_lost") == 1
        reported = time.monotonic() - unplugged
        rig.send(1.5, mode="joint_target", joint_target=target + 30)  # gone: not applied
        rig.wait_for(lambda: rig.hits("disconnected") > 10, 2.0, "ignored commands not counted")
        last_before = max(t for t, _s in rig.states)
        emulated_follower.replug()
        replugged = time.monotonic()
        rig.wait_for(lambda: rig.status.connected, 10.0, "the driver did not reconnect")
        rig.wait_for(lambda: rig.states[-1][0] > replugged, 5.0, "no robot/state after it")
        back = min(t for t, s in rig.states if t > replugged)
        assert back - last_before > 1.5  # no robot/state while the port was gone
        assert last_before - unplugged < 0.3
        rig.pause(0.5)
        # Held where the arm was: the commands sent while it was gone were dropped.
        assert np.abs(rig.state.joint_pos - target).max() < 0.5
        assert np.abs(arm_degrees(emulated_follower) - target).max() < 0.5
        reply = episodes.request("stop", timeout_s=10)
        assert reply.result == "ok", reply
        rig.wait_for(lambda: any(e.state == "saved" for e in rig.episodes), 15, "not saved")
        saved = next(e.path for e in rig.episodes if e.state == "saved")
    finally:
        log = rig.close()
    assert "lost" in log and "is back: holding where the arm is" in log
    with open(saved, "rb") as f:
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}["episode"]
    report = json.loads(meta["sync"])["robot/state"]
    long_gaps = [length for _start, length in report["gaps"] if length > 1.0]
    assert len(long_gaps) == 1 and long_gaps[0] > 1.5 and report["max_interval_s"] > 1.5
    assert meta["flagged"] == "true"
    assert any("robot/state: longest interval" in r for r in json.loads(meta["flag_reasons"]))
    print(f"port loss reported after {reported:.3f} s; back {back - replugged:.3f} s after replug")


@pytest.mark.slow
def test_the_process_exits_2_naming_the_missing_calibration(tmp_path, zenoh_loopback, prefix):
    rig = {
        "rig": {"prefix": prefix, "robot_type": "so101_follower"},
        "zenoh": zenoh_loopback,
        "processes": [{"name": "lerobot_robot"}],
        "lerobot_robot": section(calibration_dir=str(tmp_path / "cal")),
    }
    path = tmp_path / "rig.yaml"
    path.write_text(yaml.safe_dump(rig))
    cmd = [sys.executable, "-m", "teledemo.processes.lerobot_robot", "--config", str(path)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert out.returncode == 2, out.stderr
    assert f"{tmp_path / 'cal' / FOLLOWER_ID}.json does not exist" in out.stderr
    assert f"teledemo calibrate --robot so101_follower --port /dev/ttyACM0 --id {FOLLOWER_ID}" in (
        out.stderr
    )
    rig["rig"]["robot_type"] = "teledemo_sim_arm"
    path.write_text(yaml.safe_dump(rig))
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert "rig.robot_type is 'teledemo_sim_arm' but lerobot_robot.type is 'so101_follower'" in (
        out.stderr
    )
