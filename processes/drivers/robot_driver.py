"""The robot interface every driver implements, and the control loop that runs it.

A driver (sim_robot's ArmSim, or a real arm's driver: one new file) provides:
- `robot_type`, `rate_hz`;
- `validate(cmd) -> reason | None`: can this command kind and shape be applied at all;
- `apply(cmd)`: take a valid command as the one in force;
- `hold()`: stop where it is now (zero velocity for a base) until the next command;
- `estop(engaged)`: the e-stop was engaged (hold; a real arm may also free its motors)
  or cleared;
- `connected`: whether it can reach the robot now (always, in sim); while it cannot, it
  keeps trying to reconnect in step() and commands are not applied;
- `step()`: one control period of 1 / rate_hz: integrate the command in force over it,
  enforcing its own joint limits, workspace and speed limits and counting each hit in
  `hits` (a Counter of limit kinds), then physics substeps in sim (hardware runs itself);
- optionally `act_now()`: send the command just applied to the robot at once, between
  ticks (hardware, whose goal write is cheap); a driver with it gets each command as it
  arrives instead of at its next tick (sim drivers have none: physics steps at the tick);
- `state(stamp_ns) -> RobotState | None` (None: nothing was read this tick, e.g. the port
  is gone, and no robot/state goes out, so the gap shows in the recording's sync report),
  `extra(stamp_ns) -> [(topic, message)]` (the sim state for cameras), `reset(seed) ->
  seed`, `scene() -> (task_success, objects)`, `sim_time` (None for hardware).

`run()` is the loop around it, the same for every driver, so the safety rules are
enforced whatever the mapper sends: NaN or Inf commands are rejected and counted, a
command watchdog holds position once the command in force is no longer valid (its
valid_for_s, at most command_timeout_s, after it arrived), the e-stop topic freezes the
robot until cleared, and every limit hit is counted and published in robot/status.
Commands are velocities, so the sender's rate and the driver's are independent. A reset
is a request on robot/reset, answered from the loop with the new scene seed (the one the
request names, to set up a recorded scene again; refused while the e-stop is engaged).
"""

from __future__ import annotations

import collections
import dataclasses
import time
from typing import Protocol

import numpy as np

from teledemo.common.bus import SubMaster
from teledemo.common.episode_client import Answerer
from teledemo.common.node import Node
from teledemo.common.rate import Ratekeeper
from teledemo.schemas import (
    EpisodeControl,
    EpisodeReply,
    EStop,
    RobotCommand,
    RobotState,
    RobotStatus,
    topics,
)
from teledemo.schemas.codec import Message


class RobotDriver(Protocol):
    robot_type: str
    rate_hz: float
    hits: collections.Counter
    sim_time: float | None
    connected: bool

    def validate(self, cmd: RobotCommand) -> str | None: ...

    def apply(self, cmd: RobotCommand) -> None: ...

    def hold(self) -> None: ...

    def estop(self, engaged: bool) -> None: ...

    def step(self) -> None: ...

    def state(self, stamp_ns: int) -> RobotState | None: ...

    def extra(self, stamp_ns: int) -> list[tuple[str, Message]]: ...

    def reset(self, seed: int | None) -> int: ...

    def scene(self) -> tuple[bool | None, dict[str, list[float]]]: ...


@dataclasses.dataclass
class LoopSafety:
    """The limits the loop enforces for every driver."""

    command_timeout_s: float = 0.2
    """The longest a command stays in force, whatever its valid_for_s says."""
    status_interval_s: float = 1.0


def finite(cmd: RobotCommand) -> bool:
    arrays = (cmd.ee_velocity, cmd.joint_velocity, cmd.joint_target, cmd.base_velocity,
              cmd.pan_tilt)  # fmt: skip
    try:
        scalars = np.isfinite(cmd.gripper) and np.isfinite(cmd.valid_for_s)
        return bool(scalars and all(np.all(np.isfinite(a)) for a in arrays))
    except TypeError:  # not numbers at all
        return False


