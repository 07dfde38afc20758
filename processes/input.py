"""input: reads one operator device and publishes its state on input/<device>.

`input.device` picks the backend (processes/input_devices/): keyboard (X11), terminal
(termios, works over SSH), gamepad and spacemouse (Linux evdev), a LeRobot leader arm
(any LeRobot teleoperator type), the phone (a page of the web process, heard on
phone/sample), a trained LeRobot policy (its actions as joints, like a leader arm's), or
scripted. A state is published as soon as the device reports something, and at least
`rate_hz` times a second so that consumers can tell a live device from a dead one.
"""

from __future__ import annotations

import threading
import time

from teledemo.common import node as node_lib
from teledemo.common.config import ConfigError
from teledemo.common.lerobot_adapter import LeRobotMissing
from teledemo.common.lerobot_policy import PolicyError
from teledemo.common.node import Node
from teledemo.processes.configs.input import InputConfig
from teledemo.processes.input_devices import InputDevice
from teledemo.processes.input_devices.gamepad import GamepadDevice
from teledemo.processes.input_devices.keyboard import KeyboardDevice
from teledemo.processes.input_devices.leader import LeaderDevice
from teledemo.processes.input_devices.phone import PhoneDevice
from teledemo.processes.input_devices.policy import PolicyDevice, RigMismatch
from teledemo.processes.input_devices.scripted import ScriptedOperator
from teledemo.processes.input_devices.spacemouse import SpacemouseDevice
from teledemo.processes.input_devices.terminal import TerminalDevice
from teledemo.schemas import PolicyStep, topics

DEVICES = {
    "keyboard": KeyboardDevice,
    "terminal": TerminalDevice,
    "gamepad": GamepadDevice,
    "spacemouse": SpacemouseDevice,
    "leader": LeaderDevice,
}


CONFIG_CLASS = InputConfig


def run_device(node: Node, dev: InputDevice, name: str, rate_hz: float) -> None:
    """Publish the device's state on each report, and at least rate_hz times a second so
    that consumers can tell a live device from a dead one. A device with report_to() is
    published from its own reader thread: a report then waits for no wake-up of this
    loop, which sends the keepalives and the device coming or going."""
    topic = topics.input_topic(name)
    period = 1.0 / rate_hz
    lock = threading.Lock()  # the reader's thread and this loop share the publisher
    next_keepalive = time.monotonic()

    def publish() -> None:
        nonlocal next_keepalive
        with lock:
            node.pm.send(topic, dev.read())
            next_keepalive = time.monotonic() + period

    node.pm.declare(topic)
    report_to = getattr(dev, "report_to", None)
    node.ready()
    if report_to is not None:
        report_to(publish)
    try:
        while node.running:
            fired = dev.wait(max(0.0, next_keepalive - time.monotonic()))
            # Each new reading goes out at once; with none for a period, the last one
            # again, so the rate never falls below rate_hz (a device reporting at that
            # rate sends no copies).
            if fired or time.monotonic() >= next_keepalive:
                publish()
            if dev.quit:
                node.log.info("quit key pressed")
                break
            node.heartbeat()
    finally:
        if report_to is not None:
            report_to(None)  # before the bus closes


def policy_device(node: Node, cfg: InputConfig) -> InputDevice:
    """The policy device: its checkpoint loaded (torch and LeRobot imported only now)."""

    def publish_step(step: PolicyStep) -> None:
        node.pm.send(topics.POLICY_STEP, step)

    where = cfg.policy.path or f"{cfg.policy.server} on {cfg.policy.endpoint} (policy server)"
    node.log.info("loading policy %s", where)
    return PolicyDevice(cfg.policy, node.bus, node.launch.rig.task, publish_step)


def main(argv: list[str] | None = None) -> None:
    node, cfg = node_lib.start("input", InputConfig, argv)
    with node:
        if cfg.device == "scripted":
            ScriptedOperator(node, cfg.scripted, cfg.rate_hz).run()
            return
        try:
            if cfg.device == "phone":  # its samples come over the bus, from the web process
                dev = PhoneDevice(cfg.phone, node.bus)
            elif cfg.device == "policy":  # its observations come over the bus
                dev = policy_device(node, cfg)
            else:
                dev = DEVICES[cfg.device](getattr(cfg, cfg.device))
        except ConfigError as exc:  # the leader's LeRobot keys, or its calibration file
            node.log.error("%s: %s", node.launch.path, exc)
            raise SystemExit(2) from None
        except (RuntimeError, PolicyError, RigMismatch, LeRobotMissing) as exc:
            node.log.error("%s", exc)
            raise SystemExit(1 if isinstance(exc, RuntimeError) else 2) from None
        node.log.info("%s ready", cfg.device)
        try:
            run_device(node, dev, cfg.device, cfg.rate_hz)
        finally:
            dev.close()


if __name__ == "__main__":
    main()
