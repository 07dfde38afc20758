import numpy as np
import pytest

from teledemo.common.config import ConfigError, build
from teledemo.processes.drivers import robot_driver
from teledemo.processes.mapper import Mapper, MapperConfig
from teledemo.processes.sim_robot import ArmSim, SimRobotConfig
from teledemo.schemas import InputState, RobotCommand


def arm(cfg: SimRobotConfig | None = None) -> ArmSim:
    return ArmSim(cfg or SimRobotConfig(), "test_arm")


def run(sim, cmd, ticks):
    for _ in range(ticks):
        assert sim.validate(cmd) is None
        sim.apply(cmd)
        sim.step()


def ee_velocity(*v) -> RobotCommand:
    return RobotCommand(mode="ee_velocity", ee_velocity=np.array(v, dtype=float))


def test_cartesian_velocity_moves_the_end_effector_that_way():
    sim = arm()
    start = sim.state(0)
    run(sim, ee_velocity(0, 0, 0.15, 0, 0, 0), 30)
    end = sim.state(0)
    moved = end.ee_pos - start.ee_pos
    assert 0.1 < moved[2] < 0.17  # asked for 1 s at 0.15 m/s up
    assert abs(moved[0]) < 0.02 and abs(moved[1]) < 0.02


@pytest.mark.parametrize("rate_hz", [20.0, 30.0, 100.0, 240.0])
def test_a_velocity_moves_the_hand_as_far_whatever_the_control_rate(rate_hz):
    """The driver integrates over its own period: 1 s at 0.1 m/s is 10 cm at any rate."""
    sim = arm(SimRobotConfig(rate_hz=rate_hz))
    start = sim.state(0).ee_pos
    run(sim, ee_velocity(0.1, 0, 0, 0, 0, 0), round(rate_hz))
    assert sim.target_pos[0] - start[0] == pytest.approx(0.1, rel=0.01)
    run(sim, ee_velocity(0, 0, 0, 0, 0, 0), round(rate_hz / 2))  # let go and settle
    assert sim.state(0).ee_pos[0] - start[0] == pytest.approx(0.1, rel=0.05)


@pytest.mark.parametrize("rate_hz", [30.0, 100.0])
def test_joint_velocity_turns_the_joint_at_that_rate(rate_hz):
    sim = arm(SimRobotConfig(rate_hz=rate_hz))
    start = sim.q_target.copy()
    speed = np.array([0.5, 0, 0, 0, 0, -0.25])
    run(sim, RobotCommand(mode="joint_velocity", joint_velocity=speed), round(rate_hz / 2))
    assert sim.q_target - start == pytest.approx(speed / 2, abs=1e-9)


def test_at_the_edge_of_reach_the_hand_stops_and_stays():
    """Driving forward past what the arm can reach, the hand goes forward to the edge and
    never back, does not sag or drift sideways, stays where it stopped, and counts each
    tick at the edge as a workspace hit."""
    sim = arm()
    start = sim.state(0).ee_pos
    xs = []
    for _ in range(4 * 30):  # 4 s of full forward at 0.25 m/s: past the edge after 0.6 s
        run(sim, ee_velocity(0.25, 0, 0, 0, 0, 0), 1)
        xs.append(sim.state(0).ee_pos)
    xs = np.array(xs)
    assert xs[-1, 0] - start[0] > 0.1  # it did go forward, to the edge
    assert np.all(np.diff(xs[:, 0]) > -0.001)  # and never back
    assert np.abs(xs[:, 2] - start[2]).max() < 0.003  # nor down
    assert np.abs(xs[:, 1] - start[1]).max() < 0.003
    assert np.ptp(xs[-60:], axis=0).max() < 0.001  # it stays where it stopped
    assert sim.hits["workspace"] > 30  # each tick at the edge is a workspace hit


