import dataclasses
import math

import numpy as np
import pytest

from teledemo.common.config import ConfigError, build
from teledemo.processes.configs.mapper import TakeoverConfig
from teledemo.processes.drivers.robot_driver import LoopSafety
from teledemo.processes.mapper import Mapper, MapperConfig
from teledemo.schemas import ControlRequest, InputState, MapperParams, RobotState


def pad(axes=None, **buttons):
    return InputState(device="gamepad", axes=axes or {}, buttons=buttons)


def keyboard(axes=None, **buttons):
    return InputState(device="keyboard", axes=axes or {}, buttons=buttons)


def raw(**kw):
    return MapperConfig(smoothing="none", **kw)


def test_cartesian_signs_and_scales_for_the_gamepad():
    m = Mapper(raw(pos_scale=0.3, rot_scale=0.6, rate_hz=30))
    cmd = m.command(pad({"ly": 1.0, "lx": 0.5, "ry": -1.0, "rx": 1.0}, lb=True))
    assert cmd.mode == "ee_velocity"
    x, y, z, roll, pitch, yaw = cmd.ee_velocity
    assert x == pytest.approx(0.3)  # left stick up: forward at pos_scale m/s
    assert y == pytest.approx(-0.5 * 0.3)  # left stick right: -y (to the right)
    assert z == pytest.approx(-0.3)  # right stick down: down
    assert yaw == pytest.approx(-0.6)  # right stick right: turn right at rot_scale rad/s
    assert roll == pitch == 0.0


@pytest.mark.parametrize("rate_hz", [10.0, 30.0, 100.0, 250.0])
def test_a_command_is_a_velocity_whatever_the_mappers_rate(rate_hz):
    m = Mapper(raw(pos_scale=0.25, rate_hz=rate_hz))
    cmd = m.command(keyboard({"x": 1.0}))
    assert cmd.ee_velocity == pytest.approx([0.25, 0, 0, 0, 0, 0])
    # A lost command does not stop the robot; the driver's default timeout is not exceeded.
    assert 2 / rate_hz <= cmd.valid_for_s <= LoopSafety().command_timeout_s


def test_deadman_is_on_for_the_gamepad_and_off_for_the_keyboard():
    m = Mapper(raw())
    assert np.all(m.command(pad({"ly": 1.0}, lb=False)).ee_velocity == 0)
    assert m.command(pad({"ly": 1.0}, lb=True)).ee_velocity[0] > 0
    assert m.command(keyboard({"x": 1.0})).ee_velocity[0] > 0
    m = Mapper(raw(deadman={"keyboard": True}))
    assert np.all(m.command(keyboard({"x": 1.0}, enable=False)).ee_velocity == 0)
    assert m.command(keyboard({"x": 1.0}, enable=True)).ee_velocity[0] > 0


def test_releasing_the_deadman_stops_at_once_despite_smoothing():
    m = Mapper(MapperConfig(smoothing="ema", smoothing_strength=0.9))
    for k in range(50):
        m.command(pad({"ly": 1.0}, lb=True), now=k / 30)
    assert np.all(m.command(pad({"ly": 1.0}, lb=False), now=50 / 30).ee_velocity == 0)
    first = m.command(pad({"ly": 1.0}, lb=True), now=51 / 30).ee_velocity[0]
    assert first == pytest.approx(0.1 * 0.25)  # filter restarted, no old state


def test_a_centred_stick_comes_to_an_exact_stop_through_the_ema():
    m = Mapper(MapperConfig(smoothing="ema", smoothing_strength=0.3))
    for k in range(10):
        m.command(pad({"ly": 1.0}, lb=True), now=k / 30)
    tail = [
        m.command(pad({"ly": 0.0}, lb=True), now=(10 + k) / 30).ee_velocity[0] for k in range(30)
    ]
    assert tail[0] > 0 and tail[-1] == 0.0  # within 1 s, not after 600 ticks of underflow


