"""Gamepad and spacemouse backends reading real evdev event bytes from a FIFO, and the
terminal backend driven through a pty. Each runs as a real input process on the bus."""

from __future__ import annotations

import os
import pty
import subprocess
import time

import pytest

from teledemo.common.bus import Bus, SubMaster
from teledemo.processes.input_devices.terminal import parse_keys
from teledemo.schemas import InputState

from .conftest import process_cmd, zenoh_override
from .evdev_fifo import EventFifo


class InputProcess:
    def __init__(self, device, zenoh_section, prefix, *sets, **popen):
        args = [
            "--set",
            f"input.device={device}",
            "--set",
            f"rig.prefix={prefix}",
            "--set",
            zenoh_override(zenoh_section),
        ]
        for s in sets:
            args += ["--set", s]
        self.proc = subprocess.Popen(
            process_cmd("input", *args), stderr=subprocess.PIPE, text=True, **popen
        )
        self.bus = Bus("test", prefix, zenoh_section)
        self.topic = f"input/{device}"
        self.sm = SubMaster(self.bus, [self.topic], queued=[self.topic])

    def wait_for(self, check, timeout=10.0) -> InputState:
        """The first state, among every one published, that passes `check` (a state that
        lasts one event, like a relative spacemouse push, is seen too)."""
        deadline = time.monotonic() + timeout
        last = None
        while time.monotonic() < deadline:
            self.sm.update(timeout=0.02)
            for _t, _r, msg in self.sm.drain():
                last = msg
                if isinstance(msg, InputState) and check(msg):
                    return msg
        raise AssertionError(f"condition not met; last state {last}")

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.terminate()
        _, err = self.proc.communicate(timeout=20)
        self.bus.close()
        return err


@pytest.fixture
def fifo(tmp_path):
    f = EventFifo(tmp_path / "event0")
    yield f
    f.unplug()


@pytest.mark.slow
def test_gamepad_axes_deadzone_buttons_unplug_replug(fifo, zenoh_loopback, prefix):
    dev = InputProcess(
        "gamepad",
        zenoh_loopback,
        prefix,
        f"input.gamepad.path={fifo.path}",
        "input.gamepad.retry_s=0.2",
    )
    try:
        state = dev.wait_for(lambda s: True, timeout=20)
        assert state.connected is False and all(v == 0 for v in state.axes.values())
        fifo.plug()
        dev.wait_for(lambda s: s.connected)
        fifo.abs(X=32767, Y=-32768)  # left stick full right and full up
        s = dev.wait_for(lambda s: s.axes["lx"] == 1.0)
        assert s.axes["ly"] == 1.0  # up is positive
        fifo.abs(X=2000, Y=0)  # 6% deflection: inside the default 10% deadzone
        s = dev.wait_for(lambda s: s.axes["lx"] == 0.0)
        fifo.abs(X=-16384)  # half left: (0.5 - 0.1) / 0.9 after the deadzone
        s = dev.wait_for(lambda s: s.axes["lx"] < 0)
        assert s.axes["lx"] == pytest.approx(-(0.5 - 0.1) / 0.9, abs=0.01)
        fifo.abs(RZ=1023, HAT0Y=-1)  # right trigger full, D-pad up
        s = dev.wait_for(lambda s: s.axes["rt"] == 1.0)
        assert s.axes["dpad_y"] == 1.0 and s.axes["lt"] == 0.0
        fifo.key("SOUTH", True)
        dev.wait_for(lambda s: s.buttons["a"])
        fifo.key("SOUTH", False)
        dev.wait_for(lambda s: not s.buttons["a"])
        fifo.send((1, 0x133, 1), (1, 0x133, 0))  # X pressed and released in one report
        dev.wait_for(lambda s: s.buttons["x"])  # a tap is still seen once
        fifo.key("TL", True)
        dev.wait_for(lambda s: s.buttons["lb"])
        fifo.unplug()  # the writer goes away: the pad was pulled out
        s = dev.wait_for(lambda s: not s.connected)
        assert all(v == 0 for v in s.axes.values()) and not any(s.buttons.values())
        assert dev.proc.poll() is None  # still running
        fifo.plug()  # plugged back in
        dev.wait_for(lambda s: s.connected)
        fifo.abs(Y=32767)
        dev.wait_for(lambda s: s.axes["ly"] == -1.0)
    finally:
        err = dev.stop()
    assert "unplugged" in err


@pytest.mark.slow
def test_dualsense_layout(fifo, zenoh_loopback, prefix):
    dev = InputProcess(
        "gamepad",
        zenoh_loopback,
        prefix,
        f"input.gamepad.path={fifo.path}",
        "input.gamepad.layout=dualsense",
    )
    try:
        fifo.plug()
        fifo.abs(X=255, Y=128, Z=255)
        s = dev.wait_for(lambda s: s.axes["lx"] == 1.0)
        assert s.axes["ly"] == 0.0 and s.axes["lt"] == 1.0
        fifo.key("WEST", True)  # square: x by position
        dev.wait_for(lambda s: s.buttons["x"] and not s.buttons["y"])
    finally:
        dev.stop()