def test_the_arm_holds_still_where_it_is_let_go():
    """Once let go, the hand stays where it was let go and the wrist is still: links
    that overlap at rest must not make the servos fight a contact."""
    sim = arm()
    m, d = sim.model, sim.data
    arm_bodies = {
        m.body(n).id
        for n in ("waist_link", "upper_arm", "forearm", "forearm_link", "wrist", "hand")
    }
    touching = [
        (m.body(m.geom_bodyid[c.geom1]).name, m.body(m.geom_bodyid[c.geom2]).name)
        for c in d.contact[: d.ncon]
        if {m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]} <= arm_bodies
    ]
    assert touching == []
    run(sim, ee_velocity(0.15, 0, 0, 0, 0, 0), 18)
    released = sim.state(0).ee_pos
    still = ee_velocity(0, 0, 0, 0, 0, 0)
    run(sim, still, 30)
    settled = sim.state(0).ee_pos
    assert np.linalg.norm(settled - released) < 0.01
    for _ in range(60):
        run(sim, still, 1)
        state = sim.state(0)
        assert np.abs(state.joint_vel).max() < 0.01
        assert np.linalg.norm(state.ee_pos - settled) < 0.0005


def test_a_still_stick_leaves_the_joint_target_alone_even_at_a_joint_limit():
    """Random fast moves and turns, each let go: with no motion commanded, the target must
    not change. Re-solving the IK every tick made the arm hunt at a joint limit (seed 2)."""
    for seed in range(4):
        sim = arm()
        sim.reset(seed)
        rng = np.random.default_rng(seed)
        still = ee_velocity(0, 0, 0, 0, 0, 0)
        for _ in range(6):
            speed = np.r_[rng.uniform(-0.6, 0.6, 3), rng.uniform(-3.0, 3.0, 3)]
            run(sim, ee_velocity(*speed), int(rng.integers(3, 25)))
            run(sim, still, 1)  # the release: hold() puts the target where the arm is
            held = sim.q_target.copy()
            run(sim, still, 15)
            assert np.array_equal(sim.q_target, held), f"seed {seed}"


def test_grasp_and_lift_the_cube():
    sim = arm()
    cube = sim.model.body("cube").id
    cube_pos = sim.data.xpos[cube].copy()

    def goto(target, grip, ticks):
        for _ in range(ticks):
            ee = sim.state(0).ee_pos
            speed = np.clip((target - ee) * 30, -0.24, 0.24)
            sim.apply(
                RobotCommand(mode="ee_velocity", ee_velocity=np.r_[speed, 0, 0, 0], gripper=grip)
            )
            sim.step()

    goto(cube_pos + [0, 0, 0.1], 0.0, 40)
    goto(cube_pos, 0.0, 40)
    goto(cube_pos, 1.0, 20)
    goto(cube_pos + [0, 0, 0.15], 1.0, 40)
    assert sim.data.xpos[cube][2] > cube_pos[2] + 0.1
    assert 0.2 < sim.state(0).gripper < 0.9


def test_bad_commands_are_rejected_with_a_reason():
    sim = arm()
    nan = ee_velocity(np.nan, 0, 0, 0, 0, 0)
    assert not robot_driver.finite(nan)  # the loop rejects these for every driver
    assert not robot_driver.finite(RobotCommand(mode="ee_velocity", gripper=float("inf")))
    assert not robot_driver.finite(RobotCommand(mode="ee_velocity", valid_for_s=float("nan")))
    assert robot_driver.finite(RobotCommand(mode="ee_velocity"))
    assert "shape" in sim.validate(ee_velocity(0, 0, 0))
    assert "not supported" in sim.validate(RobotCommand(mode="base_velocity"))


