"""How the emulated hand moves a leader arm: still, a wave, a sweep, a step."""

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


STEP_PERIOD_S = 0.5
"""The step script jumps to its other pose every STEP_PERIOD_S seconds, on average."""
STEP_SPREAD_S = 0.1
"""How far after its half-second mark each step falls: steps exactly STEP_PERIOD_S apart
would meet a loop at 30 or 100 Hz (whose period divides 0.5 s) at the same point of its
period every time, and time that one point. Spread over 0.1 s by the golden ratio, step k
at k * STEP_PERIOD_S + STEP_SPREAD_S * frac(k * 0.618...), they fall evenly over every
phase of any loop at 10 Hz or faster."""
STEP_TICKS = 16
"""How far each joint jumps (about 1.4 degrees; 1.2 % of the gripper's range): within one
100 Hz tick of a follower limited to 180 degrees/s, so a step reaches the follower whole in
its first goal, and what a bench times is the latency, not a speed limit."""
_GOLDEN = (math.sqrt(5) - 1) / 2


def step_time_s(k: int) -> float:
    """When the step script makes its k-th step (k >= 1), in seconds since the arm started."""
    return k * STEP_PERIOD_S + STEP_SPREAD_S * ((k * _GOLDEN) % 1.0)


def step_times_s(start_s: float, end_s: float) -> list[float]:
    """When the step script jumps, in seconds since the arm started, within [start_s, end_s]."""
    first = max(1, math.floor(start_s / STEP_PERIOD_S))
    last = math.floor(end_s / STEP_PERIOD_S)
    return [t for k in range(first, last + 1) if start_s <= (t := step_time_s(k)) <= end_s]


def steps_made(t: float) -> int:
    """How many steps the step script has made by `t` seconds since the arm started."""
    k = math.floor(t / STEP_PERIOD_S)
    return k if k >= 1 and t >= step_time_s(k) else max(k - 1, 0)


def step_script(calibration: Mapping[int, ServoCalibration]) -> dict[int, HandTrajectory]:
    """Hands that hold every joint still in the middle of its range, then jump it
    STEP_TICKS up at a step and back down at the next, a step about every STEP_PERIOD_S
    (`step_time_s`): a step input, so that a bench can time from the very moment the
    leader's present position changes to the follower goal that carries the new pose."""
    hands = {}
    for servo_id, cal in calibration.items():
        centre, _ = _centre_and_span(cal)
        low = centre + cal.homing_offset

        def hand(t: float, low=low) -> float:
            return low + STEP_TICKS * (steps_made(t) % 2)

        hands[servo_id] = hand
    return hands


SCRIPTS: dict[str, Callable[[Mapping[int, ServoCalibration]], dict[int, HandTrajectory]]] = {
    "wave": wave_script,
    "sweep": sweep_script,
    "still": still_script,
    "step": step_script,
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
