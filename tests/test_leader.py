"""The leader arm input and the rig check for LeRobot rigs (no processes here)."""

import subprocess
import sys
import time
from pathlib import Path

import pytest

from teledemo.common.config import ConfigError, build, load_launch
from teledemo.processes.input import InputConfig
from teledemo.processes.mapper import MapperConfig
from teledemo.tools.launch import validate_sections
from teledemo.tools.lib.rig_check import Joints, lerobot_fit_problems

from .conftest import zenoh_override
from .harness import wait_until

SO101 = [
    "shoulder_pan.pos",
    "shoulder_lift.pos",
    "elbow_flex.pos",
    "wrist_flex.pos",
    "wrist_roll.pos",
    "gripper.pos",
]
DEG = ["deg"] * 5 + ["0..100"]
FOLLOWER = Joints("lerobot_robot", "so101_follower", SO101, DEG)
LEADER = Joints("input.leader", "so101_leader", SO101, DEG)


def problems(leader=LEADER, robot=FOLLOWER, **mapper):
    return lerobot_fit_problems("rig.yaml", "mapper", MapperConfig(**mapper), robot, leader)


def test_a_leader_and_follower_with_the_same_joints_fit():
    assert problems(mode="joint-target") == []
    assert problems(mode="joint-target", joint_signs={"wrist_roll.pos": -1}) == []
    assert problems(mode="joint-delta", joint_names=SO101, leader=None) == []


def test_modes_a_lerobot_arm_cannot_take_are_refused_naming_the_keys():
    (cartesian,) = problems(mode="cartesian-delta", leader=None)
    assert cartesian.startswith("rig.yaml: mapper.mode 'cartesian-delta' does not fit ")
    assert "lerobot_robot.type 'so101_follower': it has no kinematics" in cartesian
    assert "joint-delta or joint-target" in cartesian
    (base,) = problems(mode="diff-drive", leader=None)
    assert "mapper.mode 'diff-drive' does not fit lerobot_robot.type" in base
    (names,) = problems(mode="joint-delta", leader=None)  # joint_names left empty
    assert (
        "mapper.joint_names [] are not the joints of lerobot_robot.type 'so101_follower'" in names
    )
    assert "set mapper.joint_names to [shoulder_pan.pos, " in names
    (alone,) = problems(mode="joint-target", leader=None)
    assert "no input process has device: leader" in alone


def test_a_leader_whose_joints_do_not_fit_the_follower_is_refused_naming_the_keys():
    koch = Joints(
        "input.leader",
        "koch_leader",
        [
            "shoulder_pan.pos",
            "shoulder_lift.pos",
            "elbow_flex.pos",
            "wrist_flex.pos",
            "wrist_roll.pos",
            "jaw.pos",
        ],
        DEG,
    )
    (gripper,) = problems(mode="joint-target", leader=koch)
    assert (
        "input.leader.type 'koch_leader' has no joint 'gripper.pos' for lerobot_robot's" in gripper
    )
    assert "map one to it with mapper.joint_map.gripper.pos" in gripper
    assert problems(mode="joint-target", leader=koch, joint_map={"gripper.pos": "jaw.pos"}) == []
    (wrong,) = problems(mode="joint-target", joint_map={"gripper.pos": "claw.pos"})
    assert "no joint 'claw.pos'" in wrong and "mapper.joint_map.gripper.pos names it" in wrong
    (key,) = problems(mode="joint-target", joint_offsets={"elbow.pos": 3.0})
    assert "mapper.joint_offsets.elbow.pos: lerobot_robot.type 'so101_follower' has no joint" in key
    ranged = Joints("input.leader", "so101_leader", SO101, ["-100..100"] * 5 + ["0..100"])
    units = problems(mode="joint-target", leader=ranged)
    assert len(units) == 5
    assert "lerobot_robot's 'shoulder_pan.pos' is in 'deg' and input.leader's " in units[0]
    assert "(lerobot_robot.use_degrees, input.leader.use_degrees)" in units[0]


def test_the_leaders_lerobot_keys_pass_through_and_its_own_are_checked():
    cfg = build(
        InputConfig,
        {
            "device": "leader",
            "leader": {"type": "koch_leader", "port": "/dev/ttyUSB0", "id": "left", "rate_hz": 200},
        },
        "rig.yaml: input",
    )
    assert cfg.leader.type == "koch_leader" and cfg.leader.rate_hz == 200
    assert cfg.leader.lerobot == {"port": "/dev/ttyUSB0", "id": "left"}
    with pytest.raises(ConfigError, match=r"rig.yaml: input.leader: rate_hz must be a positive"):
        build(InputConfig, {"leader": {"rate_hz": 0}}, "rig.yaml: input")


def leader_config(port, rig, **extra):
    from teledemo.processes.input_devices.leader import LeaderConfig

    options = {"port": str(port), "id": rig.leader_id, "calibration_dir": str(rig.leader_dir)}
    return LeaderConfig(type="so101_leader", lerobot={**options, **extra})


def readings(dev, seconds):
    """Every new reading the device takes in `seconds`, driven as the input loop does."""
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        if dev.wait(0.05):
            state = dev.read()
            if not out or state.stamp_ns != out[-1].stamp_ns:
                out.append(state)
    return out


def wait_for_state(dev, condition, timeout, what):
    """The device's first state that meets `condition`, waiting on the device between reads."""
    return wait_until(
        what,
        lambda: s if condition(s := dev.read()) else None,
        timeout,
        between=lambda: dev.wait(0.05),
    )