def test_a_joint_command_for_other_joints_is_rejected():
    sim = arm()
    names = sim.state(0).joint_names
    assert sim.state(0).joint_units == ["rad"] * len(names)
    target = sim.q_target.copy()
    assert sim.validate(RobotCommand(mode="joint_target", joint_target=target)) is None
    named = RobotCommand(mode="joint_target", joint_target=target, joint_names=names)
    assert sim.validate(named) is None
    swapped = [names[1], names[0], *names[2:]]
    for mode in ("joint_target", "joint_velocity"):
        cmd = RobotCommand(mode=mode, joint_names=swapped, **{mode: target})
        assert f"this robot's are {names}" in sim.validate(cmd)


def test_workspace_and_joint_limits_hold_and_are_counted():
    sim = arm(SimRobotConfig(workspace_max=[0.7, 0.45, 0.3]))
    run(sim, ee_velocity(0, 0, 0.6, 0, 0, 0), 60)
    assert sim.target_pos[2] <= 0.3 + 1e-9
    assert sim.state(0).ee_pos[2] < 0.31
    assert sim.hits["workspace"] > 0
    sim = arm()
    target = sim.q_target.copy()
    target[5] = 10.0  # the wrist roll (it keeps the tool in its box), far past its limit
    run(sim, RobotCommand(mode="joint_target", joint_target=target), 60)
    assert sim.q_target[5] == pytest.approx(sim.limits[5, 1])  # clamped, not followed
    assert sim.hits["joint_limit"] > 0 and sim.hits["velocity"] > 0  # and rate-limited
    before = sim.hits["velocity"], sim.target_pos.copy()
    run(sim, ee_velocity(-15.0, 0, 0, 0, 0, 0), 1)
    assert sim.hits["velocity"] > before[0]  # 15 m/s is clamped to max_ee_speed_m_s
    assert 0 < before[1][0] - sim.target_pos[0] <= 0.6 / 30 + 1e-9  # at most 0.6 m/s


def test_ik_follows_deltas_in_several_directions():
    for direction in ([1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, -1], [-1, 0, 0]):
        sim = arm()
        start = sim.state(0).ee_pos
        speed = np.array(direction, dtype=float) * 0.12
        run(sim, ee_velocity(*speed, 0, 0, 0), 20)
        for _ in range(15):  # let the servos settle on the last target
            sim.apply(RobotCommand(mode="ee_velocity"))
            sim.step()
        moved = sim.state(0).ee_pos - start
        wanted = speed * 20 / 30
        # The servos lag a moving target, and letting go holds the arm where it is, so
        # it covers most of the way, in the commanded direction, and stops at its target.
        assert moved @ wanted / (np.linalg.norm(moved) * np.linalg.norm(wanted)) > 0.97
        assert 0.6 < np.linalg.norm(moved) / np.linalg.norm(wanted) < 1.1, (direction, moved)
        assert np.linalg.norm(sim.state(0).ee_pos - sim.target_pos) < 0.005


def test_reset_randomizes_the_cube_from_its_seed_and_success_is_detected():
    sim = arm()
    sim.reset(123)
    first = sim.scene()[1]["cube"]
    sim.reset(124)
    assert sim.scene()[1]["cube"] != first
    sim.reset(123)
    assert sim.scene()[1]["cube"] == first  # the same seed, the same scene
    assert sim.scene()[0] is False
    bin_pos = sim.data.xpos[sim.goal]
    adr = sim.object_qadr
    sim.data.qpos[adr : adr + 3] = bin_pos + [0, 0, 0.03]  # drop it into the bin
    for _ in range(20):
        sim.step()
    assert sim.scene()[0] is True