def test_ema_and_moving_average_smooth_a_step():
    ema = Mapper(MapperConfig(smoothing="ema", smoothing_strength=0.5))
    ema.command(keyboard({"x": 0.0}), now=0.0)
    values = [ema.command(keyboard({"x": 1.0}), now=k / 30).ee_velocity[0] for k in (1, 2, 3)]
    full = 0.25
    assert values == pytest.approx([0.5 * full, 0.75 * full, 0.875 * full])
    # Time-based: input twice as often reaches the same speed at the same time.
    fast = Mapper(MapperConfig(smoothing="ema", smoothing_strength=0.5))
    fast.command(keyboard({"x": 0.0}), now=0.0)
    halves = [fast.command(keyboard({"x": 1.0}), now=k / 60).ee_velocity[0] for k in (1, 2)]
    assert halves[1] == pytest.approx(0.5 * full)
    ma = Mapper(MapperConfig(smoothing="moving-average", smoothing_window=4))
    ma.command(keyboard({"x": 0.0}))
    values = [ma.command(keyboard({"x": 1.0})).ee_velocity[0] for _ in range(4)]
    assert values == pytest.approx([0.5 * full, 2 / 3 * full, 0.75 * full, full])


def test_deadzone_and_nan():
    m = Mapper(raw(deadzone=0.2))
    assert m.command(keyboard({"x": 0.15})).ee_velocity[0] == 0.0
    assert m.command(keyboard({"x": 0.6})).ee_velocity[0] == pytest.approx(0.5 * 0.25)
    assert np.all(m.command(keyboard({"x": math.nan})).ee_velocity == 0)


def test_diff_drive_and_joint_velocity():
    m = Mapper(raw(mode="diff-drive"))
    cmd = m.command(pad({"ly": 0.5, "lx": -1.0, "rx": 0.5}, lb=True))
    assert cmd.mode == "base_velocity"
    assert cmd.base_velocity == pytest.approx([0.25, 1.5])  # stick left: turn left
    assert cmd.pan_tilt == pytest.approx([-0.5, 0.0])
    cmd = m.command(keyboard({"x": -1.0, "y": 1.0}))  # S and A: back, turning left
    assert cmd.base_velocity == pytest.approx([-0.5, 1.5])
    m = Mapper(raw(mode="joint-delta", joint_scale=0.6, rate_hz=30))
    cmd = m.command(keyboard({"x": 1.0, "yaw": -1.0}))
    assert cmd.mode == "joint_velocity"
    assert cmd.joint_velocity == pytest.approx([0.6, 0, 0, 0, 0, -0.6])


def test_triggers_drive_the_gripper_only_with_the_deadman():
    m = Mapper(raw(gripper_speed=1.0))
    m.command(pad({"rt": 1.0}, lb=True), now=0.0)
    assert m.command(pad({"rt": 1.0}, lb=True), now=0.1).gripper == pytest.approx(0.1)
    assert m.command(pad({"rt": 1.0}, lb=True), now=0.2).gripper == pytest.approx(0.2)
    assert m.command(pad({"lt": 1.0}, lb=True), now=0.3).gripper == pytest.approx(0.1)
    assert m.command(pad({"rt": 1.0}, lb=False), now=0.4).gripper == pytest.approx(0.1)


def test_live_scale_change():
    m = Mapper(raw(pos_scale=0.25))
    assert m.set_params(MapperParams(pos_scale=0.1)) == {"pos_scale": 0.1}
    assert m.command(keyboard({"x": 1.0})).ee_velocity[0] == pytest.approx(0.1)
    assert m.set_params(MapperParams(pos_scale=0.1)) == {}
    with pytest.raises(ValueError, match="rot_scale must be a positive number"):
        m.set_params(MapperParams(pos_scale=0.2, rot_scale=float("nan")))
    assert m.cfg.pos_scale == 0.1  # a refused message changes nothing


def test_gamepad_episode_buttons_one_event_per_press():
    m = Mapper(raw())
    seen = []
    for a in [False, True, True, True, False, False, True]:  # held over three polls
        seen += [(e.action, e.success) for e in m.events(pad(a=a))]
    assert seen == [("start", None), ("start", None)]
    assert [(e.action, e.success) for e in m.events(pad(b=True))] == [("stop", True)]
    assert [e.action for e in m.events(pad(x=True))] == ["discard"]
    assert [(e.action, e.success) for e in m.events(pad(y=True))] == [("label", False)]


