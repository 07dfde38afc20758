"""sim_robot: a MuJoCo arm that takes robot commands and publishes robot and sim state.

Each control tick (default 30 Hz) it reads the latest command, moves the end-effector
target by the commanded delta, solves damped-least-squares IK for joint targets, steps
physics (default 480 Hz, 16 substeps) and publishes RobotState and SimState with one
stamp: the time the state was read. Cameras render that SimState, so images and state
carry the same stamp.
"""

from __future__ import annotations

import dataclasses
import time

import mujoco
import numpy as np

from teledemo.common import node as node_lib
from teledemo.common.bus import SubMaster
from teledemo.common.rate import Ratekeeper
from teledemo.processes.sim_model import load_model
from teledemo.schemas import EpisodeControl, RobotCommand, RobotState, SimState, topics

ARM_JOINTS = ["waist", "shoulder", "elbow", "forearm_roll", "wrist_pitch", "wrist_roll"]


@dataclasses.dataclass
class SimRobotConfig:
    """Simulated arm: model, rates, IK limits and the command watchdog."""

    model: str = "arm_table"
    robot_type: str = "teledemo_sim_arm"
    rate_hz: float = 30.0
    physics_hz: float = 480.0
    arm_joints: list[str] = dataclasses.field(default_factory=lambda: list(ARM_JOINTS))
    arm_actuators: list[str] = dataclasses.field(default_factory=lambda: list(ARM_JOINTS))
    gripper_actuators: list[str] = dataclasses.field(
        default_factory=lambda: ["left_finger", "right_finger"]
    )
    gripper_open: float = 0.04
    ee_site: str = "ee"
    home_keyframe: str = "home"
    command_timeout_s: float = 0.2
    max_ee_step_m: float = 0.02
    max_ee_rot_step_rad: float = 0.1
    max_joint_step_rad: float = 0.1
    workspace_min: list[float] = dataclasses.field(default_factory=lambda: [0.1, -0.45, 0.0])
    workspace_max: list[float] = dataclasses.field(default_factory=lambda: [0.7, 0.45, 0.5])
    ik_damping: float = 0.01
    ik_iterations: int = 5

    def __post_init__(self) -> None:
        if self.rate_hz <= 0 or self.physics_hz < self.rate_hz:
            raise ValueError("need 0 < rate_hz <= physics_hz")


CONFIG_CLASS = SimRobotConfig


class ArmSim:
    """The MuJoCo model plus a differential-IK end-effector target."""

    def __init__(self, cfg: SimRobotConfig):
        self.cfg = cfg
        self.model = load_model(cfg.model)
        self.substeps = max(1, round(cfg.physics_hz / cfg.rate_hz))
        self.model.opt.timestep = 1.0 / (cfg.rate_hz * self.substeps)
        self.data = mujoco.MjData(self.model)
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
        self.reset()

    def reset(self) -> None:
        if self.home_key >= 0:
            mujoco.mj_resetDataKeyframe(self.model, self.data, self.home_key)
        else:
            mujoco.mj_resetData(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)
        self.q_target = self.data.qpos[self.qadr].copy()
        self.target_pos = self.data.site_xpos[self.site].copy()
        self.target_mat = self.data.site_xmat[self.site].reshape(3, 3).copy()
        self.gripper_cmd = 0.0
        self._moving = False
        self._apply_ctrl()

    def hold_here(self) -> None:
        """Hold the arm where it is now, not where the servos were still heading: motion
        stops at once when the operator lets go (or the commands stop)."""
        self.q_target = self.data.qpos[self.qadr].copy()
        self._sync_target_to_joints()
        self._apply_ctrl()

    def apply(self, cmd: RobotCommand) -> None:
        moving = bool(np.any(getattr(cmd, cmd.mode, np.zeros(0))))
        if self._moving and not moving and cmd.mode in ("ee_delta", "joint_delta"):
            self.hold_here()
        self._moving = moving
        if cmd.mode == "ee_delta":
            step = np.clip(cmd.ee_delta[:3], -self.cfg.max_ee_step_m, self.cfg.max_ee_step_m)
            self.target_pos = np.clip(self.target_pos + step, self.ws_min, self.ws_max)
            rot = np.clip(
                cmd.ee_delta[3:], -self.cfg.max_ee_rot_step_rad, self.cfg.max_ee_rot_step_rad
            )
            if np.any(rot):
                quat = np.zeros(4)
                mujoco.mju_axisAngle2Quat(quat, rot / np.linalg.norm(rot), np.linalg.norm(rot))
                dmat = np.zeros(9)
                mujoco.mju_quat2Mat(dmat, quat)
                self.target_mat = dmat.reshape(3, 3) @ self.target_mat
            self._solve_ik()
        else:  # joint_target or joint_delta, checked by validate()
            target = (
                cmd.joint_target
                if cmd.mode == "joint_target"
                else self.q_target
                + np.clip(
                    cmd.joint_delta, -self.cfg.max_joint_step_rad, self.cfg.max_joint_step_rad
                )
            )
            self.q_target = np.clip(target, self.limits[:, 0], self.limits[:, 1])
            self._sync_target_to_joints()
        self.gripper_cmd = float(np.clip(cmd.gripper, 0.0, 1.0))
        self._apply_ctrl()

    def _solve_ik(self) -> None:
        m, d = self.model, self.ik_data
        d.qpos[:] = self.data.qpos
        d.qpos[self.qadr] = self.q_target
        jacp = np.zeros((3, m.nv))
        jacr = np.zeros((3, m.nv))
        quat = np.zeros(4)
        err_rot = np.zeros(3)
        lam = self.cfg.ik_damping**2 * np.eye(6)
        for _ in range(self.cfg.ik_iterations):
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            mujoco.mj_jacSite(m, d, jacp, jacr, self.site)
            jac = np.vstack([jacp[:, self.dofs], jacr[:, self.dofs]])
            err_pos = self.target_pos - d.site_xpos[self.site]
            rel = self.target_mat @ d.site_xmat[self.site].reshape(3, 3).T
            mujoco.mju_mat2Quat(quat, rel.flatten())
            mujoco.mju_quat2Vel(err_rot, quat, 1.0)
            err = np.concatenate([err_pos, err_rot])
            dq = jac.T @ np.linalg.solve(jac @ jac.T + lam, err)
            d.qpos[self.qadr] = np.clip(
                d.qpos[self.qadr] + dq, self.limits[:, 0], self.limits[:, 1]
            )
        self.q_target = d.qpos[self.qadr].copy()
        # Keep the target reachable: it never runs far ahead of what IK can reach.
        mujoco.mj_kinematics(m, d)
        reached = d.site_xpos[self.site]
        self.target_pos = reached + np.clip(self.target_pos - reached, -0.03, 0.03)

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
        for _ in range(self.substeps):
            mujoco.mj_step(self.model, self.data)

    def validate(self, cmd: RobotCommand) -> str | None:
        """Why the command cannot be applied, or None when it can."""
        if cmd.mode not in ("ee_delta", "joint_target", "joint_delta"):
            return f"mode {cmd.mode!r} is not supported by an arm"
        arr = getattr(cmd, cmd.mode)
        want = 6 if cmd.mode == "ee_delta" else len(self.qadr)
        if arr.shape != (want,):
            return f"{cmd.mode} has shape {arr.shape}, expected ({want},)"
        if not (np.all(np.isfinite(arr)) and np.isfinite(cmd.gripper)):
            return "command has NaN or Inf"
        return None

    def state(self, stamp_ns: int) -> tuple[RobotState, SimState]:
        d = self.data
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, d.site_xmat[self.site])
        opening = np.mean([d.qpos[a] for a in self.grip_qadr]) / self.cfg.gripper_open
        robot = RobotState(
            stamp_ns=stamp_ns,
            robot_type=self.cfg.robot_type,
            joint_names=list(self.cfg.arm_joints),
            joint_pos=d.qpos[self.qadr].copy(),
            joint_vel=d.qvel[self.dofs].copy(),
            ee_pos=d.site_xpos[self.site].copy(),
            ee_quat=quat,
            gripper=float(np.clip(1.0 - opening, 0.0, 1.0)),
        )
        sim = SimState(
            stamp_ns=stamp_ns,
            model=self.cfg.model,
            sim_time=float(d.time),
            qpos=d.qpos.copy(),
            mocap_pos=d.mocap_pos.copy().ravel(),
            mocap_quat=d.mocap_quat.copy().ravel(),
        )
        return robot, sim