def test_an_external_mjcf_loads_from_a_path_with_names_from_config(tmp_path):
    from teledemo.processes.drivers.sim_model import model_path

    xml = model_path("arm_table").read_text()
    renames = {
        "waist": "j1",
        "shoulder": "j2",
        "elbow": "j3",
        "forearm_roll": "j4",
        "wrist_pitch": "j5",
        "wrist_roll": "j6",
        '"ee"': '"tool0"',
        '"cube"': '"box"',
    }
    for old, new in renames.items():
        xml = xml.replace(
            f'"{old}"' if not old.startswith('"') else old,
            f'"{new}"' if not new.startswith('"') else new,
        )
    path = tmp_path / "my_robot.xml"
    path.write_text(xml)
    joints = ["j1", "j2", "j3", "j4", "j5", "j6"]
    sim = arm(
        SimRobotConfig(
            model=str(path),
            arm_joints=joints,
            arm_actuators=joints,
            ee_site="tool0",
            object_body="box",
        )
    )
    assert sim.state(0).joint_names == joints
    start = sim.state(0).ee_pos
    run(sim, ee_velocity(0, 0, 0.12, 0, 0, 0), 20)
    assert sim.state(0).ee_pos[2] - start[2] > 0.04
    assert "box" in sim.scene()[1]


def test_joint_moves_that_leave_the_workspace_are_refused():
    sim = arm()
    target = sim.q_target.copy()
    target[0] = 2.5  # swing the waist round: the tool would leave its box
    run(sim, RobotCommand(mode="joint_target", joint_target=target), 60)
    assert np.all(sim.target_pos >= sim.ws_min - 1e-9) and np.all(
        sim.target_pos <= sim.ws_max + 1e-9
    )
    assert sim.hits["workspace"] > 0


@pytest.mark.parametrize(
    "key",
    [
        "command_timeout_s",
        "max_ee_speed_m_s",
        "max_ee_rot_speed_rad_s",
        "max_joint_speed_rad_s",
        "ik_tolerance_m",
        "ik_tolerance_rad",
    ],
)
@pytest.mark.parametrize("value", [-0.6, 0.0, float("nan"), float("inf")])
def test_limits_must_be_finite_and_positive(key, value):
    """A negative speed limit drove the target where nobody asked (np.clip with lo > hi);
    a NaN one let NaN targets through."""
    with pytest.raises(ConfigError, match=f"sim_robot: {key} must be a finite number > 0"):
        build(SimRobotConfig, {key: value}, "launch.yaml: sim_robot")


def test_a_speed_limit_keeps_the_direction_of_motion():
    """Too fast a command is scaled down as a whole, to the limit: the hand keeps the
    direction asked for and goes no faster than the limit in any direction."""
    sim = arm(SimRobotConfig(max_ee_speed_m_s=0.3))
    start = sim.target_pos.copy()
    run(sim, ee_velocity(1.0, 1.0, 0.5, 0, 0, 0), 1)
    moved = sim.target_pos - start
    assert np.linalg.norm(moved) == pytest.approx(0.3 / 30)
    assert moved / np.linalg.norm(moved) == pytest.approx(np.array([2, 2, 1]) / 3)
    assert sim.hits["velocity"] == 1


def test_a_joint_speed_limit_keeps_the_joint_space_direction():
    sim = arm(SimRobotConfig(max_joint_speed_rad_s=1.0))
    start = sim.q_target.copy()
    speed = np.array([2.0, 0, 0, 0, 0, -1.0])
    run(sim, RobotCommand(mode="joint_velocity", joint_velocity=speed), 1)
    assert sim.q_target - start == pytest.approx(speed / 2 / 30, abs=1e-12)
    assert sim.hits["velocity"] == 1


def test_a_move_too_fast_for_the_joints_is_a_velocity_hit_not_a_workspace_hit():
    """Well inside the box and the arm's reach, a hand move the joints cannot make within
    their speed limit is held back by that limit, and counted as such."""
    sim = arm(SimRobotConfig(max_joint_speed_rad_s=0.01))
    run(sim, ee_velocity(0, 0.1, 0, 0, 0, 0), 10)
    assert sim.hits["workspace"] == 0
    assert sim.hits["velocity"] >= 10


def test_the_robot_type_is_the_one_given():
    assert arm().state(0).robot_type == "test_arm"


