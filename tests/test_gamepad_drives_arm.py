"""End to end: a gamepad FIFO drives input -> mapper -> sim_robot, all real processes."""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable

import numpy as np
import pytest

from teledemo.common.bus import Bus, SubMaster
from teledemo.schemas import InputState, RobotState, topics

from .conftest import process_cmd, zenoh_override
from .evdev_fifo import EventFifo

pytestmark = pytest.mark.slow  # every test here starts processes


def latest(sm: SubMaster, settle: float = 0.4) -> RobotState:
    end = time.monotonic() + settle
    while time.monotonic() < end:
        sm.update(timeout=0.02)
    state = sm[topics.ROBOT_STATE]
    assert isinstance(state, RobotState)
    return state


def until(
    sm: SubMaster, reached: Callable[[RobotState], bool], timeout: float = 10.0
) -> RobotState:
    """The first state for which reached(state) holds; the arm's speed is the sim's,
    and a loaded machine runs the sim slower than the wall clock."""
    deadline = time.monotonic() + timeout
    while not reached(state := latest(sm, 0.02)):
        assert time.monotonic() < deadline, f"not reached in {timeout} s: {state.ee_pos}"
    return state


def settled(sm: SubMaster, timeout: float = 10.0) -> RobotState:
    """The state once the end effector has moved under 1 mm over 6 states (0.2 s of sim):
    its servos have caught up with their target. Counted in states, not slept on, for the
    same reason (a stalled sim would look still)."""
    deadline = time.monotonic() + timeout
    before = latest(sm, 0.0)
    while True:
        now = latest(sm, 0.02)
        if now.seq - before.seq >= 6:
            if np.linalg.norm(now.ee_pos - before.ee_pos) < 0.001:
                return now
            before = now
        assert time.monotonic() < deadline, f"the arm still moves after {timeout} s"


def applied(
    sm: SubMaster, inputs: SubMaster, shows: Callable[[InputState], bool], timeout: float = 10.0
) -> RobotState:
    """The first robot state that applied a command made from an input state for which
    shows(input) holds: input -> mapper -> robot is live and has that input. A window that
    watches for nothing to happen starts from here, not from a guess."""
    deadline = time.monotonic() + timeout
    stamp = None
    while stamp is None:
        assert time.monotonic() < deadline, f"the input never showed it in {timeout} s"
        inputs.update(timeout=0.02)
        stamp = next(
            (m.stamp_ns for _t, _r, m in inputs.drain() if isinstance(m, InputState) and shows(m)),
            None,
        )
    return until(sm, lambda s: s.command_input_stamp_ns >= stamp, timeout)


def test_left_stick_moves_the_arm_and_releasing_deadman_stops_it(tmp_path, zenoh_loopback, prefix):
    fifo = EventFifo(tmp_path / "event0")
    common = ["--set", f"rig.prefix={prefix}", "--set", zenoh_override(zenoh_loopback)]
    procs = [
        subprocess.Popen(process_cmd("sim_robot", *common)),
        subprocess.Popen(process_cmd("mapper", *common, "--set", "mapper.smoothing=none")),
        subprocess.Popen(
            process_cmd(
                "input",
                *common,
                "--set",
                "input.device=gamepad",
                "--set",
                f"input.gamepad.path={fifo.path}",
            )
        ),
    ]
    bus = Bus("test", prefix, zenoh_loopback)
    sm = SubMaster(bus, [topics.ROBOT_STATE])
    inputs = SubMaster(bus, [], queued=["input/gamepad"])
    try:
        deadline = time.monotonic() + 30
        while sm[topics.ROBOT_STATE] is None:
            assert time.monotonic() < deadline, "no robot state"
            sm.update(timeout=0.1)
        start = settled(sm).ee_pos  # the arm settles on its servos after start-up
        fifo.plug()
        fifo.abs(Y=-32768)  # left stick up, dead-man not held: nothing moves
        applied(sm, inputs, lambda s: s.axes["ly"] == 1.0 and not s.buttons["lb"])
        still = latest(sm, 0.6).ee_pos
        assert np.linalg.norm(still - start) < 0.003
        fifo.key("TL", True)  # hold LB: the arm moves forward (+x)
        moved = until(sm, lambda s: s.ee_pos[0] - still[0] > 0.05).ee_pos
        assert abs(moved[1] - still[1]) < 0.02 and abs(moved[2] - still[2]) < 0.02
        fifo.key("TL", False)  # release: the target stops at once, stick still pushed
        applied(sm, inputs, lambda s: s.axes["ly"] == 1.0 and not s.buttons["lb"])
        stopped = settled(sm)
        # it stops within a few control ticks (8 mm each at full stick) and stays stopped;
        # loose, for the state -> test -> input -> mapper -> robot trip on a loaded machine
        assert np.linalg.norm(stopped.ee_pos - moved) < 0.1, "ran on after release"
        later = latest(sm, 0.6)
        assert np.abs(later.joint_target - stopped.joint_target).max() < 1e-4
        assert np.linalg.norm(later.ee_pos - stopped.ee_pos) < 0.002
        fifo.key("TL", True)
        fifo.abs(Y=0, X=32767)  # stick right: -y
        right = until(sm, lambda s: later.ee_pos[1] - s.ee_pos[1] > 0.05).ee_pos
        assert abs(right[0] - later.ee_pos[0]) < 0.02
    finally:
        fifo.unplug()
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=20)
        bus.close()
