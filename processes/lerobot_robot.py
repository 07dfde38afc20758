"""lerobot_robot: any LeRobot robot arm as a teledemo robot driver, in the common safety loop.

The robot is LeRobot's own (its registry type: `so101_follower`, `so100_follower`,
`koch_follower`, `omx_follower`, ...), with its own bus, calibration and units; the keys of
this section that teledemo does not know are that type's config keys (port, id,
calibration_dir, max_relative_target, use_degrees, ...). Its `cameras` stay empty: cameras
are teledemo camera processes.

Each control tick (default 100 Hz) the goal of the command in force is written if it
changed, then the joints are read; a command that arrives between ticks has its goal
written at once (`act_now`), so a leader's reading reaches the follower without waiting for
the tick. RobotState carries LeRobot's names (`shoulder_pan.pos`, ...), its units
(`joint_units`: deg, -100..100 or 0..100) and, as joint_target, the goal last written.
Commands are joint targets or joint velocities in those units; every goal is kept within
the calibrated range (converted to the robot's units) and moves at most max_joint_speed per
second; each clamp is counted on robot/status. The e-stop holds, and with
estop_disables_torque also frees the motors (they hold where they are when it clears).

Calibration is LeRobot's file (`teledemo calibrate` makes it): a missing one is an error
naming the file; motors whose calibration differs from it get the file's written to them,
as LeRobot's own "press ENTER to use the file" does, never with a prompt. When the port goes
mid-run (a cable pulled), the driver says so, publishes no robot/state until it is back
(the gap shows in the episode's sync report), retries every reconnect_interval_s and then
holds where the arm is.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import termios
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from teledemo.common import node as node_lib
from teledemo.common.config import ConfigError
from teledemo.processes.configs.lerobot_robot import LeRobotRobotConfig
from teledemo.processes.drivers import lerobot_devices, robot_driver
from teledemo.processes.drivers.lerobot_devices import lerobot_joint_names
from teledemo.schemas import RobotCommand, RobotState
from teledemo.schemas.codec import Message

__all__ = ["CONFIG_CLASS", "LeRobotArm", "LeRobotRobotConfig", "lerobot_joint_names", "main"]

JOINT_MODES = ("joint_target", "joint_velocity")
BUS_ERRORS = (OSError, RuntimeError, termios.error)
"""What LeRobot's buses raise when a read or write fails: ConnectionError (an OSError) when
a servo is silent, pyserial's SerialException (an OSError) or termios.error (0.4.4's
scservo_sdk flushes the port with tcdrain) when the port is gone, RuntimeError when a servo
answers with an error status."""


CONFIG_CLASS = LeRobotRobotConfig


def calibrated_limits(robot: Any, names: list[str]) -> np.ndarray:
    """Each joint's [low, high] in the robot's units: its calibrated range (range_min ..
    range_max) converted as LeRobot converts positions, narrowed by the type's own
    joint_limits where it has them (omx_follower)."""
    bus = robot.bus
    limits = []
    for name in names:
        motor = name.removesuffix(".pos")
        calibration = robot.calibration[motor]
        motor_id = bus.motors[motor].id
        ends = [
            bus._normalize({motor_id: raw})[motor_id]  # LeRobot's own conversion, both versions
            for raw in (calibration.range_min, calibration.range_max)
        ]
        limits.append(sorted(ends))
    limits = np.array(limits, dtype=float)
    extra = getattr(robot.config, "joint_limits", None) or {}
    for i, name in enumerate(names):
        low, high = extra.get(name.removesuffix(".pos"), (-math.inf, math.inf))
        limits[i] = [max(limits[i, 0], low), min(limits[i, 1], high)]
    return limits


class LeRobotArm:
    """The robot_driver.RobotDriver of a LeRobot robot whose actions are joint positions on
    one motor bus: the safety limits and the command in force, around LeRobot's robot."""

    sim_time = None

    def __init__(
        self,
        cfg: LeRobotRobotConfig,
        make_robot: Callable[[], Any],
        where: str,
        log: logging.Logger | None = None,
    ):
        """`make_robot` builds LeRobot's robot object (opening no port): once now, and
        again for each reconnect, so nothing of a lost port's state is carried over."""
        self.cfg = cfg
        self.log = log or logging.getLogger("lerobot_robot")
        self.make_robot = make_robot
        robot = self.robot = make_robot()
        self.robot_type = cfg.type
        self.rate_hz = cfg.rate_hz
        self.hits: collections.Counter[str] = collections.Counter()
        self.port = str(getattr(robot.config, "port", ""))
        self.names, self.units = lerobot_devices.joint_names_and_units(robot)
        if getattr(robot, "bus", None) is None or not all(self.units):
            raise ConfigError(
                f"{where}.type: {cfg.type}'s actions {self.names} are not all joint positions "
                "of motors on one bus: teledemo drives LeRobot arms of that kind"
            )
        unknown = set(cfg.max_joint_speeds) - set(self.names)
        if unknown:
            raise ConfigError(
                f"{where}.max_joint_speeds: no joint {sorted(unknown)} (joints: {self.names})"
            )
        self.limits = calibrated_limits(robot, self.names)
        self.max_speed = np.array(
            [cfg.max_joint_speeds.get(n, cfg.max_joint_speed) for n in self.names]
        )
        self.connected = False
        self.position: np.ndarray | None = None  # the last joint reading, None: none this tick
        self.velocity = np.zeros(len(self.names))
        self.goal = np.zeros(len(self.names))
        self.written: np.ndarray | None = None  # the goal on the motors, None: not known
        # How far each joint's goal may still move now: a speed-limit bucket that fills at
        # max_joint_speed up to one period's worth and empties by each step taken.
        self.allowance = self.max_speed / cfg.rate_hz
        self._allowance_at = time.monotonic()
        self.command: RobotCommand | None = None
        self.estopped = False
        self.torque_off = False
        self._read_at = 0.0
        self._failures = 0
        self._next_attempt = 0.0

    # -- the connection ---------------------------------------------------------------

    def connect(self) -> None:
        """Open the bus, make the motors' calibration the file's, hold where the arm is and
        configure the motors as LeRobot does (with their goal already at their position,
        so enabling the torque moves nothing). Raises what LeRobot raises."""
        bus = self.robot.bus
        try:
            bus.connect()
            differs = not self.robot.is_calibrated
            if differs:
                self.log.warning(
                    "%s: the motors' calibration differs from %s: writing the file's to them",
                    self.port, self.robot.calibration_fpath,
                )  # fmt: skip
                bus.disable_torque()
                bus.write_calibration(self.robot.calibration)
            present = bus.sync_read("Present_Position", normalize=False)
            bus.sync_write("Goal_Position", present, normalize=False)
            self.robot.configure()
            if self.estopped and self.cfg.estop_disables_torque:
                bus.disable_torque()
        except BaseException:
            self._close()
            raise
        self.torque_off = self.estopped and self.cfg.estop_disables_torque
        self.connected = True
        self._failures = 0
        self.command = None
        self.written = None
        self._read()
        if self.position is not None:
            self.goal = self.position.copy()

    def disconnect(self) -> None:
        """Close the bus as LeRobot's disconnect does (torque off if the robot's config says
        disable_torque_on_disconnect)."""
        if self.connected:
            self.connected = False
            try:
                self.robot.disconnect()
            except BUS_ERRORS as exc:
                self.log.warning("%s: disconnecting: %s", self.port, exc)
                self._close()

    def _close(self) -> None:
        """Let go of the port without talking to the motors (they may be gone)."""
        bus = self.robot.bus
        try:
            if bus.is_connected:
                bus.disconnect(disable_torque=False)
        except BUS_ERRORS:
            pass  # the port is already gone: nothing is left to close

    def _lost(self, reason: str) -> None:
        self.connected = False
        self.command = None
        self.position = None
        self.hits["port_lost"] += 1
        self._close()
        self._next_attempt = time.monotonic() + self.cfg.reconnect_interval_s
        self.log.error(
            "%s lost (%s): holding, no robot/state until it is back; retrying every %.1f s",
            self.port, reason, self.cfg.reconnect_interval_s,
        )  # fmt: skip

    def _reconnect(self) -> None:
        now = time.monotonic()
        if now < self._next_attempt:
            return
        self._next_attempt = now + self.cfg.reconnect_interval_s
        if self.port and not os.path.exists(self.port):
            return
        try:
            self.robot = self.make_robot()
            self.connect()
        except (*BUS_ERRORS, ConfigError) as exc:
            self.log.warning("%s: reconnecting failed: %s", self.port, " ".join(str(exc).split()))
            return
        self.log.info("%s is back: holding where the arm is", self.port)

    def _bus_failed(self, exc: Exception) -> None:
        self.hits["bus_error"] += 1
        self._failures += 1
        if self.port and not os.path.exists(self.port):
            self._lost(f"{self.port} is gone")
        elif self._failures >= self.cfg.bus_errors_until_lost:
            self._lost(f"{self._failures} failed ticks in a row: {' '.join(str(exc).split())}")

    # -- the driver interface -----------------------------------------------------------

    def validate(self, cmd: RobotCommand) -> str | None:
        """Why the command cannot be applied, or None when it can."""
        if cmd.mode == "ee_velocity":
            return (
                f"{self.robot_type} has no kinematics in teledemo: use mapper.mode "
                "joint-delta or joint-target"
            )
        if cmd.mode not in JOINT_MODES:
            return f"mode {cmd.mode!r} is not supported by an arm"
        values = getattr(cmd, cmd.mode)
        if values.shape != (len(self.names),):
            return f"{cmd.mode} has shape {values.shape}, expected ({len(self.names)},)"
        return robot_driver.joint_names_problem(cmd, self.names)

    def apply(self, cmd: RobotCommand) -> None:
        self.command = cmd

    def act_now(self) -> None:
        """Write the goal of the command just applied, between ticks (no reading: that
        stays at the tick)."""
        if self.connected and not self.torque_off:
            self.goal = self._next_goal()
            self._write_goal()

    def hold(self) -> None:
        """Hold where the arm is now (its last reading), not where it was heading; even
        outside its limits (moved there by hand), so holding never jumps: the next command
        brings it back at the speed limit."""
        self.command = None
        if self.position is not None:
            self.goal = self.position.copy()

    def estop(self, engaged: bool) -> None:
        self.estopped = engaged
        self.hold()
        if not self.connected or not self.cfg.estop_disables_torque:
            return
        try:
            if engaged:
                self.robot.bus.disable_torque()
                self.torque_off = True
                self.log.warning("%s: e-stop: torque off", self.port)
            elif self.torque_off:
                # The arm may have been moved by hand: hold there, then take the torque.
                self._read()
                self.hold()
                self.written = None  # the motors' goal is stale: write it before the torque
                self._write_goal()
                self.robot.bus.enable_torque()
                self.torque_off = False
                self.log.info("%s: e-stop cleared: torque on, holding", self.port)
        except BUS_ERRORS as exc:
            self._bus_failed(exc)

    def step(self) -> None:
        """One tick: the new goal written (the command's, within limits), then a reading."""
        if not self.connected:
            self._reconnect()
            return
        if self.torque_off:
            self._read()
            self.hold()  # free: the goal follows the arm, so the torque can return there
            return
        self.goal = self._next_goal()
        if self._write_goal():
            self._read()

    def _next_goal(self) -> np.ndarray:
        """The command's goal within the limits, moved from the last goal by no more than
        the speed limit allows: over any time T a joint's goal moves at most
        max_joint_speed * T plus one period's worth, whether it is written at the tick or
        at once."""
        now = time.monotonic()
        dt = min(now - self._allowance_at, 1.0 / self.rate_hz)
        self._allowance_at = now
        period_worth = self.max_speed / self.rate_hz
        self.allowance = np.minimum(self.allowance + self.max_speed * dt, period_worth)
        cmd = self.command
        if cmd is None:
            return self.goal
        if cmd.mode == "joint_target":
            wanted = cmd.joint_target.astype(float)
        else:
            wanted = self.goal + cmd.joint_velocity * dt
        inside = np.clip(wanted, self.limits[:, 0], self.limits[:, 1])
        if np.any(inside != wanted):
            self.hits["joint_limit"] += 1
        step = np.clip(inside - self.goal, -self.allowance, self.allowance)
        if np.any(step != inside - self.goal):
            self.hits["velocity"] += 1
        self.allowance = np.maximum(self.allowance - np.abs(step), 0.0)
        return self.goal + step

    def _write_goal(self) -> bool:
        """Send the goal unless the motors already have it (a write carries news only)."""
        if self.written is not None and np.array_equal(self.goal, self.written):
            return True
        action = dict(zip(self.names, self.goal.tolist(), strict=True))
        try:
            sent = self.robot.send_action(action)
        except BUS_ERRORS as exc:
            self._bus_failed(exc)
            return False
        # max_relative_target (LeRobot's own) may have moved it closer to the arm
        self.goal = np.array([sent.get(n, action[n]) for n in self.names], dtype=float)
        self.written = self.goal.copy()
        return True

    def _read(self) -> None:
        try:
            observation = self.robot.get_observation()
        except BUS_ERRORS as exc:
            self.position = None
            self._bus_failed(exc)
            return
        now = time.monotonic()
        position = np.array([observation[n] for n in self.names], dtype=float)
        if self.position is not None and now > self._read_at:
            self.velocity = (position - self.position) / (now - self._read_at)
        else:
            self.velocity = np.zeros(len(self.names))
        self.position, self._read_at = position, now
        self._failures = 0

    def state(self, stamp_ns: int) -> RobotState | None:
        if not self.connected or self.position is None:
            return None
        return RobotState(
            stamp_ns=stamp_ns,
            robot_type=self.robot_type,
            joint_names=list(self.names),
            joint_units=list(self.units),
            joint_pos=self.position.copy(),
            joint_vel=self.velocity.copy(),
            ee_pos=np.zeros(3),
            ee_quat=np.array([1.0, 0.0, 0.0, 0.0]),
            gripper=0.0,
            joint_target=self.goal.copy(),
        )

    def extra(self, stamp_ns: int) -> list[tuple[str, Message]]:
        return []

    def reset(self, seed: int | None) -> int:
        """A real arm has no scene to set up: -1, the seed of no scene."""
        return -1

    def scene(self) -> tuple[bool | None, dict[str, list[float]]]:
        return None, {}


