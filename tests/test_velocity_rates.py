"""Commands are velocities: the mapper and the robot driver may run at different rates and
the hand still moves at pos_scale in the robot's own time. Real mapper and sim_robot
processes on a real bus; the test plays the keyboard, checks the commands carry pos_scale
whatever the mapper's rate, and measures the speed from robot/state against the sim time
of the same tick (sim/state, same stamp), so a stalled tick on a loaded machine does not
count as time the hand stood still."""

from __future__ import annotations

import subprocess
import time

import numpy as np
import pytest

from teledemo.common.bus import Bus, PubMaster, SubMaster
from teledemo.common.rate import Ratekeeper
from teledemo.schemas import InputState, RobotCommand, RobotState, SimState, topics

from .conftest import process_cmd, zenoh_override

pytestmark = pytest.mark.slow  # every test here starts processes

POS_SCALE = 0.12  # m/s: 2.2 s of it along +y stays clear of the edge of reach (y 0.33 m)
DRIVE_S = 2.2
WINDOW_S = (0.4, 1.6)  # sim time after the hand starts moving: past the servos' lag
INPUT_HZ = 50  # a gamepad's report rate: each new input is mapped at once, so commands go
# out faster than the mapper's least rate, as they do from a real device


@pytest.mark.parametrize(("robot_hz", "mapper_hz"), [(100, 30), (30, 100)])
def test_the_hand_moves_at_pos_scale_whatever_the_two_rates(
    zenoh_loopback, prefix, robot_hz, mapper_hz
):
    common = ["--set", f"rig.prefix={prefix}", "--set", zenoh_override(zenoh_loopback)]
    procs = [
        subprocess.Popen(
            process_cmd("sim_robot", *common, "--set", f"sim_robot.rate_hz={robot_hz}")
        ),
        subprocess.Popen(
            process_cmd(
                "mapper",
                *common,
                "--set",
                f"mapper.rate_hz={mapper_hz}",
                "--set",
                "mapper.smoothing=none",
                "--set",
                f"mapper.pos_scale={POS_SCALE}",
            )
        ),
    ]
    bus = Bus("keyboard", prefix, zenoh_loopback)
    pm = PubMaster(bus)
    sm = SubMaster(bus, [], queued=[topics.ROBOT_STATE, topics.ROBOT_COMMAND, topics.SIM_STATE])
    rk = Ratekeeper(INPUT_HZ)
    try:
        # Live first: a command made from our own input, and robot states, both arrive.
        deadline = time.monotonic() + 30
        heard, states = False, 0
        while not (heard and states > 10):
            assert time.monotonic() < deadline, "mapper or sim_robot did not come up"
            sent = pm.send("input/keyboard", InputState(device="keyboard", axes={"y": 0.0}))
            sm.update(timeout=0.1)
            for _t, _r, msg in sm.drain():
                heard |= isinstance(msg, RobotCommand) and msg.input_stamp_ns == sent.stamp_ns
                states += isinstance(msg, RobotState)
        ee_at, sim_time_at, commands = {}, {}, []
        end = time.monotonic() + DRIVE_S
        while time.monotonic() < end:
            pm.send("input/keyboard", InputState(device="keyboard", axes={"y": 1.0}))
            sm.update()
            for _t, _r, m in sm.drain():
                if isinstance(m, RobotState):
                    ee_at[m.stamp_ns] = m.ee_pos
                elif isinstance(m, SimState):
                    sim_time_at[m.stamp_ns] = m.sim_time
                elif isinstance(m, RobotCommand):
                    commands.append(m.ee_velocity)
            rk.keep_time()
        pm.send("input/keyboard", InputState(device="keyboard", axes={"y": 0.0}))
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=20)
        bus.close()
    driving = np.array([v for v in commands if v[1] > 0])
    assert len(driving) > 0.5 * INPUT_HZ * DRIVE_S, "too few commands"
    assert driving == pytest.approx(np.tile([0, POS_SCALE, 0, 0, 0, 0], (len(driving), 1)))
    stamps = sorted(set(ee_at) & set(sim_time_at))
    t = np.array([sim_time_at[s] for s in stamps])
    ee = np.array([ee_at[s] for s in stamps])
    moving = np.flatnonzero(ee[:, 1] - ee[0, 1] > 0.003)
    assert len(moving), f"the hand never moved: {ee[-1]}"
    t0 = t[moving[0]]
    inside = (t >= t0 + WINDOW_S[0]) & (t <= t0 + WINDOW_S[1])
    assert inside.sum() > 0.8 * robot_hz * (WINDOW_S[1] - WINDOW_S[0]), "robot/state too sparse"
    speed = np.polyfit(t[inside], ee[inside, 1], 1)[0]
    assert speed == pytest.approx(POS_SCALE, rel=0.05), (robot_hz, mapper_hz, speed)
    assert np.ptp(ee[inside][:, [0, 2]], axis=0).max() < 0.005  # straight along y