def test_keyboard_episode_keys():
    """toggle and stop_if_recording go to the logger as they are: the mapper does not know
    whether an episode is recording."""
    m = Mapper(raw())
    assert [e.action for e in m.events(keyboard(episode_toggle=True))] == ["toggle"]
    assert [e.action for e in m.events(keyboard(episode_end=True))] == ["stop"]
    rerecord = m.events(keyboard(episode_rerecord=True))
    assert [e.action for e in rerecord] == ["discard", "start"]
    assert [e.action for e in m.events(keyboard(quit=True))] == ["stop_if_recording"]
    m.events(keyboard())
    again = m.events(keyboard(episode_toggle=True)) + m.events(keyboard())
    ids = [e.request_id for e in [*rerecord, *again]]
    assert all(ids) and len(set(ids)) == 3  # every request has an id of its own


def test_stale_or_disconnected_device_gives_zero_motion():
    m = Mapper(raw())
    assert np.all(m.command(None).ee_velocity == 0)
    state = InputState(device="keyboard", connected=False, axes={"x": 1.0})
    assert np.all(m.command(state).ee_velocity == 0)


def test_command_carries_the_input_stamp():
    state = keyboard({"x": 1.0})
    state.stamp_ns = 123456789
    assert Mapper(raw()).command(state).input_stamp_ns == 123456789


def test_bad_event_action_is_a_config_error():
    with pytest.raises(ConfigError, match="events.gamepad.a: unknown action 'begin'"):
        build(MapperConfig, {"events": {"gamepad": {"a": "begin"}}}, "launch.yaml: mapper")


def test_bindings_from_the_config_remap_axes_and_flip_signs():
    """mapper.bindings as written in launch.yaml: per device, command axis -> device axis,
    a leading '-' flips the sign, and the device's defaults are replaced, not merged."""
    cfg = build(
        MapperConfig,
        {
            "smoothing": "none",
            "pos_scale": 0.3,
            "rate_hz": 30,
            "bindings": {"gamepad": {"x": "-ry", "z": "lx"}, "keyboard": {"y": "-x"}},
        },
        "launch.yaml: mapper",
    )
    m = Mapper(cfg)
    x, y, z, *_rot = m.command(pad({"ry": 1.0, "lx": -0.5, "ly": 1.0}, lb=True)).ee_velocity
    assert x == pytest.approx(-0.3)  # -ry: flipped
    assert z == pytest.approx(-0.5 * 0.3)  # lx, as it is
    assert y == 0.0  # ly drove x by default: the defaults are gone
    x, y, *_ = Mapper(cfg).command(keyboard({"x": 1.0})).ee_velocity
    assert x == 0.0 and y == pytest.approx(-0.3)


SO101 = [
    "shoulder_pan.pos",
    "shoulder_lift.pos",
    "elbow_flex.pos",
    "wrist_flex.pos",
    "wrist_roll.pos",
    "gripper.pos",
]


