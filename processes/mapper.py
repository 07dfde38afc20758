"""mapper: turns operator input into robot commands and episode events.

Modes (`mapper.mode`); every command is a velocity, so it means the same whatever the
mapper's and the robot's rates:
- cartesian-delta: end-effector linear and angular velocity, axis x pos_scale / rot_scale;
- diff-drive: base linear and angular velocity, axis x configured maximum (and the
  optional camera pan/tilt from the right stick);
- joint-delta: device axes move selected joints, axis x joint_scale in the robot's joint
  units per second (rad/s on the sim arm); with `joint_names` (a LeRobot arm) the
  command names its joints and the gripper is one of them, moved by the triggers;
- joint-target: a joint device (a leader arm, input device `leader`; a trained policy,
  `policy`) sets the follower's joint targets by name, with optional offsets and signs,
  and the gripper (its `gripper` joint, where the follower has none of that name). It
  engages safely: directly when every joint is within `engage_distance` of the device's
  target, else from the follower's pose, closing the gap at `engage_speed` (both in the
  follower's joint units); a device that stops reporting, or a follower whose state
  stops, makes it stop sending (the driver holds) until both are back, when it engages
  again by the same rule.

Bindings say which device axis drives which command axis ("-lx" flips the sign); each
device has defaults. Then: deadzone, smoothing (EMA or moving average), the dead-man
switch (on by default for gamepad and spacemouse; releasing it stops motion at once and
clears the filters), and button edges become episode requests to the logger, each press
with ids of its own, sent in order without waiting (a refusal is logged when its reply
comes). A new input is mapped at
once, and a command goes out at least `rate_hz` times a second; each carries the
stamp_ns of the input it came from and how long it stays valid (valid_for_s). Scales can
be changed live on mapper/params.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import time
from typing import Literal

import numpy as np

from teledemo.common import node as node_lib
from teledemo.common.bus import SubMaster
from teledemo.common.episode_client import (
    EVENT_ACTIONS,
    EpisodeClient,
    NoAnswer,
    new_request_id,
)
from teledemo.processes.configs.mapper import (
    CARTESIAN_AXES,
    CONTROL_ACTIONS,
    DEFAULT_BINDINGS,
    DEFAULT_GRIPPER_BINDING,
    MapperConfig,
    engage_limits,
    episode_buttons,
    per_device,
)
from teledemo.processes.control.arbiter import Arbiter
from teledemo.processes.input_devices.leader import DEVICE as LEADER_DEVICE
from teledemo.schemas import (
    ControlRequest,
    ControlSource,
    EpisodeControl,
    InputState,
    MapperParams,
    RobotCommand,
    RobotState,
    topics,
)

COMMAND_PERIODS_VALID = 2
MIN_VALID_S = 0.2
"""A command stays in force for two of the mapper's least periods, and at least 0.2 s (the
robot loop's default command timeout, which caps it): a lost or late command, or a
stalled tick, does not stop the robot, and it holds soon after the mapper stops."""


CONFIG_CLASS = MapperConfig


class Smoother:
    """Per-axis EMA or moving average; reset() forgets the past (dead-man released)."""

    def __init__(self, kind: str, strength: float, window: int):
        self.kind, self.strength, self.window = kind, strength, max(1, window)
        self._ema: dict[str, float] = {}
        self._hist: dict[str, collections.deque] = {}

    def __call__(self, axis: str, value: float, dt: float = 1 / 30) -> float:
        if self.kind == "ema":
            prev = self._ema.get(axis, 0.0)  # ramps up from rest, also after a reset
            # strength is per 1/30 s: the same time constant however fast input arrives
            keep = self.strength ** (dt * 30.0) if dt > 0 else self.strength
            out = keep * prev + (1.0 - keep) * value
            if abs(out) < 1e-6:  # the tail of a centred stick is a stop, not 600 ticks of
                out = 0.0  # ever smaller moves (the robot holds only on a zero command)
            self._ema[axis] = out
            return out
        if self.kind == "moving-average":
            hist = self._hist.setdefault(axis, collections.deque(maxlen=self.window))
            hist.append(value)
            return sum(hist) / len(hist)
        return value

    def reset(self) -> None:
        self._ema.clear()
        self._hist.clear()


def deadzone(value: float, dz: float) -> float:
    if abs(value) <= dz:
        return 0.0
    return math.copysign(min(1.0, (abs(value) - dz) / (1.0 - dz)), value) if dz else value


class Mapper:
    """The mapping itself, free of the bus: one input state in, one command out."""

    def __init__(self, cfg: MapperConfig):
        self.cfg = cfg
        self.gripper = 0.0
        self.smoother = Smoother(cfg.smoothing, cfg.smoothing_strength, cfg.smoothing_window)
        self._prev_buttons: dict[str, dict[str, bool]] = {}
        self._last_t: float | None = None
        self._parsed: dict[tuple[str, str], list[tuple[str, float, str]]] = {}
        self.follower = LeaderFollower(cfg)
        self.arbiter = Arbiter(cfg.takeover)
        self.policy_seen = False
        """A joint-target rig with a policy: the arbiter decides who is in control. Until
        the policy device is heard, the rig follows any joint device, as without one."""
        self.devices: dict[str, tuple[InputState, float]] = {}
        """Each device's latest state and when it came."""
        self._leader_anchor: dict[str, dict[str, float]] = {}
        self._last_reason = "start"
        self._notes: list[str] = []
        """A leader arm's joints when the policy last took control: moving away from them
        is a takeover."""

    def set_params(self, params: MapperParams) -> dict[str, float]:
        """Apply the non-None values that are positive and finite; return what changed."""
        given = {
            f.name: getattr(params, f.name)
            for f in dataclasses.fields(MapperParams)
            if f.name not in ("seq", "stamp_ns", "src") and getattr(params, f.name) is not None
        }
        for name, value in given.items():  # all checked before any is applied
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value}")
        changed = {n: float(v) for n, v in given.items() if getattr(self.cfg, n) != v}
        for name, value in changed.items():
            setattr(self.cfg, name, value)
        return changed

    def active_params(self) -> MapperParams:
        return MapperParams(
            pos_scale=self.cfg.pos_scale,
            rot_scale=self.cfg.rot_scale,
            linear_max=self.cfg.linear_max,
            angular_max=self.cfg.angular_max,
            joint_scale=self.cfg.joint_scale,
        )

    def velocity_mode(self) -> str:
        """What a velocity device commands: the rig's mode, or in a joint-target rig the
        human_mode of an operator who takes over from a policy."""
        return self.cfg.human_mode if self.cfg.mode == "joint-target" else self.cfg.mode

    def bindings(self, device: str, mode: str | None = None) -> dict[str, str]:
        """{command axis: "[-]device axis"} for this device; in joint-delta with
        joint_names the command axes are joint names (an index binding: the i-th name)."""
        mode = mode or self.velocity_mode()
        given = self.cfg.bindings.get(device)
        bindings = given or per_device(DEFAULT_BINDINGS[mode], device)
        names = self.cfg.joint_names
        if mode != "joint-delta" or not names:
            return bindings
        out = {}
        for joint, source in bindings.items():
            if not joint.isdigit():
                out[joint] = source
            elif int(joint) < len(names):
                out[names[int(joint)]] = source
        if not given and self.cfg.gripper_joint in names and device in DEFAULT_GRIPPER_BINDING:
            out[self.cfg.gripper_joint] = DEFAULT_GRIPPER_BINDING[device]
        return out

    def _sources(self, device: str) -> list[tuple[str, float, str]]:
        """(command axis, sign, device axis) of each binding, parsed once per device:
        the mapping runs for every input state, on the path to its command."""
        mode = self.velocity_mode()
        sources = self._parsed.get((device, mode))
        if sources is None:
            sources = [(target, -1.0 if source.startswith("-") else 1.0, source.lstrip("-"))
                       for target, source in self.bindings(device, mode).items()]  # fmt: skip
            self._parsed[(device, mode)] = sources
        return sources

    def _raw_axes(self, state: InputState) -> dict[str, float]:
        """Each bound command axis's value in [-1, 1], after the deadzone, unsmoothed."""
        out = {}
        for target, sign, name in self._sources(state.device):
            if name == "triggers":  # one axis from two: RT up, LT down
                raw = state.axes.get("rt", 0.0) - state.axes.get("lt", 0.0)
            else:
                raw = state.axes.get(name, 0.0)
            value = sign * raw if math.isfinite(raw) else 0.0
            out[target] = deadzone(max(-1.0, min(1.0, value)), self.cfg.deadzone)
        return out

    def _axes(self, state: InputState, dt: float) -> dict[str, float]:
        return {t: self.smoother(t, v, dt) for t, v in self._raw_axes(state).items()}

    def enabled(self, state: InputState) -> bool:
        if not self.cfg.deadman.get(state.device, False):
            return True
        button = per_device(self.cfg.enable_button, state.device, "enable")
        return bool(state.buttons.get(button, False))

    def leader_state(self, state: InputState, now: float | None = None) -> None:
        """Every device's state, for joint-target: a joint device's reading (a leader
        arm's, a policy's: any device whose states carry joints) goes to the follower when
        that device is in control, whichever device's state is the freshest (a second
        input may send the episode keys); an operator device's activity to the arbiter."""
        now = time.monotonic() if now is None else now
        previous = self.devices.get(state.device)
        self.devices[state.device] = (state, now)
        if state.device == self.cfg.takeover.policy_device and not self.policy_seen:
            self.policy_seen = True
            self._leader_anchor = {}
            self._notes.append(
                f"control: a policy is in the rig (input/{state.device}): the arbiter decides "
                f"who is in control, starting with the {self.arbiter.source}"
            )
            self.follower.phase, self.follower.leader, self.follower.device = "waiting", None, ""
        if self.policy_seen and state.device != self.cfg.takeover.policy_device:
            before = previous[0].joints if previous else {}
            self.arbiter.activity(state.device, self.operator_active(state, before), now)
            self._apply_switches(now)
        if self._follows(state):
            self.follower.leader_state(state, now)

    def _follows(self, state: InputState) -> bool:
        """Whether this state's device is the joint device in control."""
        if not self.policy_seen:
            is_joint = state.device == LEADER_DEVICE or bool(state.joints)
            return is_joint or state.device == self.follower.device
        source = self.arbiter.source
        if source == "policy":
            return state.device == self.cfg.takeover.policy_device
        return source == "human" and state.device == self.arbiter.human_device

    def operator_active(self, state: InputState, before: dict[str, float] | None = None) -> bool:
        """An operator device moved beyond its deadzone, or holds its dead-man or clutch:
        it takes over from the policy. A leader arm: a joint moved `joint_threshold` from
        where it was at the last switch; in control, a joint moving from `before` (its
        previous reading)."""
        if not state.connected:
            return False
        if state.joints:
            robot = self.follower.robot
            limit = self.cfg.takeover.joint_threshold
            if limit is None:
                limit = engage_limits(self.cfg, robot.joint_units if robot else [])[0]
            if self.arbiter.source == "human" and state.device == self.arbiter.human_device:
                # In control: moving at all (against its previous reading) is activity.
                anchor, limit = before or {}, limit / 20
            else:  # not in control: moved away from where it was at the last switch
                anchor = self._leader_anchor.setdefault(state.device, dict(state.joints))
            return any(abs(v - anchor.get(k, v)) > limit for k, v in state.joints.items())
        if self.cfg.deadman.get(state.device, False) and self.enabled(state):
            return True
        threshold = self.cfg.takeover.threshold
        return any(abs(v) >= threshold for v in self._raw_axes(state).values())

    def robot_state(self, state: RobotState, now: float | None = None) -> None:
        """The follower's pose, for joint-target's engage."""
        self.follower.robot_state(state, time.monotonic() if now is None else now)

    def control_source(self) -> ControlSource | None:
        """Who is in control, in a joint-target rig with a policy (None otherwise)."""
        if not self.policy_seen:
            return None
        a = self.arbiter
        return ControlSource(
            source=a.source,
            device=a.human_device if a.source == "human" else "",
            reason=self._last_reason,
            interventions=a.interventions,
        )

    def control_request(self, request: ControlRequest, now: float | None = None) -> None:
        """A control button from elsewhere (a web page): as a device's control button. A
        rig without a policy has nobody to switch to: a ValueError says so."""
        if not self.policy_seen:
            raise ValueError(f"{request.action}: no policy is running in this rig")
        if request.action not in CONTROL_ACTIONS:
            raise ValueError(f"unknown control action {request.action!r}")
        now = time.monotonic() if now is None else now
        who = request.device or request.src or "web"
        self.arbiter.button(request.action, who if who in self.devices else "", now)
        self._apply_switches(now)

    def _apply_switches(self, now: float) -> None:
        """At each switch: the follower engages again from the robot's pose (every step
        bounded), the velocity filters start from rest, the leader's anchor is where it
        is now; noted for the log. A policy is followed from its first reading after the
        switch: the one before was planned before the pause or the correction."""
        for switch in self.arbiter.take_switches():
            self._last_reason = switch.why
            self._notes.append(f"control: {switch.old} -> {switch.new} ({switch.why})")
            self.follower.phase = "waiting"
            self.follower.leader, self.follower.device = None, ""
            self.smoother.reset()
            self._last_t = None
            if self.follower.robot is not None:  # the gripper stays as it is: no drop
                self.gripper = float(self.follower.robot.gripper)
            self._leader_anchor = {  # a leader takes over by moving from where it is now
                d: dict(st.joints) for d, (st, _at) in self.devices.items() if st.joints
            }
            if switch.new == "policy":  # its last reading was planned before the switch
                latest = self.devices.get(self.cfg.takeover.policy_device)
                self.follower.stale = (latest[0].device, latest[0].stamp_ns) if latest else None
                continue
            latest = self.devices.get(switch.device)
            if latest is not None and latest[0].joints:
                self.follower.leader_state(latest[0], latest[1])

    def take_notes(self) -> list[str]:
        """What joint-target and the arbiter did since the last call, for the log."""
        notes, self._notes = self._notes + self.follower.take_notes(), []
        return notes

    def command(self, state: InputState | None, now: float | None = None) -> RobotCommand | None:
        """The command for this moment; zero motion without a live, enabled device. In
        joint-target mode None while not engaged, or paused: nothing is sent, so the
        driver holds. With a policy in the rig, the source in control gives it."""
        now = time.monotonic() if now is None else now
        if self.cfg.mode != "joint-target":
            return self._velocity_command(state, now, self.cfg.mode)
        if state is not None and self.devices.get(state.device, (None,))[0] is not state:
            self.leader_state(state, now)
        if not self.policy_seen:
            return self.follower.command(now)
        source = self.arbiter.update(now)
        self._apply_switches(now)
        if source == "paused" or (source == "human" and not self.arbiter.human_device):
            return None  # paused, or a human in control whose device has not moved yet
        human = self.devices.get(self.arbiter.human_device) if source == "human" else None
        if human is not None and not human[0].joints:  # a velocity device took over
            fresh = now - human[1] <= self.cfg.input_timeout_s
            return self._velocity_command(human[0] if fresh else None, now, self.cfg.human_mode)
        cmd = self.follower.command(now)
        followed = self.follower.leader
        if cmd is not None and followed is not None and "gripper" not in followed.joints:
            cmd.gripper = self.gripper  # a joint device without a gripper leaves it be
        return cmd

    def _velocity_command(self, state: InputState | None, now: float, mode: str) -> RobotCommand:
        dt = 0.0 if self._last_t is None else min(now - self._last_t, 0.2)
        self._last_t = now
        cmd = RobotCommand(
            mode=MODE_COMMAND[mode],
            gripper=self.gripper,
            valid_for_s=command_valid_for_s(self.cfg),
        )
        live = state is not None and state.connected
        if live and self.enabled(state):
            axes = self._axes(state, dt if dt > 0 else 1.0 / self.cfg.rate_hz)
        else:
            axes = {}
            self.smoother.reset()  # released: stop at once, no filter tail
        if live:
            if self.enabled(state):  # the gripper moves only with the dead-man held, too
                self._gripper(state, dt)
            cmd.gripper = self.gripper
            cmd.input_stamp_ns = state.stamp_ns
        if mode == "cartesian-delta":
            pos, rot = self.cfg.pos_scale, self.cfg.rot_scale
            cmd.ee_velocity = np.array(
                [axes.get(a, 0.0) * (pos if i < 3 else rot) for i, a in enumerate(CARTESIAN_AXES)]
            )
        elif mode == "diff-drive":
            cmd.base_velocity = np.array(
                [axes.get("linear", 0.0) * self.cfg.linear_max,
                 axes.get("angular", 0.0) * self.cfg.angular_max]
            )  # fmt: skip
            cmd.pan_tilt = np.array([axes.get("pan", 0.0), axes.get("tilt", 0.0)]) * (
                self.cfg.pan_tilt_max
            )
        elif self.cfg.joint_names:
            cmd.joint_names = list(self.cfg.joint_names)
            vec = np.array([axes.get(name, 0.0) for name in self.cfg.joint_names])
            cmd.joint_velocity = vec * self.cfg.joint_scale
        else:
            vec = np.array([axes.get(str(i), 0.0) for i in range(self.cfg.joints)])
            cmd.joint_velocity = vec * self.cfg.joint_scale
        return cmd

    def _gripper(self, state: InputState, dt: float) -> None:
        if "gripper" in state.axes:  # absolute (scripted)
            value = state.axes["gripper"]
            if math.isfinite(value):
                self.gripper = min(1.0, max(0.0, value))
        elif "rt" in state.axes or "lt" in state.axes:  # triggers: close with RT, open with LT
            rate = state.axes.get("rt", 0.0) - state.axes.get("lt", 0.0)
            if math.isfinite(rate):
                self.gripper = min(1.0, max(0.0, self.gripper + rate * self.cfg.gripper_speed * dt))

    def events(self, state: InputState | None, now: float | None = None) -> list[EpisodeControl]:
        """Episode requests from buttons that went down since this device's last state:
        one press is one request (a rerecord two), each with its own id, however fast
        the device is polled. What toggle and stop_if_recording do is the logger's call.
        A control button (take over, hand back, pause) goes to the arbiter instead."""
        if state is None:
            return []
        now = time.monotonic() if now is None else now
        prev = self._prev_buttons.get(state.device, {})
        pressed = [b for b, down in state.buttons.items() if down and not prev.get(b, False)]
        self._prev_buttons[state.device] = dict(state.buttons)
        if "gripper_toggle" in pressed:
            self.gripper = 0.0 if self.gripper > 0.5 else 1.0
        table = episode_buttons(self.cfg, state.device)
        out = []
        for button in pressed:
            action = table.get(button, "")
            if action in CONTROL_ACTIONS:
                if self.policy_seen:
                    self.arbiter.button(action, state.device, now)
                continue
            steps = EVENT_ACTIONS.get(action, [])
            out += [
                EpisodeControl(action=a, success=s, request_id=new_request_id()) for a, s in steps
            ]
        return out


