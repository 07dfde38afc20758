"""The keyboard backend under a real X server (Xvfb), keys typed by xdotool."""

from __future__ import annotations

import os
import subprocess
import time

import pytest

from teledemo.common.bus import Bus, SubMaster
from teledemo.schemas import InputState

from .conftest import process_cmd, zenoh_override
from .harness import wait_for_message

pytestmark = pytest.mark.slow  # every test here starts processes


def wait_for(sm: SubMaster, topic: str, check, timeout: float = 10.0) -> InputState:
    """The first keyboard state from now that passes check(): every message, since a tap
    may be followed at once by its release."""

    def ok(msg) -> bool:
        return isinstance(msg, InputState) and check(msg)

    return wait_for_message(sm, f"an input state on {topic}", ok, timeout, topic)


def test_keyboard_publishes_held_keys_as_axes(xvfb, zenoh_loopback, prefix):
    env = dict(os.environ, DISPLAY=xvfb)
    bus = Bus("test", prefix, zenoh_loopback)
    sm = SubMaster(bus, ["input/keyboard"], queued=["input/keyboard"])
    proc = subprocess.Popen(
        process_cmd(
            "input",
            "--set",
            "input.device=keyboard",
            "--set",
            f"rig.prefix={prefix}",
            "--set",
            zenoh_override(zenoh_loopback),
        ),
        env=env,
    )
    topic = "input/keyboard"

    def key(*args: str) -> None:
        subprocess.run(["xdotool", *args], env=env, check=True)

    try:
        idle = wait_for(sm, topic, lambda s: True, timeout=20)
        assert all(v == 0.0 for v in idle.axes.values())
        assert idle.buttons["enable"] is False
        key("keydown", "w")
        wait_for(sm, topic, lambda s: s.axes["x"] == 1.0)
        key("keydown", "d", "keydown", "space")
        held = wait_for(sm, topic, lambda s: s.axes["y"] == -1.0 and s.buttons["enable"])
        assert held.axes["x"] == 1.0 and held.axes["z"] == 0.0
        time.sleep(0.5)  # holding a key keeps it held: no auto-repeat release
        sm.update()
        assert sm[topic].axes["x"] == 1.0
        sm.drain()
        key("keyup", "w", "keyup", "d", "keyup", "space")
        wait_for(sm, topic, lambda s: s.axes["x"] == 0.0 and s.axes["y"] == 0.0)
        key("keydown", "r", "keydown", "q")
        up = wait_for(sm, topic, lambda s: s.axes["z"] == 1.0 and s.axes["yaw"] == 1.0)
        assert up.axes["x"] == 0.0
        key("keyup", "r", "keyup", "q")
        for xkey, button in (
            ("Right", "episode_end"),
            ("Left", "episode_rerecord"),
            ("Return", "episode_toggle"),
            ("BackSpace", "episode_discard"),
        ):
            key("key", xkey)  # a tap, press and release within one tick, is still seen
            wait_for(sm, topic, lambda s, b=button: s.buttons[b])
        for xkey, axis, sign in (
            ("s", "x", -1),
            ("f", "z", -1),
            ("e", "yaw", -1),
            ("i", "pitch", 1),
            ("k", "pitch", -1),
            ("l", "roll", 1),
            ("j", "roll", -1),
        ):
            key("keydown", xkey)
            wait_for(sm, topic, lambda s, a=axis, v=sign: s.axes[a] == v)
            key("keyup", xkey)
            wait_for(sm, topic, lambda s, a=axis: s.axes[a] == 0.0)
        key("key", "Escape")
        assert proc.wait(timeout=10) == 0  # Esc quits the input process cleanly
    finally:
        if proc.poll() is None:
            proc.kill()
        sm.close()
        bus.close()