def test_joint_delta_names_a_lerobot_arms_joints_and_moves_its_gripper_with_the_triggers():
    m = Mapper(raw(mode="joint-delta", joint_scale=45.0, joint_names=SO101))
    cmd = m.command(pad({"lx": 1.0, "ly": -0.5, "dpad_x": 1.0, "rt": 0.5, "lt": 0.0}, lb=True))
    assert cmd.mode == "joint_velocity" and cmd.joint_names == SO101
    assert cmd.joint_velocity == pytest.approx([45.0, -22.5, 0, 0, 0, 22.5])  # dpad_x: not it
    cmd = m.command(pad({"lt": 1.0}, lb=True))
    assert cmd.joint_velocity[5] == pytest.approx(-45.0)  # LT: the other way
    assert np.all(m.command(pad({"lx": 1.0, "rt": 1.0}, lb=False)).joint_velocity == 0)
    # the keyboard moves the gripper joint with its index's axis, like any other joint
    cmd = m.command(keyboard({"yaw": -1.0}))
    assert cmd.joint_velocity == pytest.approx([0, 0, 0, 0, 0, -45.0])
    # bindings may name joints; a name the arm lacks is refused
    m = Mapper(
        raw(
            mode="joint-delta",
            joint_names=SO101,
            bindings={"gamepad": {"gripper.pos": "-triggers", "0": "rx"}},
        )
    )
    assert m.command(pad({"rt": 1.0, "rx": 0.5}, lb=True)).joint_velocity == pytest.approx(
        [0.5, 0, 0, 0, 0, -1.0]
    )
    with pytest.raises(ValueError, match="bindings.gamepad.wrist.pos: not one of joint_names"):
        MapperConfig(
            mode="joint-delta", joint_names=SO101, bindings={"gamepad": {"wrist.pos": "rx"}}
        )
    # the sim arm (no joint_names) keeps its positional command and 0..1 gripper
    cmd = Mapper(raw(mode="joint-delta")).command(pad({"rt": 1.0}, lb=True), now=0.0)
    assert cmd.joint_names == [] and len(cmd.joint_velocity) == 6


def follower(pos, names=SO101, **kw):
    return RobotState(
        robot_type="so101_follower",
        joint_names=list(names),
        joint_pos=np.array(pos, float),
        joint_vel=np.zeros(len(names)),
        ee_pos=np.zeros(3),
        ee_quat=np.array([1.0, 0, 0, 0]),
        gripper=0.0,
        **kw,
    )


class Leader:
    """A leader arm's readings, each with a stamp of its own."""

    def __init__(self, names=SO101):
        self.names, self.stamp = list(names), 0

    def __call__(self, pos, connected=True):
        self.stamp += 1
        return InputState(
            device="leader",
            connected=connected,
            stamp_ns=self.stamp,
            joints=dict(zip(self.names, map(float, pos), strict=True)),
        )


def target_mapper(**kw):
    cfg = dict(mode="joint-target", rate_hz=100.0, engage_distance=5.0, engage_speed=20.0)
    return Mapper(MapperConfig(**{**cfg, **kw}))


def test_joint_target_engages_directly_when_the_leader_is_within_engage_distance():
    m, lead = target_mapper(), Leader()
    m.robot_state(follower([0, 10, 20, 30, 40, 50]), now=0.0)
    cmd = m.command(lead([4, 6, 24, 26, 44, 54.9]), now=0.01)
    assert cmd.mode == "joint_target" and cmd.joint_names == SO101
    assert cmd.joint_target == pytest.approx([4, 6, 24, 26, 44, 54.9])  # the leader at once
    assert cmd.input_stamp_ns == lead.stamp
    (note,) = m.take_notes()
    assert "engaged directly" in note and "gripper.pos" in note


def test_joint_target_ramps_from_the_follower_pose_with_no_step_over_the_bound():
    m, lead = target_mapper(engage_speed=20.0, rate_hz=100.0), Leader()
    pose = np.array([0.0, 0, 0, 0, 0, 0])
    leader_pose = np.array([30.0, -12, 3, 0, 0, 60])
    m.robot_state(follower(pose), now=0.0)
    targets, t = [], 0.0
    while t < 5.0:
        t += 0.01
        m.robot_state(follower(pose), now=t)
        cmd = m.command(lead(leader_pose), now=t)
        targets.append(cmd.joint_target)
    moving, engaged = m.take_notes()
    assert "closing the gap at engage_speed 20/s" in moving and "engaged after a 3.0" in engaged
    steps = np.abs(np.diff(np.vstack([pose, *targets]), axis=0))
    assert targets[0] == pytest.approx(pose)  # starts where the follower is: no jump
    assert steps.max() <= 20.0 * 0.01 + 1e-9  # never faster than engage_speed
    assert targets[-1] == pytest.approx(leader_pose)  # 60 at 20/s: there after 3 s
    assert m.follower.phase == "following"
    # once engaged the target is the leader's pose itself
    assert m.command(lead(leader_pose + 1.0), now=t + 0.01).joint_target == pytest.approx(
        leader_pose + 1.0
    )