@pytest.mark.slow
def test_gamepad_troubleshooting_when_no_device(zenoh_loopback, prefix, tmp_path):
    missing = tmp_path / "event9"
    dev = InputProcess("gamepad", zenoh_loopback, prefix, f"input.gamepad.path={missing}")
    try:
        state = dev.wait_for(lambda s: True, timeout=20)
        assert state.connected is False
        time.sleep(0.5)
    finally:
        err = dev.stop()
    assert f"{missing} does not exist" in err
    assert "ls -la /dev/input" in err and "input group" in err
    auto = InputProcess("gamepad", zenoh_loopback, prefix + "_auto")
    try:
        auto.wait_for(lambda s: not s.connected, timeout=20)
        time.sleep(0.5)
    finally:
        err = auto.stop()
    assert "gamepad: no device found; tried" in err and "log in again" in err


@pytest.mark.slow
def test_spacemouse_axes_signs_scale_buttons(fifo, zenoh_loopback, prefix):
    dev = InputProcess(
        "spacemouse",
        zenoh_loopback,
        prefix,
        f"input.spacemouse.path={fifo.path}",
        "input.spacemouse.axes.z.scale=0.5",
    )
    try:
        fifo.plug()
        fifo.rel(Y=-350, Z=-350, RZ=175)  # push forward, pull up, twist right
        s = dev.wait_for(lambda s: s.axes["x"] > 0.9)
        assert s.axes["z"] == pytest.approx((0.5 - 0.05) / 0.95, abs=0.02)  # scaled by 0.5
        assert s.axes["yaw"] == pytest.approx(-(0.5 - 0.05) / 0.95, abs=0.02)
        dev.wait_for(lambda s: s.axes["x"] == 0.0, timeout=2)  # no more reports: released
        fifo.key("0", True)
        dev.wait_for(lambda s: s.buttons["enable"])
        fifo.key("1", True)
        dev.wait_for(lambda s: s.buttons["gripper_toggle"])
    finally:
        dev.stop()


def test_terminal_keys_parse():
    assert parse_keys(b"wA \r\x1b[C\x1b[D\x7f\x1b") == [
        "w",
        "a",
        "space",
        "enter",
        "right",
        "left",
        "backspace",
        "esc",
    ]
    # Delete, Home, F1, F5, Ctrl+Right and Alt+w are consumed whole: none of them is Esc.
    assert parse_keys(b"\x1b[3~\x1b[H\x1bOP\x1b[15~\x1b[1;5C\x1bw") == []


@pytest.mark.slow
def test_terminal_backend_through_a_pty(zenoh_loopback, prefix):
    master, slave = pty.openpty()
    dev = InputProcess(
        "terminal",
        zenoh_loopback,
        prefix,
        f"input.terminal.tty={os.ttyname(slave)}",
        "input.terminal.initial_hold_s=0.4",
        "input.terminal.repeat_hold_s=0.1",
        stdin=subprocess.DEVNULL,
    )
    try:
        dev.wait_for(lambda s: True, timeout=20)
        time.sleep(0.3)  # the backend has the terminal in cbreak mode
        os.write(master, b"w")
        t0 = time.monotonic()
        dev.wait_for(lambda s: s.axes["x"] == 1.0)
        # Key repeat every 50 ms keeps it held for as long as it goes on.
        end = time.monotonic() + 0.8
        while time.monotonic() < end:
            os.write(master, b"w")
            time.sleep(0.05)
        dev.sm.update()
        assert dev.sm[dev.topic].axes["x"] == 1.0
        dev.sm.drain()
        dev.wait_for(lambda s: s.axes["x"] == 0.0, timeout=2)  # let go: stops soon
        assert time.monotonic() - t0 > 0.8
        os.write(master, b"d")
        dev.wait_for(lambda s: s.axes["y"] == -1.0)
        os.write(master, b"\x1b[C")  # right arrow: end the episode early
        dev.wait_for(lambda s: s.buttons["episode_end"])
        os.write(master, b"\x1b")  # Esc quits
        assert dev.proc.wait(timeout=10) == 0
    finally:
        dev.stop()
        os.close(master)
        os.close(slave)


@pytest.mark.slow
def test_spacemouse_absolute_axes(fifo, zenoh_loopback, prefix):
    """Newer spacemice report ABS_X..ABS_RZ: the same axes, signs and scale as REL, but an
    absolute value stands until the device reports another; silence is not a release."""
    dev = InputProcess("spacemouse", zenoh_loopback, prefix, f"input.spacemouse.path={fifo.path}")
    try:
        fifo.plug()
        pushed = fifo.abs(Y=-350, RX=175)  # push forward, tilt half
        s = dev.wait_for(lambda s: s.axes["x"] == 1.0)
        assert s.axes["pitch"] == pytest.approx(-(0.5 - 0.05) / 0.95, abs=0.02)
        assert s.axes["y"] == s.axes["z"] == 0.0
        # A state published well after stale_s (0.1 s) with no report since: still pushed.
        held = dev.wait_for(lambda s: s.stamp_ns > pushed + 500_000_000)
        assert held.axes["x"] == 1.0 and held.axes["pitch"] == s.axes["pitch"]
        fifo.abs(Y=0, RX=0)  # let go: the device reports the centre
        dev.wait_for(lambda s: s.axes["x"] == 0.0 and s.axes["pitch"] == 0.0)
    finally:
        dev.stop()