def joint_names_problem(cmd: RobotCommand, names: list[str]) -> str | None:
    """Why a joint command's joint_names do not fit a driver's joints (empty names mean
    the driver's order), or None."""
    if cmd.joint_names and list(cmd.joint_names) != list(names):
        return f"{cmd.mode} is for joints {list(cmd.joint_names)}, this robot's are {list(names)}"
    return None


def valid_for_s(cmd: RobotCommand, safety: LoopSafety) -> float:
    """How long after its arrival the command stays in force."""
    if cmd.valid_for_s > 0:
        return min(cmd.valid_for_s, safety.command_timeout_s)
    return safety.command_timeout_s


class CommandGate:
    """What the loop lets through to the driver: the e-stop and the newest command, each
    command checked (expired, disconnected, e-stopped, NaN, invalid) before it is applied,
    and the watchdog that holds once the command in force is no longer valid."""

    def __init__(self, node: Node, driver: RobotDriver, safety: LoopSafety):
        self.node, self.driver, self.safety = node, driver, safety
        self.hits = driver.hits
        self.estop = False
        self.watchdog = False
        self.last_seq: int | None = None
        self.applied = (0, 0)  # (input stamp, receive time) of the last command applied
        self.in_force_until = 0.0  # monotonic time at which the last applied command expires
        self.moving = False  # the last command was applied (so a rejection must stop the robot)
        self.connected = driver.connected
        self.changed = True  # something robot/status shows changed

    def take(self, sm: SubMaster) -> bool:
        """Take in the e-stop events and the newest command of `sm`; True when a command
        was applied."""
        hits, driver, log = self.hits, self.driver, self.node.log
        for _topic, _recv, msg in sm.drain():
            if isinstance(msg, EStop) and msg.engaged != self.estop:
                self.estop = msg.engaged
                driver.estop(self.estop)
                log.warning(
                    "E-STOP %s by %s%s", "ENGAGED" if self.estop else "cleared", msg.src,
                    f": {msg.reason}" if msg.reason else "",
                )  # fmt: skip
                self.changed = True
        if driver.connected != self.connected:
            self.connected, self.changed = driver.connected, True
            if not self.connected:  # the driver dropped the command in force with the port
                self.moving, self.in_force_until = False, 0.0
        cmd = sm[topics.ROBOT_COMMAND]
        if not isinstance(cmd, RobotCommand) or cmd.seq == self.last_seq:
            return False
        self.last_seq = cmd.seq
        # A rejected command holds the robot at once, so nothing is left in force for the
        # watchdog to expire later.
        if sm.age_s(topics.ROBOT_COMMAND) > valid_for_s(cmd, self.safety):
            hits["expired"] += 1  # the one in force, if any, runs out on its own
        elif not self.connected:
            hits["disconnected"] += 1  # nothing to apply it to
        elif self.estop:
            hits["estop"] += 1
        elif not finite(cmd):
            hits["nonfinite"] += 1
            self._stop()
            log.warning("rejected command %d from %s: NaN or Inf", cmd.seq, cmd.src)
        elif problem := driver.validate(cmd):
            hits["invalid"] += 1
            self._stop()
            log.warning("rejected command %d: %s", cmd.seq, problem)
        else:
            driver.apply(cmd)
            self.moving = True
            self.applied = (cmd.input_stamp_ns, sm.recv_ns[topics.ROBOT_COMMAND])
            self.in_force_until = time.monotonic() + valid_for_s(cmd, self.safety)
            if self.watchdog:
                self.watchdog, self.changed = False, True
            return True
        return False

    def _stop(self) -> None:
        if self.moving:
            self.driver.hold()  # once: holding again each tick would let it creep
            self.moving, self.in_force_until = False, 0.0

    def expire(self) -> None:
        """Hold once the command in force is no longer valid. Only applied commands count:
        a stream of rejected ones must not keep a base driving on its last good velocity.
        Its life runs on the monotonic clock, from when it was applied: a step of the wall
        clock must not extend it."""
        if self.in_force_until and time.monotonic() > self.in_force_until and not self.watchdog:
            self.driver.hold()  # no valid command any more: hold position
            self.moving = False
            self.watchdog = True
            self.hits["watchdog"] += 1
            self.changed = True
            self.node.log.warning("no valid command (the last one has expired): holding")

    @property
    def rejected(self) -> int:
        return self.hits["nonfinite"] + self.hits["invalid"] + self.hits["estop"]