def main(argv: list[str] | None = None) -> None:
    node, cfg = node_lib.start("sim_robot", SimRobotConfig, argv)
    with node:  # closes the bus on any exit, exceptions included
        try:
            sim = ArmSim(cfg)
        except (KeyError, ValueError, FileNotFoundError) as exc:
            node.log.error("%s: %s: %s", node.launch.path, node.name, exc)  # names a key
            raise SystemExit(2) from None
        sm = SubMaster(node.bus, [topics.ROBOT_COMMAND], queued=[topics.EPISODE_CONTROL])
        rk = Ratekeeper(cfg.rate_hz)
        rejected = 0
        last_cmd_seq = None
        watchdog_tripped = False
        applied: tuple[int, int] = (0, 0)  # (input stamp, receive time) of the last command
        node.log.info(
            "%s: %d joints, control %.0f Hz, physics %.0f Hz",
            cfg.model,
            len(sim.qadr),
            cfg.rate_hz,
            cfg.rate_hz * sim.substeps,
        )
        while node.running:
            sm.update()
            for _topic, _recv, msg in sm.drain():
                if isinstance(msg, EpisodeControl) and msg.action == "reset":
                    sim.reset()
                    node.log.info("scene reset")
            cmd = sm[topics.ROBOT_COMMAND]
            fresh = sm.fresh(topics.ROBOT_COMMAND, cfg.command_timeout_s)
            if cmd is not None and not fresh and not watchdog_tripped:
                sim.hold_here()  # commands stopped coming: hold position
                watchdog_tripped = True
                node.log.warning("no command for %.2f s: holding position", cfg.command_timeout_s)
            if isinstance(cmd, RobotCommand) and cmd.seq != last_cmd_seq and fresh:
                watchdog_tripped = False
                last_cmd_seq = cmd.seq
                problem = sim.validate(cmd)
                if problem:
                    rejected += 1
                    node.log.warning("rejected command %d: %s", cmd.seq, problem)
                else:
                    sim.apply(cmd)
                    applied = (cmd.input_stamp_ns, sm.recv_ns[topics.ROBOT_COMMAND])
            sim.step()
            robot, simstate = sim.state(time.time_ns())
            robot.rejected_commands = rejected
            robot.command_input_stamp_ns, robot.command_recv_ns = applied
            node.pm.send(topics.ROBOT_STATE, robot)
            node.pm.send(topics.SIM_STATE, simstate)
            node.heartbeat(rk, sm.invalid_total)
            rk.keep_time()


if __name__ == "__main__":
    main()