def test_a_moving_leader_is_followed_at_once_with_the_gap_closing_at_engage_speed():
    m, lead = target_mapper(engage_speed=20.0, rate_hz=100.0), Leader()
    pose = np.zeros(6)
    m.robot_state(follower(pose), now=0.0)
    t, targets, leaders = 0.0, [], []
    while m.follower.phase != "following" or not targets:
        leader_pose = 30.0 + 40.0 * np.sin(2 * np.pi * t / np.array([3.5, 4, 4.5, 5, 5.5, 6]))
        m.robot_state(follower(pose), now=t)
        targets.append(m.command(lead(leader_pose), now=t).joint_target)
        leaders.append(leader_pose)
        engaged_at, t = t, t + 0.01
        assert t < 10, "never engaged"
    gaps = np.array(targets) - np.array(leaders)
    assert targets[0] == pytest.approx(pose)  # starts where the follower is
    assert np.abs(np.diff(gaps, axis=0)).max() <= 20.0 * 0.01 + 1e-9  # closes at engage_speed
    assert np.all(np.abs(gaps[-1]) == 0)
    assert engaged_at == pytest.approx(30.0 / 20.0, abs=0.015)  # largest gap / engage_speed


def test_a_late_command_does_not_make_the_ramp_jump():
    m, lead = target_mapper(engage_speed=20.0, rate_hz=50.0), Leader()
    m.robot_state(follower(np.zeros(6)), now=0.0)
    first = m.command(lead(np.full(6, 50.0)), now=0.0).joint_target
    m.robot_state(follower(np.zeros(6)), now=0.09)
    later = m.command(lead(np.full(6, 50.0)), now=0.09).joint_target  # 90 ms late (in time)
    assert np.abs(later - first).max() == pytest.approx(20.0 / 50.0)  # one period's worth


def test_joint_target_holds_when_the_leader_goes_stale_or_disconnects_and_engages_again():
    m, lead = target_mapper(leader_timeout_s=0.1), Leader()
    m.robot_state(follower(np.zeros(6)), now=0.0)
    reading = lead(np.ones(6))
    assert m.command(reading, now=0.0) is not None
    assert m.command(reading, now=0.05) is not None  # a keepalive repeat, still fresh
    m.robot_state(follower(np.zeros(6)), now=0.2)
    assert m.command(reading, now=0.2) is None  # the same reading 0.2 s on: stale
    assert any("no leader reading" in n for n in m.take_notes())
    # back, but 40 away now: the engage rule again, from the follower's pose
    cmd = m.command(lead(np.full(6, 40.0)), now=0.21)
    assert cmd.joint_target == pytest.approx(np.zeros(6))
    assert "closing the gap" in m.take_notes()[0]
    assert m.command(lead(np.full(6, 40.0), connected=False), now=0.22) is None
    assert "not connected" in m.take_notes()[0]
    # a follower whose state stops: hold too
    m, lead = target_mapper(robot_timeout_s=0.25), Leader()
    m.robot_state(follower(np.zeros(6)), now=0.0)
    assert m.command(lead(np.zeros(6)), now=0.1) is not None
    assert m.command(lead(np.zeros(6)), now=0.3) is None
    assert "no follower state" in m.take_notes()[-1]
    assert target_mapper().command(lead(np.zeros(6)), now=0.0) is None  # none yet


def test_joint_target_offsets_signs_and_name_map():
    leader_names = ["pan", "lift", "elbow", "wrist", "roll", "grip"]
    m = target_mapper(
        joint_map=dict(zip(SO101, leader_names, strict=True)),
        joint_signs={"wrist_roll.pos": -1},
        joint_offsets={"shoulder_lift.pos": 2.5, "wrist_roll.pos": 1.0},
        engage_distance=100.0,
    )
    lead = Leader(leader_names)
    m.robot_state(follower(np.zeros(6)), now=0.0)
    cmd = m.command(lead([1, 2, 3, 4, 5, 6]), now=0.01)
    assert cmd.joint_names == SO101  # the follower's names, in its order
    assert cmd.joint_target == pytest.approx([1, 4.5, 3, 4, -4.0, 6])
    # a leader without a mapped joint: nothing is sent, and the log says which
    m = target_mapper(joint_map={"gripper.pos": "jaw"}, engage_distance=100.0)
    m.robot_state(follower(np.zeros(6)), now=0.0)
    assert m.command(Leader()(np.zeros(6)), now=0.01) is None
    assert "no joint 'jaw' for the follower's 'gripper.pos'" in m.take_notes()[0]
    with pytest.raises(ValueError, match="joint_signs.gripper.pos must be 1 or -1"):
        MapperConfig(mode="joint-target", joint_signs={"gripper.pos": 2.0})


