"""sim_robot: a MuJoCo arm at a table, run by the common robot loop (drivers/robot_driver.py).

Each control tick (default 30 Hz; any rate, since commands are velocities) the loop hands
it the latest valid command; the arm moves its end-effector target at the commanded
velocity for one control period (within speed limits, a workspace box and what the IK can
reach: at the edge the hand stops there), solves damped-least-squares IK within the joint
limits, steps physics (default 480 Hz, 16 substeps) and publishes RobotState and SimState
with one stamp: the time the state was read. Cameras render that SimState, so images and
state carry the same stamp. Each reset puts the cube at a new random spot from a seed that
is published (robot/status) and recorded; the scene reports success when the cube is in
the bin. The robot's name (robot_type) is the rig's, rig.robot_type.
"""

from __future__ import annotations

import collections

import mujoco
import numpy as np

from teledemo.common import node as node_lib
from teledemo.processes.configs.sim_robot import SimRobotConfig
from teledemo.processes.drivers import robot_driver
from teledemo.processes.drivers.sim_model import load_model
from teledemo.schemas import RobotCommand, RobotState, SceneFrames, SimState, topics
from teledemo.schemas.codec import Message

STEP_FRACTIONS = (1.0, 0.5, 0.25)
"""The parts of an end-effector step tried in turn when the whole is too fast for the
joints (near the edge of reach)."""


CONFIG_CLASS = SimRobotConfig


class MujocoScene:
    """What every MuJoCo driver shares: the model, stepped at physics_hz in whole substeps
    of the control period, its limit counters, and the sim state the cameras render."""

    def __init__(self, cfg: SimRobotConfig, robot_type: str):
        self.cfg = cfg
        self.model = load_model(cfg.model)
        self.substeps = max(1, round(cfg.physics_hz / cfg.rate_hz))
        self.model.opt.timestep = 1.0 / (cfg.rate_hz * self.substeps)
        self.data = mujoco.MjData(self.model)
        self.robot_type = robot_type
        self.rate_hz = cfg.rate_hz
        self.hits: collections.Counter[str] = collections.Counter()
        self.body_names = [
            mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_BODY, i) or f"body{i}"
            for i in range(1, self.model.nbody)
        ]

    connected = True  # a sim is always there

    @property
    def sim_time(self) -> float:
        return float(self.data.time)

    def estop(self, engaged: bool) -> None:
        """Freeze at once on the e-stop; clearing it leaves the robot held until the
        next command."""
        if engaged:
            self.hold()

    def extra(self, stamp_ns: int) -> list[tuple[str, Message]]:
        """The sim state the cameras render, with the robot state's stamp."""
        d = self.data
        sim = SimState(
            stamp_ns=stamp_ns,
            model=self.cfg.model,
            sim_time=float(d.time),
            qpos=d.qpos.copy(),
            mocap_pos=d.mocap_pos.copy().ravel(),
            mocap_quat=d.mocap_quat.copy().ravel(),
        )
        frames = SceneFrames(
            stamp_ns=stamp_ns,
            names=self.body_names,
            poses=np.hstack([d.xpos[1:], d.xquat[1:]]),
        )
        return [(topics.SIM_STATE, sim), (topics.SCENE_FRAMES, frames)]


