"""mapper: turns operator input into robot commands and episode events.

Cartesian-delta mode: each tick, axes x/y/z (and roll/pitch/yaw) in [-1, 1] become an
end-effector displacement of axis * scale / rate. Motion needs the dead-man `enable` button
held, except from the scripted operator. Button presses (rising edges) become episode
control events. A stale or disconnected device gives zero motion.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import numpy as np

from teledemo.common import node as node_lib
from teledemo.common.bus import SubMaster
from teledemo.common.rate import Ratekeeper
from teledemo.schemas import EpisodeControl, EpisodeStatus, InputState, RobotCommand, topics


@dataclasses.dataclass
class MapperConfig:
    """Input-to-command mapping: mode, scales, dead-man switch."""

    mode: Literal["cartesian-delta"] = "cartesian-delta"
    rate_hz: float = 30.0
    pos_scale: float = 0.25
    """End-effector speed in m/s at full axis deflection."""
    rot_scale: float = 1.0
    """End-effector angular speed in rad/s at full axis deflection."""
    input_timeout_s: float = 0.25
    deadman: bool = True
    enable_button: str = "enable"
    no_deadman_devices: list[str] = dataclasses.field(default_factory=lambda: ["scripted"])

    def __post_init__(self) -> None:
        for key in ("rate_hz", "pos_scale", "rot_scale", "input_timeout_s"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{key} must be a positive number, got {value}")


CONFIG_CLASS = MapperConfig


class CartesianMapper:
    def __init__(self, cfg: MapperConfig):
        self.cfg = cfg
        self.gripper = 0.0
        self.recording = False
        self._prev_buttons: dict[str, bool] = {}

    def command(self, state: InputState | None) -> RobotCommand:
        """The command for this tick; zero motion without a live, enabled device."""
        delta = np.zeros(6)
        if state is not None and state.connected:
            if "gripper" in state.axes:
                self.gripper = float(np.clip(state.axes["gripper"], 0.0, 1.0))
            enabled = (
                not self.cfg.deadman
                or state.device in self.cfg.no_deadman_devices
                or state.buttons.get(self.cfg.enable_button, False)
            )
            if enabled:
                axes = np.array([state.axes.get(a, 0.0) for a in AXIS_ORDER], dtype=float)
                if np.all(np.isfinite(axes)):
                    axes = np.clip(axes, -1.0, 1.0)
                    delta[:3] = axes[:3] * self.cfg.pos_scale / self.cfg.rate_hz
                    delta[3:] = axes[3:] * self.cfg.rot_scale / self.cfg.rate_hz
        return RobotCommand(mode="ee_delta", ee_delta=delta, gripper=self.gripper)

    def events(self, state: InputState | None) -> list[EpisodeControl]:
        """Episode events from buttons that went down since the last tick."""
        if state is None:
            return []
        pressed = {b for b, down in state.buttons.items() if down and not self._prev_buttons.get(b)}
        self._prev_buttons = dict(state.buttons)
        if "gripper_toggle" in pressed:
            self.gripper = 0.0 if self.gripper > 0.5 else 1.0
        out = []
        if "episode_toggle" in pressed:
            out.append(EpisodeControl(action="stop" if self.recording else "start"))
        if "episode_discard" in pressed:
            out.append(EpisodeControl(action="discard"))
        if "label_success" in pressed:
            out.append(EpisodeControl(action="label", success=True))
        if "label_failure" in pressed:
            out.append(EpisodeControl(action="label", success=False))
        return out


AXIS_ORDER = ("x", "y", "z", "roll", "pitch", "yaw")


def freshest_input(sm: SubMaster, max_age_s: float) -> InputState | None:
    best = None
    for topic, msg in sm.latest.items():
        if (
            topic.startswith("input/")
            and isinstance(msg, InputState)
            and sm.fresh(topic, max_age_s)
        ):
            if best is None or sm.recv_ns[topic] > sm.recv_ns[best]:
                best = topic
    return sm.latest[best] if best else None


def main(argv: list[str] | None = None) -> None:
    node, cfg = node_lib.start("mapper", MapperConfig, argv)
    with node:  # closes the bus on any exit, exceptions included
        mapper = CartesianMapper(cfg)
        sm = SubMaster(node.bus, ["input/*", topics.EPISODE_STATUS])
        rk = Ratekeeper(cfg.rate_hz)
        while node.running:
            sm.update()
            status = sm[topics.EPISODE_STATUS]
            if isinstance(status, EpisodeStatus):
                mapper.recording = status.state == "recording"
            state = freshest_input(sm, cfg.input_timeout_s)
            for event in mapper.events(state):
                node.pm.send(topics.EPISODE_CONTROL, event)
            node.pm.send(topics.ROBOT_COMMAND, mapper.command(state))
            node.heartbeat(rk, sm.invalid_total)
            rk.keep_time()


if __name__ == "__main__":
    main()
