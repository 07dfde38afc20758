"""How the emulated hand moves a leader arm: still, a wave, a sweep."""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping

from teledemo.common.servo_emulator.arm import EmulatedArm
from teledemo.common.servo_emulator.calibration import SO101_CALIBRATION, ServoCalibration
from teledemo.common.servo_emulator.servo import HandTrajectory


def _centre_and_span(cal: ServoCalibration) -> tuple[float, float]:
    return (cal.range_min + cal.range_max) / 2, cal.range_max - cal.range_min


def still_script(calibration: Mapping[int, ServoCalibration]) -> dict[int, HandTrajectory]:
    """Hands that hold every joint in the middle of its range."""
    hands = {}
    for servo_id, cal in calibration.items():
        centre, _ = _centre_and_span(cal)
        hands[servo_id] = lambda t, e=centre + cal.homing_offset: e
    return hands


def wave_script(calibration: Mapping[int, ServoCalibration]) -> dict[int, HandTrajectory]:
    """Hands that swing each joint from the middle of its range, a sine of a quarter of the
    range (at most 600 ticks, about 53°) with a period of 3 s + 0.5 s per servo id: smooth,
    at most about 1300 ticks/s, like an operator moving the leader steadily."""
    hands = {}
    for servo_id, cal in calibration.items():
        centre, span = _centre_and_span(cal)
        amplitude = min(span / 4, 600.0)
        omega = 2 * math.pi / (3.0 + 0.5 * servo_id)
        base = centre + cal.homing_offset
        hands[servo_id] = lambda t, b=base, a=amplitude, w=omega: b + a * math.sin(w * t)
    return hands


def sweep_script(calibration: Mapping[int, ServoCalibration]) -> dict[int, HandTrajectory]:
    """Hands that sweep each joint back and forth at a constant 400 ticks/s over a quarter of
    its range (at most 600 ticks), each joint a fraction of a sweep behind the one before:
    some joint is always moving, so every read of the arm differs from the one 10 ms earlier
    (what `bench leader-follower` needs to tell which read a follower goal came from)."""
    hands = {}
    for servo_id, cal in calibration.items():
        centre, span = _centre_and_span(cal)
        amplitude = min(span / 4, 600.0)
        period = 4 * amplitude / 400.0
        phase = period * (servo_id - 1) / (2 * len(calibration))
        base = centre + cal.homing_offset

        def hand(t: float, b=base, a=amplitude, p=period, f=phase) -> float:
            x = ((t + f) / p) % 1.0  # triangle: centre, up to +a, down to -a, back
            return b + a * (4 * x if x < 0.25 else 2 - 4 * x if x < 0.75 else 4 * x - 4)

        hands[servo_id] = hand
    return hands


SCRIPTS: dict[str, Callable[[Mapping[int, ServoCalibration]], dict[int, HandTrajectory]]] = {
    "wave": wave_script,
    "sweep": sweep_script,
    "still": still_script,
}
"""Named human trajectories for a leader arm, built from its calibration."""


def leader_arm(
    path: str | os.PathLike,
    script: str = "wave",
    calibration: Mapping[int, ServoCalibration] = SO101_CALIBRATION,
    **kwargs,
) -> EmulatedArm:
    """An SO-101 leader: torque off, its joints moved by the named script."""
    if script not in SCRIPTS:
        raise ValueError(f"unknown leader script {script!r}: one of {', '.join(SCRIPTS)}")
    return EmulatedArm(path, calibration=calibration, hands=SCRIPTS[script](calibration), **kwargs)