SIM_ARM = ["waist", "shoulder", "elbow", "forearm_roll", "wrist_pitch", "wrist_roll"]


def sim_arm(pos, gripper=0.0):
    return RobotState(
        robot_type="teledemo_sim_arm",
        joint_names=list(SIM_ARM),
        joint_units=["rad"] * 6,
        joint_pos=np.array(pos, float),
        joint_vel=np.zeros(6),
        ee_pos=np.zeros(3),
        ee_quat=np.array([1.0, 0, 0, 0]),
        gripper=gripper,
    )


def policy_state(stamp, pos, gripper):
    joints = {**dict(zip(SIM_ARM, map(float, pos), strict=True)), "gripper": gripper}
    return InputState(device="policy", stamp_ns=stamp, joints=joints)


def test_a_policy_drives_the_sim_arm_with_its_gripper_and_radian_engage_defaults():
    m = Mapper(MapperConfig(mode="joint-target", rate_hz=30.0))
    m.robot_state(sim_arm([0.0] * 6), now=0.0)
    cmd = m.command(policy_state(1, [0.05, 0, 0, 0, 0, 0], 0.7), now=0.01)
    assert cmd.joint_target == pytest.approx([0.05, 0, 0, 0, 0, 0])  # within 0.1 rad: at once
    assert cmd.gripper == pytest.approx(0.7) and cmd.joint_names == SIM_ARM
    notes = m.take_notes()
    assert notes[0].startswith("control: a policy is in the rig (input/policy)")
    assert "engage_distance 0.1 of the policy" in notes[1]
    m = Mapper(MapperConfig(mode="joint-target", rate_hz=30.0))  # 1 rad away: a ramp
    m.robot_state(sim_arm([0.0] * 6), now=0.0)
    targets = []
    for k in range(1, 90):
        m.robot_state(sim_arm([0.0] * 6), now=k / 30)
        targets.append(m.command(policy_state(k, [1.0, 0, 0, 0, 0, 0], 2.0), now=k / 30))
    assert targets[0].joint_target[0] == pytest.approx(0.0)  # from the follower's pose
    steps = np.abs(np.diff([t.joint_target[0] for t in targets]))
    assert steps.max() <= 0.5 / 30 + 1e-9  # engage_speed 0.5 rad/s by default on radians
    assert targets[-1].joint_target[0] == pytest.approx(1.0) and targets[-1].gripper == 1.0


def test_a_reading_from_another_joint_device_engages_again_from_the_follower():
    m, lead = target_mapper(), Leader()
    m.robot_state(follower([0, 0, 0, 0, 0, 0]), now=0.0)
    m.command(lead([1, 0, 0, 0, 0, 0]), now=0.01)
    assert m.follower.phase == "following"
    other = InputState(device="leader_b", stamp_ns=99, joints=dict.fromkeys(SO101, 30.0))
    m.robot_state(follower([1, 0, 0, 0, 0, 0]), now=0.02)
    cmd = m.command(other, now=0.02)
    assert m.follower.phase == "ramping"
    assert cmd.joint_target == pytest.approx([1, 0, 0, 0, 0, 0])  # no jump to 30
    assert any("now following leader_b (was leader)" in n for n in m.take_notes())


def keys(stamp, x=0.0, **buttons):
    return InputState(device="keyboard", stamp_ns=stamp, axes={"x": x}, buttons=buttons)


