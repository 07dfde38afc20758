import numpy as np

from teledemo.processes.mapper import CartesianMapper, MapperConfig
from teledemo.schemas import InputState


def keyboard(axes=None, **buttons):
    return InputState(device="keyboard", axes=axes or {}, buttons=buttons)


def test_no_motion_without_the_deadman_button():
    m = CartesianMapper(MapperConfig(pos_scale=0.3, rate_hz=30))
    cmd = m.command(keyboard({"x": 1.0}, enable=False))
    assert np.all(cmd.ee_delta == 0)
    cmd = m.command(keyboard({"x": 1.0, "yaw": -1.0}, enable=True))
    assert cmd.ee_delta[0] == np.float64(0.3 / 30)
    assert cmd.ee_delta[5] == np.float64(-1.0 / 30)


def test_scripted_needs_no_deadman_and_nan_gives_no_motion():
    m = CartesianMapper(MapperConfig())
    cmd = m.command(InputState(device="scripted", axes={"z": 0.5, "gripper": 1.0}))
    assert cmd.ee_delta[2] > 0 and cmd.gripper == 1.0
    cmd = m.command(InputState(device="scripted", axes={"z": float("nan")}))
    assert np.all(cmd.ee_delta == 0)


def test_stale_or_disconnected_device_gives_zero_motion():
    m = CartesianMapper(MapperConfig(deadman=False))
    assert np.all(m.command(None).ee_delta == 0)
    state = InputState(device="pad", connected=False, axes={"x": 1.0})
    assert np.all(m.command(state).ee_delta == 0)


def test_button_edges_become_episode_events():
    m = CartesianMapper(MapperConfig())
    assert [e.action for e in m.events(keyboard(episode_toggle=True))] == ["start"]
    assert m.events(keyboard(episode_toggle=True)) == []  # still held: no new event
    m.recording = True
    m.events(keyboard(episode_toggle=False))
    assert [e.action for e in m.events(keyboard(episode_toggle=True))] == ["stop"]
    events = m.events(keyboard(label_success=True, episode_discard=True))
    assert sorted(e.action for e in events) == ["discard", "label"]
    m.events(keyboard(gripper_toggle=True))
    assert m.gripper == 1.0
