"""The launch.yaml section of the operator input (processes/input.py):
its config dataclass, importable without the process."""

from __future__ import annotations

import dataclasses
from typing import Literal

from teledemo.processes.input_devices.gamepad import GamepadConfig
from teledemo.processes.input_devices.keyboard import KeyboardConfig
from teledemo.processes.input_devices.leader import LeaderConfig
from teledemo.processes.input_devices.phone import PhoneConfig
from teledemo.processes.input_devices.policy import PolicyConfig
from teledemo.processes.input_devices.scripted import ScriptedConfig
from teledemo.processes.input_devices.spacemouse import SpacemouseConfig
from teledemo.processes.input_devices.terminal import TerminalConfig


@dataclasses.dataclass
class InputConfig:
    """Operator input device: which backend, and each backend's settings."""

    device: Literal[
        "keyboard", "terminal", "gamepad", "spacemouse", "leader", "phone", "scripted", "policy"
    ] = "keyboard"
    rate_hz: float = 30.0
    """Least publish rate; device events are published as they come."""
    keyboard: KeyboardConfig = dataclasses.field(default_factory=KeyboardConfig)
    terminal: TerminalConfig = dataclasses.field(default_factory=TerminalConfig)
    gamepad: GamepadConfig = dataclasses.field(default_factory=GamepadConfig)
    spacemouse: SpacemouseConfig = dataclasses.field(default_factory=SpacemouseConfig)
    scripted: ScriptedConfig = dataclasses.field(default_factory=ScriptedConfig)
    leader: LeaderConfig = dataclasses.field(default_factory=LeaderConfig)
    phone: PhoneConfig = dataclasses.field(default_factory=PhoneConfig)
    policy: PolicyConfig = dataclasses.field(default_factory=PolicyConfig)


CONFIG_CLASS = InputConfig