@pytest.mark.slow
@pytest.mark.lerobot
def test_the_leader_reads_lerobots_joints_at_its_rate_and_reconnects(
    emulated_leader, calibration_dir
):
    from teledemo.processes.input_devices.leader import LeaderDevice

    dev = LeaderDevice(leader_config(emulated_leader.path, calibration_dir))
    try:
        states = readings(dev, 2.0)
        assert all(s.connected and s.device == "leader" for s in states)
        assert list(states[-1].joints) == SO101  # LeRobot's get_action() keys, as they are
        rate = (len(states) - 1) / ((states[-1].stamp_ns - states[0].stamp_ns) / 1e9)
        assert 60 <= rate <= 101, rate  # as fast as the bus answers, up to rate_hz 100
        pans = [s.joints["shoulder_pan.pos"] for s in states]
        assert max(pans) - min(pans) > 10  # the scripted hand moves the leader
        emulated_leader.unplug()
        lost_at = time.monotonic()
        lost = wait_for_state(dev, lambda s: not s.connected, 2.0, "connected=False")
        assert lost.joints == {} and time.monotonic() - lost_at < 0.5
        emulated_leader.replug()
        wait_for_state(dev, lambda s: s.connected and s.joints, 10.0, "the leader to reconnect")
        assert len(readings(dev, 0.5)) > 20  # and it reads again at its rate
    finally:
        dev.close()


@pytest.mark.slow
@pytest.mark.lerobot
def test_a_missing_leader_calibration_names_the_file_and_the_command(
    emulated_leader, calibration_dir
):
    from teledemo.processes.input_devices.leader import LeaderDevice

    cfg = leader_config(emulated_leader.path, calibration_dir, id="nobody")
    expected = calibration_dir.leader_dir / "nobody.json"
    with pytest.raises(ConfigError) as err:
        LeaderDevice(cfg)
    message = str(err.value)
    assert f"{expected} does not exist" in message
    assert (
        f"teledemo calibrate --teleop so101_leader --port {emulated_leader.path} --id nobody"
        in message
    )


RIGS = Path(__file__).resolve().parent.parent / "rigs"


@pytest.mark.slow
@pytest.mark.lerobot
@pytest.mark.parametrize(
    ("rig", "processes"),
    [("so101_leader.yaml", 6), ("so101_gamepad.yaml", 6), ("so101_replay.yaml", 3)],
)
def test_the_rig_files_pass_the_launch_check(rig, processes):
    validate_sections(load_launch(RIGS / rig, ["lerobot_robot.port=/dev/ttyACM5"]))
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "teledemo.tools.cli",
            "launch",
            str(RIGS / rig),
            "--check",
            "--set",
            "lerobot_robot.id=mine",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    assert f"{RIGS / rig}: ok ({processes} processes: logger, monitor, lerobot_robot" in run.stdout


@pytest.mark.lerobot
@pytest.mark.parametrize(
    ("rig", "overrides", "message"),
    [
        (
            "so101_gamepad.yaml",
            ["mapper.mode=cartesian-delta"],
            "mapper.mode 'cartesian-delta' does not fit lerobot_robot.type 'so101_follower'",
        ),
        (
            "so101_gamepad.yaml",
            ["mapper.joint_names=[a.pos, b.pos]"],
            "mapper.joint_names ['a.pos', 'b.pos'] are not the joints of lerobot_robot.type",
        ),
        (
            "so101_leader.yaml",
            ["input.leader.type=koch_leader"],
            "input.leader.use_degrees: not a key of LeRobot's koch_leader config",
        ),
        (
            "so101_leader.yaml",
            ["input.leader.use_degrees=false"],
            "lerobot_robot's 'shoulder_pan.pos' is in 'deg' and input.leader's 'shoulder_pan.pos' "
            "in '-100..100'",
        ),
        (
            "so101_leader.yaml",
            ["mapper.joint_map={gripper.pos: jaw.pos}"],
            "input.leader.type 'so101_leader' has no joint 'jaw.pos' for lerobot_robot's "
            "'gripper.pos' (mapper.joint_map.gripper.pos names it",
        ),
        (
            "so101_leader.yaml",
            ["mapper.joint_signs={elbow.pos: -1}"],
            "mapper.joint_signs.elbow.pos: lerobot_robot.type 'so101_follower' has no joint",
        ),
        (
            "so101_leader.yaml",
            ["mapper.mode=joint-delta"],
            "input.device 'leader' sends a leader arm's joints, which only mapper.mode "
            "joint-target follows",
        ),
        (
            "so101_leader.yaml",
            ["input.device=gamepad"],
            "mapper.mode 'joint-target' follows a leader arm, and no input process has device: leader",
        ),
    ],
)
def test_the_launch_check_refuses_a_rig_that_does_not_fit_naming_the_keys(rig, overrides, message):
    with pytest.raises(ConfigError) as err:
        validate_sections(load_launch(RIGS / rig, overrides))
    assert message in str(err.value)
    assert str(RIGS / rig) in str(err.value)


@pytest.mark.slow
@pytest.mark.lerobot
def test_the_input_process_exits_2_naming_a_missing_calibration_file(
    tmp_path, zenoh_loopback, prefix, calibration_dir
):
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "teledemo.processes.input",
            "--config",
            str(RIGS / "so101_leader.yaml"),
            "--set",
            f"rig.prefix={prefix}",
            "--set",
            zenoh_override(zenoh_loopback),
            "--set",
            f"input.leader.port={tmp_path / 'leader'}",
            "--set",
            "input.leader.id=nobody",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 2, run.stderr
    expected = calibration_dir.root / "teleoperators" / "so_leader" / "nobody.json"
    assert (
        f"so101_leader.yaml: input.leader: no calibration for so101_leader id 'nobody': {expected}"
        in run.stderr
    )
    assert "teledemo calibrate --teleop so101_leader" in run.stderr