MODE_COMMAND = {
    "cartesian-delta": "ee_velocity",
    "diff-drive": "base_velocity",
    "joint-delta": "joint_velocity",
    "joint-target": "joint_target",
}


def command_valid_for_s(cfg: MapperConfig) -> float:
    return max(COMMAND_PERIODS_VALID / cfg.rate_hz, MIN_VALID_S)


class LeaderFollower:
    """joint-target without the bus: the leader's joints in, the follower's targets out.

    Phases: waiting (nothing sent: no live leader or follower state, or just lost one),
    ramping, following (the target is the leader's mapped pose). Ramping starts at the
    follower's pose: the target is the leader's pose plus the gap there was, and that gap
    closes at engage_speed per joint (never more than engage_speed / rate_hz a command).
    So a leader held still is reached at engage_speed, a moving one is followed at once
    with the gap closing on top, and either is reached in the same time, gap / speed.
    """

    def __init__(self, cfg: MapperConfig):
        self.cfg = cfg
        self.phase: Literal["waiting", "ramping", "following"] = "waiting"
        self.robot: RobotState | None = None
        self.robot_at = -math.inf
        self.leader: InputState | None = None
        self.leader_at = -math.inf
        self.device = ""
        """The joint device followed (its last reading's device name)."""
        self.target = np.zeros(0)
        self.gap = np.zeros(0)
        """Ramping: the follower's target minus the leader's mapped pose, closing to 0."""
        self._ramp_t = 0.0
        self._ramp_started = 0.0
        self._notes: list[str] = []
        self._last_hold = ""
        self.stale: tuple[str, int] | None = None
        """A (device, stamp) reading not to follow: at a switch to a policy, its last
        output (planned before the pause or the correction), which keepalives repeat."""

    def _note(self, text: str) -> None:
        self._notes.append(text)

    def take_notes(self) -> list[str]:
        notes, self._notes = self._notes, []
        return notes

    def robot_state(self, state: RobotState, now: float) -> None:
        self.robot, self.robot_at = state, now

    def leader_state(self, state: InputState, now: float) -> None:
        """A new reading (a stamp not seen before) keeps the leader live; a repeat of the
        last one, as a keepalive carries, does not. A reading from another joint device
        engages again, from the follower's pose."""
        if self.stale == (state.device, state.stamp_ns):
            return
        if state.device != self.device and state.joints:
            if self.device:
                self._note(f"joint-target: now following {state.device} (was {self.device})")
                self.phase = "waiting"
            self.device, self.leader = state.device, None
        if not state.connected:
            self.leader, self.leader_at = None, -math.inf
        elif state.joints and (self.leader is None or state.stamp_ns != self.leader.stamp_ns):
            self.leader, self.leader_at = state, now

    def leader_target(self) -> np.ndarray | str:
        """The follower's target from the leader's pose, in the follower's joint order,
        or why there is none."""
        assert self.robot is not None and self.leader is not None
        bad = [k for k, v in self.leader.joints.items() if not math.isfinite(v)]
        if bad:
            return f"the {self.device} sent a value that is not a number for {', '.join(bad)}"
        out = []
        for joint in self.robot.joint_names:
            source = self.cfg.joint_map.get(joint, joint)
            if source not in self.leader.joints:
                return f"the {self.device} has no joint {source!r} for the follower's {joint!r}"
            value = self.leader.joints[source] * self.cfg.joint_signs.get(joint, 1.0)
            out.append(value + self.cfg.joint_offsets.get(joint, 0.0))
        return np.array(out, dtype=np.float64)

    def _hold_reason(self, now: float) -> str:
        if self.robot is None:
            return "no follower state yet"
        if now - self.robot_at > self.cfg.robot_timeout_s:
            return f"no follower state for {now - self.robot_at:.2f} s"
        if self.leader is None:
            return f"the {self.device or 'leader'} is not connected"
        timeout = (
            self.cfg.policy_timeout_s
            if self.device == self.cfg.takeover.policy_device
            else self.cfg.leader_timeout_s
        )
        if now - self.leader_at > timeout:
            return f"no {self.device} reading for {now - self.leader_at:.2f} s"
        return ""

    def _hold(self, why: str) -> None:
        if self.phase != "waiting" or why != self._last_hold:
            self._note(f"joint-target: holding: {why}")
        self.phase, self._last_hold = "waiting", why

    def command(self, now: float) -> RobotCommand | None:
        why = self._hold_reason(now)
        desired = None if why else self.leader_target()
        if isinstance(desired, str):
            why = desired
        if why:
            self._hold(why)
            return None
        assert self.robot is not None and self.leader is not None and desired is not None
        names = list(self.robot.joint_names)
        if self.phase == "waiting":
            self._engage(desired, np.asarray(self.robot.joint_pos, dtype=np.float64), names, now)
        if self.phase == "ramping":
            dt = min(max(0.0, now - self._ramp_t), 1.0 / self.cfg.rate_hz)
            self._ramp_t = now
            step = engage_limits(self.cfg, self.robot.joint_units)[1] * dt
            self.gap = self.gap - np.clip(self.gap, -step, step)
            self.target = desired + self.gap
            if not np.any(self.gap):
                self.phase = "following"
                self._note(
                    f"joint-target: engaged after a {now - self._ramp_started:.2f} s ramp: "
                    "following the leader"
                )
        else:
            self.target = desired
        gripper = self.leader.joints.get("gripper") if "gripper" not in names else None
        return RobotCommand(
            mode="joint_target",
            joint_target=self.target.copy(),
            joint_names=names,
            gripper=float(np.clip(gripper, 0.0, 1.0)) if gripper is not None else 0.0,
            valid_for_s=command_valid_for_s(self.cfg),
            input_stamp_ns=self.leader.stamp_ns,
        )

    def _engage(self, desired: np.ndarray, pose: np.ndarray, names: list[str], now: float):
        """Follow at once if the leader is close to the follower, else ramp from its pose."""
        self._last_hold = ""
        gap = np.abs(desired - pose)
        worst = int(np.argmax(gap))
        assert self.robot is not None
        distance, speed = engage_limits(self.cfg, self.robot.joint_units)
        if gap[worst] <= distance:
            self.phase = "following"
            self._note(
                f"joint-target: engaged directly: every joint within engage_distance "
                f"{distance:g} of the {self.device} (largest gap {gap[worst]:.2f} "
                f"on {names[worst]})"
            )
            return
        self.phase, self.gap = "ramping", pose - desired
        self._ramp_t = self._ramp_started = now
        self._note(
            f"joint-target: the {self.device} is {gap[worst]:.2f} from the follower on "
            f"{names[worst]} (engage_distance {distance:g}): closing the gap "
            f"at engage_speed {speed:g}/s, then following"
        )