def hold_key(sim: ArmSim, mapper: Mapper, axes: dict[str, float], seconds: float, t: list[float]):
    """Hold keyboard keys for `seconds`, the mapper's command applied at each 30 Hz tick as
    in the rig (the mapper smooths, so a released key tails off over a few ticks). Returns
    the hand target's x after each tick."""
    xs = []
    limit = sim.cfg.max_joint_speed_rad_s / sim.rate_hz
    for _ in range(round(seconds * sim.rate_hz)):
        t[0] += 1 / sim.rate_hz
        cmd = mapper.command(InputState(device="keyboard", axes=axes), now=t[0])
        assert sim.validate(cmd) is None
        before = sim.q_target.copy()
        sim.apply(cmd)
        sim.step()
        turned = np.abs(sim.q_target - before).max()
        assert turned <= limit * (1 + 1e-6), f"a joint turned {turned:.4f} rad in a tick"
        xs.append(sim.target_pos[0])
    return np.array(xs)


def test_the_arm_comes_back_from_the_edge_of_its_reach_at_the_commanded_speed():
    """Held forward to the edge of its reach and let go, the arm stayed there for good:
    every step back needed the elbow to turn faster than its speed limit, so each was
    refused whole, and 0.52 s of S moved it 0.002 m, against 0.133 m from home. A move
    back inside is taken as far as the joints allow: the elbow turns at its limit for the
    first ticks, then the hand comes back at the commanded speed."""
    speed = 0.25  # launch.yaml's mapper.pos_scale: m/s with a key held
    home = arm()
    t = [0.0]
    mapper = Mapper(MapperConfig(mode="cartesian-delta", pos_scale=speed))
    start = home.state(0).ee_pos.copy()
    hold_key(home, mapper, {"x": -1.0}, 0.52, t)
    hold_key(home, mapper, {}, 0.5, t)
    from_home = start[0] - home.state(0).ee_pos[0]
    assert from_home == pytest.approx(0.133, abs=0.005)  # 0.52 s of S, smoothed start

    sim = arm()
    t = [0.0]
    mapper = Mapper(MapperConfig(mode="cartesian-delta", pos_scale=speed))
    hold_key(sim, mapper, {"x": 1.0}, 1.2, t)  # W: to the edge of reach, and stop there
    hold_key(sim, mapper, {}, 0.5, t)
    edge = sim.state(0).ee_pos.copy()
    assert edge[0] - start[0] > 0.12 and sim.hits["workspace"] > 0  # it did reach the edge
    velocity_hits = sim.hits["velocity"]
    xs = hold_key(sim, mapper, {"x": -1.0}, 0.52, t)  # S: back inside
    hold_key(sim, mapper, {}, 0.5, t)
    back = sim.state(0).ee_pos
    assert edge[0] - back[0] > 0.6 * from_home  # 0.093 m: the elbow's limit costs the rest
    assert -np.diff(xs[-6:]) == pytest.approx(speed / sim.rate_hz, rel=0.02)  # full speed
    assert sim.hits["velocity"] > velocity_hits  # the slow start is the joints' limit, counted
    assert np.abs(back[1:] - edge[1:]).max() < 0.005  # straight back, no sag or drift


def test_at_the_edge_of_reach_no_joint_turns_past_its_speed_limit():
    """At the edge, a move the box or the reach forbids as a whole is taken part by part
    (x, y, z, the turn), each as fast as the joints go: together, in one tick, they must
    still turn no joint past its limit (hold_key checks every tick)."""
    sim = arm()
    t = [0.0]
    mapper = Mapper(MapperConfig(mode="cartesian-delta", pos_scale=0.25))
    hold_key(sim, mapper, {"x": 1.0}, 1.2, t)  # to the edge of reach
    hold_key(sim, mapper, {"x": 1.0, "y": 1.0, "z": 1.0, "yaw": 1.0}, 1.0, t)
    assert sim.hits["workspace"] > 0 and sim.hits["velocity"] > 0
