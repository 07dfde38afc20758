import math

import numpy as np
import pytest

from teledemo.common.config import ConfigError, build
from teledemo.processes.mapper import Mapper, MapperConfig
from teledemo.processes.robot_driver import LoopSafety
from teledemo.schemas import InputState, MapperParams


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
        {"smoothing": "none", "pos_scale": 0.3, "rate_hz": 30,
         "bindings": {"gamepad": {"x": "-ry", "z": "lx"}, "keyboard": {"y": "-x"}}},
        "launch.yaml: mapper",
    )  # fmt: skip
    m = Mapper(cfg)
    x, y, z, *_rot = m.command(pad({"ry": 1.0, "lx": -0.5, "ly": 1.0}, lb=True)).ee_velocity
    assert x == pytest.approx(-0.3)  # -ry: flipped
    assert z == pytest.approx(-0.5 * 0.3)  # lx, as it is
    assert y == 0.0  # ly drove x by default: the defaults are gone
    x, y, *_ = Mapper(cfg).command(keyboard({"x": 1.0})).ee_velocity
    assert x == 0.0 and y == pytest.approx(-0.3)