class PolicyRig:
    """A joint-target mapper with a policy device and a keyboard, at 30 Hz."""

    def __init__(self, **takeover):
        cfg = MapperConfig(mode="joint-target", rate_hz=30.0, takeover=TakeoverConfig(**takeover))
        self.m = Mapper(cfg)
        self.t, self.k = 0.0, 0
        self.pose, self.grip = np.zeros(6), 0.0

    def tick(self, *states):
        self.t += 1 / 30
        self.k += 1
        self.m.robot_state(sim_arm(self.pose, self.grip), now=self.t)
        self.m.leader_state(policy_state(self.k, [0.8, 0, 0, 0, 0, 0], 1.0), now=self.t)
        for state in states:
            self.m.events(state, now=self.t)
            self.m.leader_state(state, now=self.t)
        cmd = self.m.command(None, now=self.t)
        if cmd is not None and cmd.mode == "joint_target":
            self.pose = cmd.joint_target.copy()  # a robot that reaches each target
        if cmd is not None:
            self.grip = cmd.gripper
        return cmd


def test_the_operator_takes_over_by_moving_and_hands_back_by_the_key():
    rig = PolicyRig()
    for _ in range(90):
        cmd = rig.tick()
    assert rig.m.control_source().source == "policy" and cmd.mode == "joint_target"
    assert cmd.joint_target[0] == pytest.approx(0.8)  # engaged, following the policy
    cmd = rig.tick(keys(1, x=1.0))  # W held: beyond the deadzone
    control = rig.m.control_source()
    assert (control.source, control.device, control.interventions) == ("human", "keyboard", 1)
    assert cmd.mode == "ee_velocity" and 0 < cmd.ee_velocity[0] < 0.25  # from rest, smoothed
    for k in range(30):
        cmd = rig.tick(keys(2 + k, x=0.0))  # let go: no handback_s, so still human
    assert rig.m.control_source().source == "human" and not np.any(cmd.ee_velocity)
    rig.pose = np.array([0.2, 0, 0, 0, 0, 0])  # where the operator left the arm
    assert rig.tick(keys(40, control_handback=True)) is None  # the policy's next step
    assert rig.m.control_source().source == "policy"
    cmd = rig.tick()
    assert cmd.joint_target[0] == pytest.approx(0.2)  # from the arm's pose: no jump to 0.8
    steps = [cmd.joint_target[0]]
    for _ in range(60):
        steps.append(rig.tick().joint_target[0])
    assert np.abs(np.diff(steps)).max() <= 0.5 / 30 + 1e-9 and steps[-1] == pytest.approx(0.8)
    notes = rig.m.take_notes()
    assert "control: policy -> human (keyboard moved)" in notes
    assert "control: human -> policy (keyboard: handback)" in notes


def test_control_goes_back_after_handback_s_and_a_pause_holds_the_robot():
    rig = PolicyRig(handback_s=0.5)
    for _ in range(5):
        rig.tick()
    rig.tick(keys(1, x=-1.0))
    assert rig.m.control_source().source == "human"
    for k in range(14):  # 0.47 s let go
        rig.tick(keys(2 + k))
    assert rig.m.control_source().source == "human"
    for k in range(3):
        rig.tick(keys(20 + k))
    control = rig.m.control_source()
    assert control.source == "policy" and control.reason == "keyboard let go for 0.5 s"
    assert rig.tick(keys(30, control_pause=True)) is None  # paused: nothing is sent
    assert rig.m.control_source().source == "paused" and rig.tick(keys(31)) is None
    assert rig.tick(keys(32, control_pause=True)) is None  # resumed: the policy's next step
    assert rig.tick(keys(33)).mode == "joint_target"