def build_arm(cfg: LeRobotRobotConfig, where: str, log: logging.Logger | None = None) -> LeRobotArm:
    """The driver of the robot `cfg` names, its calibration file checked; no port opened.
    A bad key, type or a missing calibration: a ConfigError naming `where`.KEY."""
    config = cfg.device_config(where)

    def make_robot() -> Any:
        robot = lerobot_devices.make_device("robot", cfg.type, config, where)
        lerobot_devices.require_calibration("robot", cfg.type, config, robot, where)
        return robot

    return LeRobotArm(cfg, make_robot, where, log)


def main(argv: list[str] | None = None) -> None:
    node, cfg = node_lib.start("lerobot_robot", LeRobotRobotConfig, argv)
    with node:  # closes the bus on any exit, exceptions included
        where = f"{node.launch.path}: {node.name}"
        try:
            if node.launch.rig.robot_type != cfg.type:
                raise ConfigError(
                    f"{node.launch.path}: rig.robot_type is {node.launch.rig.robot_type!r} but "
                    f"{node.name}.type is {cfg.type!r}: set rig.robot_type: {cfg.type} (the "
                    "episodes and their export name the robot by it)"
                )
            arm = build_arm(cfg, where, node.log)
        except ConfigError as exc:
            node.log.error("%s", exc)
            raise SystemExit(2) from None
        try:
            arm.connect()
        except BUS_ERRORS as exc:
            node.log.error(
                "%s: %s on %s: %s", where, cfg.type, arm.port, " ".join(str(exc).split())
            )
            raise SystemExit(1) from None
        node.log.info(
            "%s %r on %s: %s; limits %s; control %.0f Hz",
            cfg.type, arm.robot.id, arm.port,
            ", ".join(f"{n} [{u}]" for n, u in zip(arm.names, arm.units, strict=True)),
            np.round(arm.limits, 1).tolist(), cfg.rate_hz,
        )  # fmt: skip
        try:
            robot_driver.run(node, arm, robot_driver.LoopSafety(cfg.command_timeout_s))
        finally:
            arm.disconnect()


if __name__ == "__main__":
    main()