class ArmSim(MujocoScene):
    """The MuJoCo model plus a differential-IK end-effector target."""

    def __init__(self, cfg: SimRobotConfig, robot_type: str):
        super().__init__(cfg, robot_type)
        self.ik_data = mujoco.MjData(self.model)
        m = self.model
        self.joint_ids = [m.joint(n).id for n in cfg.arm_joints]
        self.qadr = np.array([m.jnt_qposadr[j] for j in self.joint_ids])
        self.dofs = np.array([m.jnt_dofadr[j] for j in self.joint_ids])
        self.limits = np.array([m.jnt_range[j] for j in self.joint_ids])
        self.arm_act = [m.actuator(n).id for n in cfg.arm_actuators]
        self.grip_act = [m.actuator(n).id for n in cfg.gripper_actuators]
        self.grip_qadr = [m.jnt_qposadr[m.actuator_trnid[a, 0]] for a in self.grip_act]
        self.site = m.site(cfg.ee_site).id
        self.home_key = m.key(cfg.home_keyframe).id if cfg.home_keyframe else -1
        self.ws_min = np.array(cfg.workspace_min)
        self.ws_max = np.array(cfg.workspace_max)
        self.object = m.body(cfg.object_body).id if cfg.object_body else -1
        self.goal = m.body(cfg.goal_body).id if cfg.goal_body else -1
        self.object_qadr = -1
        if self.object >= 0 and m.body_jntnum[self.object] == 1:
            joint = m.body_jntadr[self.object]
            if m.jnt_type[joint] == mujoco.mjtJoint.mjJNT_FREE:
                self.object_qadr = m.jnt_qposadr[joint]
        self._seeds = np.random.default_rng()
        self.reset(0)

    def reset(self, seed: int | None) -> int:
        """Arm home, object at a new random spot. Returns the seed, to be recorded."""
        if seed is None:
            seed = int(self._seeds.integers(0, 2**31 - 1))
        if self.home_key >= 0:
            mujoco.mj_resetDataKeyframe(self.model, self.data, self.home_key)
        else:
            mujoco.mj_resetData(self.model, self.data)
        if self.object_qadr >= 0:
            rng = np.random.default_rng(seed)
            offset = rng.uniform(-1.0, 1.0, 2) * np.array(self.cfg.object_xy_range)
            self.data.qpos[self.object_qadr : self.object_qadr + 2] += offset
        mujoco.mj_forward(self.model, self.data)
        self.q_target = self.data.qpos[self.qadr].copy()
        self.target_pos = self.data.site_xpos[self.site].copy()
        self.target_mat = self.data.site_xmat[self.site].reshape(3, 3).copy()
        self.gripper_cmd = 0.0
        self.command: RobotCommand | None = None
        self._moving = False
        self._apply_ctrl()
        return seed

    def scene(self) -> tuple[bool | None, dict[str, list[float]]]:
        objects = {}
        if self.object >= 0:
            objects[self.cfg.object_body] = self.data.xpos[self.object].round(4).tolist()
        if self.goal >= 0:
            objects[self.cfg.goal_body] = self.data.xpos[self.goal].round(4).tolist()
        if self.object < 0 or self.goal < 0:
            return None, objects
        offset = np.abs(self.data.xpos[self.object] - self.data.xpos[self.goal])
        return bool(np.all(offset <= np.array(self.cfg.goal_half_size))), objects

    def hold(self) -> None:
        """Hold the arm where it is now, not where its servos were still heading: motion
        stops at once when the operator lets go, the commands stop, or the e-stop is hit."""
        self.command = None
        self._moving = False
        self.q_target = self.data.qpos[self.qadr].copy()
        self._sync_target_to_joints()
        self._apply_ctrl()

    def apply(self, cmd: RobotCommand) -> None:
        """Make `cmd` the command in force; step() integrates it."""
        moving = cmd.mode == "joint_target" or bool(np.any(getattr(cmd, cmd.mode)))
        if self._moving and not moving:
            self.hold()  # the operator let go: stop here, not where the servos lag to
        self._moving = moving
        self.command = cmd if moving else None
        self.gripper_cmd = float(np.clip(cmd.gripper, 0.0, 1.0))
        self._apply_ctrl()

    def _integrate(self, dt: float) -> None:
        """Move the targets by the command in force over one control period of dt."""
        cmd = self.command
        if cmd is None:
            # No motion commanded leaves the target where it is: re-solving the IK each
            # tick for a pose at a joint limit would make the arm hunt back and forth.
            return
        if cmd.mode == "ee_velocity":
            self._step_ee_target(cmd.ee_velocity, dt)
            return
        wanted = cmd.joint_target - self.q_target if cmd.mode == "joint_target" else (
            cmd.joint_velocity * dt
        )  # fmt: skip
        step = self._within_speed(wanted, np.abs(wanted).max(), self.cfg.max_joint_speed_rad_s * dt)
        target = self.q_target + step
        clipped = np.clip(target, self.limits[:, 0], self.limits[:, 1])
        if np.any(clipped != target):
            self.hits["joint_limit"] += 1
        previous = self.q_target
        self.q_target = clipped
        self._sync_target_to_joints()
        if not self._in_workspace(self.target_pos):  # joint moves keep the tool in its box
            self.hits["workspace"] += 1
            self.q_target = previous
            self._sync_target_to_joints()

    def _in_workspace(self, pos: np.ndarray) -> bool:
        return bool(np.all(pos >= self.ws_min) and np.all(pos <= self.ws_max))

    def _step_ee_target(self, velocity: np.ndarray, dt: float) -> None:
        """Move the end-effector target at `velocity` (within the speed limits) for dt,
        to a pose the IK reaches within the joint speed limit. Near the edge of reach,
        where the joints must turn ever faster for the same hand speed, the step shrinks
        (a velocity hit), down to what the joints can turn in dt; a part of the move that
        the box or the arm's reach forbids is dropped (a workspace hit), so at the edge the
        hand stops and stays there, slides along the edge with what remains, and comes
        back inside as soon as it is asked to."""
        q_start = self.q_target.copy()
        step = velocity[:3] * dt
        step = self._within_speed(step, np.linalg.norm(step), self.cfg.max_ee_speed_m_s * dt)
        rot = velocity[3:] * dt
        rot = self._within_speed(rot, np.linalg.norm(rot), self.cfg.max_ee_rot_speed_rad_s * dt)
        wanted = self.target_pos + step
        move = np.clip(wanted, self.ws_min, self.ws_max) - self.target_pos
        blocked = bool(np.any(self.target_pos + move != wanted))
        failures = []
        for fraction in STEP_FRACTIONS:
            failure = self._try_target(self.target_pos + fraction * move, fraction * rot, dt)
            if failure is None:
                if fraction < 1.0:
                    self.hits["velocity"] += 1
                break
            failures.append(failure)
        else:  # not as a whole: keep each part that is reachable, as fast as the joints go
            if all(f == "velocity" for f in failures):
                self.hits["velocity"] += 1  # reachable, only too fast for the joints
                last = STEP_FRACTIONS[-1]
                self._try_target(self.target_pos + last * move, last * rot, dt, partial=True)
            else:
                blocked = True
                for k in np.flatnonzero(move):
                    part = self.target_pos + np.eye(3)[k] * move[k]
                    self._try_target(part, np.zeros(3), dt, partial=True)
                if np.any(rot):
                    self._try_target(self.target_pos, rot, dt, partial=True)
            self._within_joint_speed(q_start, dt)
        if blocked:
            self.hits["workspace"] += 1

    def _within_joint_speed(self, q_start: np.ndarray, dt: float) -> None:
        """The parts of a move taken one after the other in a tick (x, y, z, the turn) may
        each turn a joint at its limit: their sum is scaled back to the limit (joint-space
        direction kept), or dropped if the way there leaves the box."""
        turn = self.q_target - q_start
        limit = self.cfg.max_joint_speed_rad_s * dt
        if np.abs(turn).max() <= limit * (1 + 1e-9):
            return
        self.q_target = q_start + turn * (limit / np.abs(turn).max())
        self._sync_target_to_joints()
        if not self._in_workspace(self.target_pos):
            self.q_target = q_start
            self._sync_target_to_joints()

    def _within_speed(self, step: np.ndarray, size: float, limit: float) -> np.ndarray:
        """step scaled down as a whole until its size is within limit, so the direction
        of motion is kept; a scaled step is a velocity hit."""
        if size <= limit:
            return step
        self.hits["velocity"] += 1
        return step * (limit / size)

    def _try_target(
        self, pos: np.ndarray, rot: np.ndarray, dt: float, partial: bool = False
    ) -> str | None:
        """Solve the IK for the target moved to pos and turned by rot; take it if the IK
        reaches it with no joint faster than its speed limit. Returns why not: "reach"
        (the IK misses it) or "velocity" (reached, but too fast for a joint).

        With partial, a pose reached but too fast for a joint is still headed for: the
        joints turn towards it at their speed limit (joint-space direction kept). Near
        the edge of reach a move back inside needs the elbow to turn fast for the first
        millimetres; refusing it whole left the arm stuck at the edge for good."""
        mat = _rotated(self.target_mat, rot)
        q, err_pos, err_rot = self._solve_ik(pos, mat)
        if err_pos > self.cfg.ik_tolerance_m or err_rot > self.cfg.ik_tolerance_rad:
            return "reach"
        step = q - self.q_target
        limit = self.cfg.max_joint_speed_rad_s * dt
        if np.abs(step).max() > limit:
            if partial:
                previous = self.q_target
                self.q_target = previous + step * (limit / np.abs(step).max())
                self._sync_target_to_joints()
                if not self._in_workspace(self.target_pos):  # the way there left the box
                    self.q_target = previous
                    self._sync_target_to_joints()
            return "velocity"
        self.q_target, self.target_pos, self.target_mat = q, pos, mat
        return None

    def _solve_ik(self, pos: np.ndarray, mat: np.ndarray) -> tuple[np.ndarray, float, float]:
        """Damped least squares from the current joint target towards the pose, within
        the joint limits: the joint positions, and the position and rotation error left."""
        m, d = self.model, self.ik_data
        d.qpos[:] = self.data.qpos
        d.qpos[self.qadr] = self.q_target
        jacp = np.zeros((3, m.nv))
        jacr = np.zeros((3, m.nv))
        lam = self.cfg.ik_damping**2 * np.eye(6)
        for _ in range(self.cfg.ik_iterations):
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            mujoco.mj_jacSite(m, d, jacp, jacr, self.site)
            jac = np.vstack([jacp[:, self.dofs], jacr[:, self.dofs]])
            err = self._pose_error(pos, mat, d)
            dq = jac.T @ np.linalg.solve(jac @ jac.T + lam, err)
            d.qpos[self.qadr] = np.clip(
                d.qpos[self.qadr] + dq, self.limits[:, 0], self.limits[:, 1]
            )
        mujoco.mj_kinematics(m, d)
        err = self._pose_error(pos, mat, d)
        return (
            d.qpos[self.qadr].copy(),
            float(np.linalg.norm(err[:3])),
            float(np.linalg.norm(err[3:])),
        )

    def _pose_error(self, pos: np.ndarray, mat: np.ndarray, d: mujoco.MjData) -> np.ndarray:
        quat = np.zeros(4)
        err_rot = np.zeros(3)
        rel = mat @ d.site_xmat[self.site].reshape(3, 3).T
        mujoco.mju_mat2Quat(quat, rel.flatten())
        mujoco.mju_quat2Vel(err_rot, quat, 1.0)
        return np.concatenate([pos - d.site_xpos[self.site], err_rot])

    def _sync_target_to_joints(self) -> None:
        d = self.ik_data
        d.qpos[:] = self.data.qpos
        d.qpos[self.qadr] = self.q_target
        mujoco.mj_kinematics(self.model, d)
        self.target_pos = d.site_xpos[self.site].copy()
        self.target_mat = d.site_xmat[self.site].reshape(3, 3).copy()

    def _apply_ctrl(self) -> None:
        self.data.ctrl[self.arm_act] = self.q_target
        self.data.ctrl[self.grip_act] = self.cfg.gripper_open * (1.0 - self.gripper_cmd)

    def step(self) -> None:
        self._integrate(1.0 / self.rate_hz)
        self._apply_ctrl()
        for _ in range(self.substeps):
            mujoco.mj_step(self.model, self.data)

    def validate(self, cmd: RobotCommand) -> str | None:
        """Why the command cannot be applied, or None when it can."""
        if cmd.mode not in ("ee_velocity", "joint_velocity", "joint_target"):
            return f"mode {cmd.mode!r} is not supported by an arm"
        arr = getattr(cmd, cmd.mode)
        want = 6 if cmd.mode == "ee_velocity" else len(self.qadr)
        if arr.shape != (want,):
            return f"{cmd.mode} has shape {arr.shape}, expected ({want},)"
        if cmd.mode != "ee_velocity":
            return robot_driver.joint_names_problem(cmd, self.cfg.arm_joints)
        return None

    def state(self, stamp_ns: int) -> RobotState:
        d = self.data
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, d.site_xmat[self.site])
        opening = (
            np.mean([d.qpos[a] for a in self.grip_qadr]) / self.cfg.gripper_open
            if self.grip_qadr
            else 1.0  # no gripper: report it open
        )
        robot = RobotState(
            stamp_ns=stamp_ns,
            robot_type=self.robot_type,
            joint_names=list(self.cfg.arm_joints),
            joint_units=["rad"] * len(self.cfg.arm_joints),
            joint_pos=d.qpos[self.qadr].copy(),
            joint_vel=d.qvel[self.dofs].copy(),
            joint_effort=d.actuator_force[self.arm_act].copy(),
            ee_pos=d.site_xpos[self.site].copy(),
            ee_quat=quat,
            gripper=float(np.clip(1.0 - opening, 0.0, 1.0)),
            joint_target=self.q_target.copy(),
        )
        return robot


