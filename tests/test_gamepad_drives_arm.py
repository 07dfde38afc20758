"""End to end: a gamepad FIFO drives input -> mapper -> sim_robot, all real processes."""

from __future__ import annotations

import subprocess
import time

import numpy as np

from teledemo.common.bus import Bus, SubMaster
from teledemo.schemas import RobotState, topics

from .conftest import process_cmd, zenoh_override
from .evdev_fifo import EventFifo


def ee(sm: SubMaster, settle: float = 0.4) -> np.ndarray:
    end = time.monotonic() + settle
    while time.monotonic() < end:
        sm.update(timeout=0.02)
    state = sm[topics.ROBOT_STATE]
    assert isinstance(state, RobotState)
    return state.ee_pos.copy()


def test_left_stick_moves_the_arm_and_releasing_deadman_stops_it(tmp_path, zenoh_loopback, prefix):
    fifo = EventFifo(tmp_path / "event0")
    common = ["--set", f"rig.prefix={prefix}", "--set", zenoh_override(zenoh_loopback)]
    procs = [
        subprocess.Popen(process_cmd("sim_robot", *common)),
        subprocess.Popen(process_cmd("mapper", *common, "--set", "mapper.smoothing=none")),
        subprocess.Popen(process_cmd("input", *common, "--set", "input.device=gamepad",
                                     "--set", f"input.gamepad.path={fifo.path}")),
    ]  # fmt: skip
    bus = Bus("test", prefix, zenoh_loopback)
    sm = SubMaster(bus, [topics.ROBOT_STATE])
    try:
        deadline = time.monotonic() + 30
        while sm[topics.ROBOT_STATE] is None:
            assert time.monotonic() < deadline, "no robot state"
            sm.update(timeout=0.1)
        ee(sm, 1.5)  # the arm settles on its servos after start-up
        fifo.plug()
        start = ee(sm)
        fifo.abs(Y=-32768)  # left stick up, dead-man not held: nothing moves
        still = ee(sm, 0.6)
        assert np.linalg.norm(still - start) < 0.003
        fifo.key("TL", True)  # hold LB: the arm moves forward (+x)
        moved = ee(sm, 0.6)
        assert moved[0] - still[0] > 0.05
        assert abs(moved[1] - still[1]) < 0.02 and abs(moved[2] - still[2]) < 0.02
        fifo.key("TL", False)  # release: the target stops at once, stick still pushed
        stopped = ee(sm, 0.8)  # the servos settle onto it (slower on a loaded machine)
        later = ee(sm, 0.6)
        assert np.linalg.norm(later - stopped) < 0.005
        fifo.key("TL", True)
        fifo.abs(Y=0, X=32767)  # stick right: -y
        right = ee(sm, 0.6)
        assert later[1] - right[1] > 0.05
    finally:
        fifo.unplug()
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=20)
        bus.close()