def freshest_input(sm: SubMaster, max_age_s: float) -> InputState | None:
    best = None
    for topic, msg in sm.latest.items():
        if not (topic.startswith("input/") and isinstance(msg, InputState)):
            continue
        if sm.fresh(topic, max_age_s) and (best is None or sm.recv_ns[topic] > sm.recv_ns[best]):
            best = topic
    return sm.latest[best] if best else None


def main(argv: list[str] | None = None) -> None:
    node, cfg = node_lib.start("mapper", MapperConfig, argv)
    with node:
        mapper = Mapper(cfg)
        queued = ["input/*", topics.MAPPER_PARAMS]
        if cfg.mode == "joint-target":  # the follower's pose, for the engage; control buttons
            queued += [topics.ROBOT_STATE, topics.CONTROL_REQUEST]
        sm = SubMaster(node.bus, ["input/*"], queued=queued)
        episodes = EpisodeClient(node.bus)
        period = 1.0 / cfg.rate_hz
        next_command = time.monotonic()
        node.pm.send(topics.MAPPER_ACTIVE_PARAMS, mapper.active_params())
        node.ready()
        while node.running:
            sm.update(timeout=max(0.0, next_command - time.monotonic()))
            fresh_input = False
            requests: list[EpisodeControl] = []
            for topic, _recv, msg in sm.drain():
                if isinstance(msg, MapperParams) and topic == topics.MAPPER_PARAMS:
                    try:
                        changed = mapper.set_params(msg)
                    except ValueError as exc:
                        node.log.warning("mapper/params from %s refused: %s", msg.src, exc)
                        continue
                    node.log.info("params changed by %s: %s", msg.src, changed)
                    node.pm.send(topics.MAPPER_ACTIVE_PARAMS, mapper.active_params())
                elif isinstance(msg, InputState):
                    requests += mapper.events(msg)  # every state, so no press is missed
                    if cfg.mode == "joint-target":
                        mapper.leader_state(msg)
                    fresh_input = True
                elif isinstance(msg, RobotState) and topic == topics.ROBOT_STATE:
                    mapper.robot_state(msg)
                elif isinstance(msg, ControlRequest) and topic == topics.CONTROL_REQUEST:
                    try:
                        mapper.control_request(msg)
                    except ValueError as exc:
                        node.log.warning("control/request from %s refused: %s", msg.src, exc)
            # The command first: the episode requests, their replies and the log can wait
            # for it, a new input's motion should not wait for them.
            now = time.monotonic()
            if fresh_input or now >= next_command:
                state = freshest_input(sm, cfg.input_timeout_s)
                command = mapper.command(state, now)
                if command is not None:
                    node.pm.send(topics.ROBOT_COMMAND, command)
                control = mapper.control_source()
                if control is not None:  # a policy in the rig: who is in control, each tick
                    node.pm.send(topics.CONTROL_SOURCE, control)
                next_command = max(next_command + period, now) if not fresh_input else now + period
                for note in mapper.take_notes():
                    node.log.info("%s", note)
            for event in requests:
                episodes.send(event.action, success=event.success, request_id=event.request_id)
            for request, reply in episodes.replies():
                if isinstance(reply, NoAnswer):
                    node.log.warning("%s button: %s", request.action, reply)
                elif not reply.ok:
                    node.log.warning(
                        "%s button %s: %s", request.action, reply.result, reply.message
                    )
            node.heartbeat(invalid_messages=sm.invalid_total)


if __name__ == "__main__":
    main()