class BaseSim(MujocoScene):
    """A differential-drive base: (v, w) commands, unicycle kinematics, real collisions."""

    def __init__(self, cfg: SimRobotConfig, robot_type: str):
        super().__init__(cfg, robot_type)
        m = self.model
        self.qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in cfg.base_joints])
        self.dofs = np.array([m.jnt_dofadr[m.joint(n).id] for n in cfg.base_joints])
        self.act = [m.actuator(n).id for n in cfg.base_actuators]
        self.velocity = np.zeros(2)
        self.reset(0)

    def reset(self, seed: int | None) -> int:
        mujoco.mj_resetData(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)
        self.velocity = np.zeros(2)
        return 0 if seed is None else seed

    def validate(self, cmd: RobotCommand) -> str | None:
        if cmd.mode != "base_velocity":
            return f"mode {cmd.mode!r} is not supported by a mobile base"
        if cmd.base_velocity.shape != (2,):
            return f"base_velocity has shape {cmd.base_velocity.shape}, expected (2,)"
        return None

    def apply(self, cmd: RobotCommand) -> None:
        limits = np.array([self.cfg.max_linear, self.cfg.max_angular])
        self.velocity = np.clip(cmd.base_velocity, -limits, limits)
        if np.any(self.velocity != cmd.base_velocity):
            self.hits["velocity"] += 1

    def hold(self) -> None:
        self.velocity = np.zeros(2)

    def step(self) -> None:
        v, w = self.velocity
        for _ in range(self.substeps):
            yaw = self.data.qpos[self.qadr[2]]
            self.data.ctrl[self.act] = [v * np.cos(yaw), v * np.sin(yaw), w]
            mujoco.mj_step(self.model, self.data)

    def state(self, stamp_ns: int) -> RobotState:
        x, y, yaw = (float(self.data.qpos[a]) for a in self.qadr)
        vx, vy, wz = (float(self.data.qvel[d]) for d in self.dofs)
        quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
        return RobotState(
            stamp_ns=stamp_ns,
            robot_type=self.robot_type,
            joint_names=[],
            joint_pos=np.zeros(0),
            joint_vel=np.zeros(0),
            ee_pos=np.array([x, y, 0.0]),
            ee_quat=quat,
            gripper=0.0,
            base_pose=np.array([x, y, yaw]),
            base_velocity=np.array([vx * np.cos(yaw) + vy * np.sin(yaw), wz]),
        )

    def scene(self) -> tuple[bool | None, dict[str, list[float]]]:
        return None, {}


def _rotated(mat: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """mat turned by the rotation vector rot (base frame)."""
    angle = float(np.linalg.norm(rot))
    if angle == 0.0:
        return mat
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, rot / angle, angle)
    dmat = np.zeros(9)
    mujoco.mju_quat2Mat(dmat, quat)
    return dmat.reshape(3, 3) @ mat


def main(argv: list[str] | None = None) -> None:
    node, cfg = node_lib.start("sim_robot", SimRobotConfig, argv)
    with node:  # closes the bus on any exit, exceptions included
        try:
            robot = ArmSim if cfg.robot == "arm" else BaseSim
            sim = robot(cfg, node.launch.rig.robot_type)
        except (KeyError, ValueError, FileNotFoundError) as exc:
            node.log.error("%s: %s: %s", node.launch.path, node.name, exc)  # names a key
            raise SystemExit(2) from None
        node.log.info(
            "%s %s: %d joints, control %.0f Hz, physics %.0f Hz",
            cfg.robot,
            cfg.model,
            len(sim.qadr),
            cfg.rate_hz,
            cfg.rate_hz * sim.substeps,
        )
        robot_driver.run(node, sim, robot_driver.LoopSafety(cfg.command_timeout_s))


if __name__ == "__main__":
    main()
