"""`bench leader-follower`'s step input and how it times a step, without processes: the
emulated leader's `step` script over the wire protocol, and the matching of steps to the
follower goals that carry them."""

from __future__ import annotations

import argparse
import struct

from teledemo.common.servo_emulator import (
    SCRIPTS,
    SO101_CALIBRATION,
    STEP_PERIOD_S,
    STEP_SPREAD_S,
    STEP_TICKS,
    SYNC_READ,
    instruction_packet,
    leader_arm,
    step_time_s,
    step_times_s,
)

MS = 1_000_000


def read_positions(arm, at_s: float) -> dict[int, int]:
    """Present_Position of every servo, by a Sync Read `at_s` after the arm started."""
    ids = sorted(arm.servos)
    packet = instruction_packet(0xFE, SYNC_READ, bytes([56, 2, *ids]))
    replies = arm.handle(packet, now_ns=arm.started_ns + int(at_s * 1e9))
    return {reply[2]: struct.unpack_from("<H", reply, 5)[0] for reply in replies}


def test_step_script_jumps_between_two_poses_about_every_half_second():
    arm = leader_arm("/nonexistent/bus", script="step", calibration=SO101_CALIBRATION)
    first, second, third = step_time_s(1), step_time_s(2), step_time_s(3)
    low = read_positions(arm, 0.01)
    assert len(low) == 6
    assert read_positions(arm, first - 0.001) == low  # still until the step
    high = read_positions(arm, first + 0.001)
    assert {i: high[i] - low[i] for i in low} == {i: STEP_TICKS for i in low}
    assert read_positions(arm, second - 0.001) == high
    assert read_positions(arm, second + 0.001) == low  # and back
    assert read_positions(arm, third + 0.001) == high
    gaps = [step_time_s(k + 1) - step_time_s(k) for k in range(1, 100)]
    assert STEP_PERIOD_S - STEP_SPREAD_S < min(gaps) and max(gaps) < STEP_PERIOD_S + STEP_SPREAD_S


def test_steps_fall_at_every_phase_of_a_30_and_a_100_hz_loop():
    """Steps exactly 0.5 s apart would meet these loops at one point of their period."""
    for period in (1 / 30, 1 / 100):
        phases = sorted((step_time_s(k) % period) / period for k in range(1, 41))
        widest = max(b - a for a, b in zip([0.0, *phases], [*phases, 1.0], strict=True))
        assert widest < 0.15, period


def test_step_script_is_one_of_the_named_scripts():
    from teledemo.tools.emulate_arm import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert "step" in SCRIPTS
    assert parser.parse_args(["--script", "step"]).script == "step"


def test_step_times_are_the_jumps_within_a_window():
    assert step_times_s(0.0, 1.6) == [step_time_s(1), step_time_s(2), step_time_s(3)]
    assert step_times_s(step_time_s(2), step_time_s(4)) == [step_time_s(k) for k in (2, 3, 4)]
    assert step_times_s(step_time_s(1) + 0.01, step_time_s(2) - 0.01) == []


def test_step_latency_is_from_the_step_to_the_first_goal_carrying_the_new_pose():
    from teledemo.bench.leader_follower import step_latencies

    old, new = {1: 100, 2: 500}, {1: 116, 2: 516}
    reads = [
        (5 * MS, old),
        (12 * MS, old),  # asked for before the step at 10 ms, answered after it
        (25 * MS, new),
        (505 * MS, new),
        (515 * MS, old),  # the step back at 510 ms
    ]
    writes = [
        (16 * MS, old),  # the old pose, after the step: not it yet
        (27 * MS, {1: 115, 2: 516}),  # the new pose, one tick off from LeRobot's rounding
        (37 * MS, new),  # the same pose again: the first one counts
        (520 * MS, {1: 108, 2: 508}),  # half way back: no goal carried the step at 510 ms
    ]
    steps = [10 * MS, 510 * MS]
    assert step_latencies(steps, reads, writes) == ([17 * MS], 1)
