import numpy as np

from teledemo.processes.sim_robot import ArmSim, SimRobotConfig
from teledemo.schemas import RobotCommand


def run(sim, cmd, ticks):
    for _ in range(ticks):
        assert sim.validate(cmd) is None
        sim.apply(cmd)
        sim.step()


def test_cartesian_delta_moves_the_end_effector_that_way():
    sim = ArmSim(SimRobotConfig())
    start, _ = sim.state(0)
    run(sim, RobotCommand(mode="ee_delta", ee_delta=np.array([0, 0, 0.005, 0, 0, 0])), 30)
    end, _ = sim.state(0)
    moved = end.ee_pos - start.ee_pos
    assert 0.1 < moved[2] < 0.17  # asked for 30 x 5 mm up
    assert abs(moved[0]) < 0.02 and abs(moved[1]) < 0.02


def test_grasp_and_lift_the_cube():
    sim = ArmSim(SimRobotConfig())
    cube = sim.model.body("cube").id
    cube_pos = sim.data.xpos[cube].copy()

    def goto(target, grip, ticks):
        for _ in range(ticks):
            ee = sim.state(0)[0].ee_pos
            step = np.clip(target - ee, -0.008, 0.008)
            sim.apply(RobotCommand(mode="ee_delta", ee_delta=np.r_[step, 0, 0, 0], gripper=grip))
            sim.step()

    goto(cube_pos + [0, 0, 0.1], 0.0, 40)
    goto(cube_pos, 0.0, 40)
    goto(cube_pos, 1.0, 20)
    goto(cube_pos + [0, 0, 0.15], 1.0, 40)
    assert sim.data.xpos[cube][2] > cube_pos[2] + 0.1
    assert 0.2 < sim.state(0)[0].gripper < 0.9


def test_bad_commands_are_rejected_with_a_reason():
    sim = ArmSim(SimRobotConfig())
    nan = RobotCommand(mode="ee_delta", ee_delta=np.array([np.nan, 0, 0, 0, 0, 0]))
    assert "NaN" in sim.validate(nan)
    assert "shape" in sim.validate(RobotCommand(mode="ee_delta", ee_delta=np.zeros(3)))
    assert "not supported" in sim.validate(RobotCommand(mode="base_velocity"))


def test_workspace_and_joint_limits_hold():
    sim = ArmSim(SimRobotConfig(workspace_max=[0.7, 0.45, 0.3]))
    run(sim, RobotCommand(mode="ee_delta", ee_delta=np.array([0, 0, 0.02, 0, 0, 0])), 60)
    assert sim.target_pos[2] <= 0.3 + 1e-9
    cmd = RobotCommand(mode="joint_target", joint_target=np.full(6, 10.0))
    sim.apply(cmd)
    assert np.all(sim.q_target <= sim.limits[:, 1])