def run(node: Node, driver: RobotDriver, safety: LoopSafety) -> None:
    sm = SubMaster(node.bus, [topics.ROBOT_COMMAND], queued=[topics.ROBOT_ESTOP])
    rk = Ratekeeper(driver.rate_hz)
    gate = CommandGate(node, driver, safety)
    act_now = getattr(driver, "act_now", None)
    seed = driver.reset(None)
    rtf_mark = (time.monotonic(), driver.sim_time)
    rtf = 1.0
    next_status = 0.0
    last_success = None

    def reset(req: EpisodeControl, _recv_ns: int) -> EpisodeReply:
        nonlocal seed
        answer = {"request_id": req.request_id, "action": req.action}
        if req.action != "reset":
            return EpisodeReply(**answer, result="refused", reason="bad_request", scene_seed=seed,
                                message=f"{req.action!r}: robot/reset takes only reset")  # fmt: skip
        if gate.estop:
            node.log.warning("reset from %s refused: the e-stop is engaged", req.src)
            return EpisodeReply(**answer, result="refused", reason="estop", scene_seed=seed,
                                message="reset refused: the e-stop is engaged")  # fmt: skip
        if req.seed is not None and req.seed < 0:
            return EpisodeReply(**answer, result="refused", reason="bad_request", scene_seed=seed,
                                message=f"reset: seed {req.seed} is negative")  # fmt: skip
        seed = driver.reset(req.seed)
        node.log.info("scene reset (seed %d)", seed)
        gate.changed = True
        return EpisodeReply(**answer, result="ok", message=f"scene seed {seed}", scene_seed=seed)

    resets = Answerer(node.bus, topics.ROBOT_RESET, reset)
    node.ready()
    while node.running:
        sm.update()
        gate.take(sm)
        resets.answer()  # after the e-stop events: a reset is refused while it is engaged
        gate.expire()
        driver.step()
        stamp = time.time_ns()
        robot = driver.state(stamp)
        if robot is not None:
            robot.rejected_commands = gate.rejected
            robot.command_input_stamp_ns, robot.command_recv_ns = gate.applied
            robot.loop_lateness_ms = 1000.0 * rk.lateness_s
            robot.loop_missed_deadlines = rk.missed_deadlines
            node.pm.send(topics.ROBOT_STATE, robot)
        for topic, msg in driver.extra(stamp):
            node.pm.send(topic, msg)
        now = time.monotonic()
        success, objects = driver.scene()
        if success != last_success:
            last_success, gate.changed = success, True
        if gate.changed or now >= next_status:
            wall0, sim0 = rtf_mark
            if driver.sim_time is not None and sim0 is not None and now - wall0 > 0.5:
                if driver.sim_time >= sim0:  # (a reset sends sim time back to zero)
                    rtf = (driver.sim_time - sim0) / (now - wall0)
                rtf_mark = (now, driver.sim_time)
            node.pm.send(
                topics.ROBOT_STATUS,
                RobotStatus(
                    stamp_ns=stamp,
                    robot_type=driver.robot_type,
                    estop=gate.estop,
                    connected=gate.connected,
                    watchdog_active=gate.watchdog,
                    limit_hits=dict(driver.hits),
                    real_time_factor=rtf,
                    loop_hz=rk.rate_hz,
                    loop_jitter_p99_ms=rk.jitter_p99_ms,
                    loop_missed_deadlines=rk.missed_deadlines,
                    scene_seed=seed,
                    task_success=success,
                    objects=objects,
                ),
            )
            next_status = now + safety.status_interval_s
            gate.changed = False
        node.heartbeat(rk, sm.invalid_total)
        # A driver that can act between ticks (hardware) takes each command as it arrives
        # instead of at the next tick: the wait for the tick is a wait for messages.
        while act_now is not None and node.running and (left := rk.time_left()) > 0:
            if sm.update(timeout=left) and gate.take(sm):
                act_now()
        rk.keep_time()
