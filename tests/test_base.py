"""The mobile base scene: velocity commands move it as unicycle kinematics predict."""

import math

import numpy as np
import pytest

from teledemo.processes.sim_robot import BaseSim, SimRobotConfig
from teledemo.schemas import RobotCommand


def drive(base, v, w, seconds):
    cmd = RobotCommand(mode="base_velocity", base_velocity=np.array([v, w]))
    assert base.validate(cmd) is None
    for _ in range(round(seconds * base.rate_hz)):
        base.apply(cmd)
        base.step()


def new_base(**kw) -> BaseSim:
    return BaseSim(SimRobotConfig(robot="base", model="room_base", **kw), "teledemo_sim_base")


def test_straight_then_turn_then_arc_follow_the_kinematics():
    base = new_base()
    drive(base, 0.4, 0.0, 2.0)
    x, y, yaw = base.state(0).base_pose
    assert x == pytest.approx(0.8, abs=0.04) and abs(y) < 0.01 and abs(yaw) < 0.01
    drive(base, 0.0, 0.75, 2.0)
    x2, y2, yaw = base.state(0).base_pose
    assert yaw == pytest.approx(1.5, abs=0.05) and math.hypot(x2 - x, y2 - y) < 0.02
    v, w, t = 0.3, 0.5, 2.0  # an arc: the unicycle model's closed form
    base2 = new_base()
    drive(base2, v, w, t)
    x, y, yaw = base2.state(0).base_pose
    assert yaw == pytest.approx(w * t, abs=0.05)
    assert x == pytest.approx(v / w * math.sin(w * t), abs=0.04)
    assert y == pytest.approx(v / w * (1 - math.cos(w * t)), abs=0.04)
    assert base2.state(0).base_velocity == pytest.approx([v, w], abs=0.03)


def test_speed_limits_hold_and_walls_stop_it():
    base = new_base(max_linear=0.5)
    drive(base, 2.0, 0.0, 1.0)
    assert base.hits["velocity"] > 0
    assert base.state(0).base_velocity[0] == pytest.approx(0.5, abs=0.03)
    drive(base, 0.5, 0.0, 12.0)  # towards the east wall at x = 3
    assert base.state(0).base_pose[0] < 2.95 - 0.25 + 0.05  # the chassis front stops at it
    assert base.state(0).robot_type == "teledemo_sim_base"
    wrong = RobotCommand(mode="ee_velocity")
    assert "not supported by a mobile base" in base.validate(wrong)