def test_after_a_pause_the_policy_is_engaged_on_its_next_reading_not_its_last():
    m = Mapper(MapperConfig(mode="joint-target", rate_hz=30.0))
    m.robot_state(sim_arm([0.0] * 6), now=0.0)
    assert m.command(policy_state(1, [0.05, 0, 0, 0, 0, 0], 0.0), now=0.01) is not None
    m.control_request(ControlRequest(action="pause"), now=0.02)
    m.robot_state(sim_arm([0.9, 0, 0, 0, 0, 0]), now=0.03)  # the scene reset meanwhile
    m.control_request(ControlRequest(action="resume"), now=0.04)
    stale = dataclasses.replace(m.devices["policy"][0])  # a keepalive: the same reading
    assert m.command(stale, now=0.05) is None  # the step from before the pause, not followed
    cmd = m.command(policy_state(2, [0.85, 0, 0, 0, 0, 0], 0.0), now=0.06)
    assert cmd.joint_target[0] == pytest.approx(0.85)  # engaged directly: no gap carried
    assert m.follower.phase == "following"


def test_a_leader_arm_takes_over_when_moved_and_is_followed_from_the_robot_pose():
    rig = PolicyRig()
    lead = {n: 0.0 for n in SIM_ARM}
    leader = lambda k: InputState(device="leader", stamp_ns=1000 + k, joints=dict(lead))  # noqa: E731
    for k in range(60):
        cmd = rig.tick(leader(k))
    assert rig.m.control_source().source == "policy"  # a still leader does not take over
    lead["waist"] = 0.15  # beyond the 0.1 rad engage distance
    cmd = rig.tick(leader(100))
    assert rig.m.control_source().source == "human" and cmd.mode == "joint_target"
    assert cmd.joint_target[0] == pytest.approx(rig.pose[0])  # the robot's pose, not a jump
    for k in range(60):
        cmd = rig.tick(leader(200 + k))
    assert cmd.joint_target[0] == pytest.approx(0.15)  # now following the leader


def test_without_a_policy_a_control_key_does_nothing_and_no_source_is_published():
    m = Mapper(MapperConfig(mode="joint-target"))
    assert m.events(keys(1, control_takeover=True), now=0.0) == []
    assert m.control_source() is None


def test_the_gripper_stays_closed_when_the_operator_takes_over():
    rig = PolicyRig()
    for _ in range(30):
        rig.tick()  # the policy closes the gripper (1.0), and the robot's follows
    assert rig.grip == 1.0
    cmd = rig.tick(keys(1, x=1.0))
    assert rig.m.control_source().source == "human" and cmd.gripper == pytest.approx(1.0)


def test_a_takeover_from_a_page_gives_control_to_the_first_device_that_moves():
    from teledemo.schemas import ControlRequest

    rig = PolicyRig()
    for _ in range(10):
        rig.tick()
    rig.m.control_request(ControlRequest(action="takeover", device="web page 1"), now=rig.t)
    assert rig.tick() is None  # a human has control, no device yet: the robot holds
    assert rig.m.control_source().source == "human"
    cmd = rig.tick(keys(1, x=1.0))
    assert rig.m.control_source().device == "keyboard" and cmd.mode == "ee_velocity"


def test_a_policy_that_sends_nan_is_held_not_followed():
    m = Mapper(MapperConfig(mode="joint-target", rate_hz=30.0))
    m.robot_state(sim_arm([0.0] * 6), now=0.0)
    assert m.command(policy_state(1, [float("nan"), 0, 0, 0, 0, 0], 0.5), now=0.01) is None
    assert any("not a number for waist" in n for n in m.take_notes())


def test_start_human_with_handback_s_waits_for_the_operator_to_let_go():
    rig = PolicyRig(start="human", handback_s=0.5)
    rig.tick()
    assert rig.m.control_source().source == "human"  # not handed back at the first tick
    for _ in range(20):
        rig.tick()
    assert rig.m.control_source().source == "policy"  # idle 0.5 s from the start


def test_a_handback_is_not_undone_by_the_leader_that_had_control():
    rig = PolicyRig()
    lead = {n: 0.0 for n in SIM_ARM}
    leader = lambda k: InputState(device="leader", stamp_ns=5000 + k, joints=dict(lead))  # noqa: E731
    rig.tick(leader(0))
    lead["waist"] = 0.3
    rig.tick(leader(1))
    assert rig.m.control_source().source == "human"
    rig.tick(leader(2), keys(3, control_handback=True))  # the leader still away at 0.3
    rig.tick(leader(4))
    assert rig.m.control_source().source == "policy"
