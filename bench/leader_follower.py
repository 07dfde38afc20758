"""teledemo bench leader-follower: leader read to follower goal write, on emulated SO-101 arms.

Two emulated SO-101 arms (`teledemo.tools.servo_emulator`, each served from a process of its
own): a leader whose joints a scripted hand sweeps, a follower. The latency is measured by
the emulators themselves: when the leader's bus answered a Present_Position read with the
values v, and when the follower's bus received the goal write carrying v (the same ticks,
within the one tick LeRobot's normalise/unnormalise round trip can take off). The control
rate is the rate of goal writes on the follower's bus.

The baseline is LeRobot's own loop, as `lerobot-record` runs it, over the same emulated arms
in this process: read the leader (`get_action`), send the action (`send_action`), read the
follower (`get_observation`), then `precise_sleep` to the period. Every step waits on the one
before: the loop is bound to its one period. Goal for teledemo's rig: p99 at most 5 ms at
100 Hz.
"""

from __future__ import annotations

import argparse
import bisect
import tempfile
import time
from pathlib import Path

from teledemo.bench.common import BenchError, percentiles
from teledemo.tools.servo_emulator import SO101_CALIBRATION, ArmProcess, write_lerobot_calibration

LEADER_SCRIPT = "sweep"  # some joint always moving: every read differs from the last
FOLLOWER_ID, LEADER_ID = "bench_follower", "bench_leader"
TOLERANCE_TICKS = 1
"""How far a goal may be from the leader's read it came from: LeRobot's round trip through
its normalised units truncates, so a goal can be one tick under the read."""
MAX_LATENCY_NS = 500_000_000
"""A goal matching no leader read in the half second before it is counted as unmatched."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rate", type=float, default=100.0, help="control rate, Hz (default 100)")
    p.add_argument(
        "--duration", type=float, default=10.0, help="seconds each loop runs (default 10)"
    )
    p.add_argument("--data", help="where ports and calibration go (default: a temporary folder)")


def match_latencies(
    reads: list[tuple[int, dict[int, int]]],
    writes: list[tuple[int, dict[int, int]]],
    tolerance: int = TOLERANCE_TICKS,
) -> tuple[list[int], int]:
    """For each goal write, the nanoseconds since the latest leader answer before it whose
    values it carries (every joint within `tolerance` ticks); and how many writes matched
    no answer in the MAX_LATENCY_NS before them. reads and writes: (stamp_ns, {id: ticks})."""
    stamps = [t for t, _ in reads]
    latencies, unmatched = [], 0
    for t_write, goals in writes:
        k = bisect.bisect_right(stamps, t_write) - 1
        while k >= 0 and t_write - stamps[k] <= MAX_LATENCY_NS:
            values = reads[k][1]
            if goals.keys() <= values.keys() and all(
                abs(goal - values[i]) <= tolerance for i, goal in goals.items()
            ):
                latencies.append(t_write - stamps[k])
                break
            k -= 1
        else:
            unmatched += 1
    return latencies, unmatched


def write_rates(writes: list[tuple[int, dict[int, int]]], start_ns: int, end_ns: int) -> dict:
    """The control rate seen on the follower's bus: goal writes per second over the window,
    and the gaps between them."""
    stamps = [t for t, _ in writes if start_ns <= t <= end_ns]
    gaps = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
    seconds = (end_ns - start_ns) / 1e9
    return {
        "goal_writes": len(stamps),
        "rate_hz": round(len(stamps) / seconds, 2) if seconds > 0 else 0.0,
        "gap": percentiles(gaps),
    }


def bus_figures(leader: ArmProcess, follower: ArmProcess, start_ns: int, end_ns: int) -> dict:
    """Latency and rate over [start_ns, end_ns], from the two emulators' logs."""
    writes = [(t, g) for t, g in follower.goal_writes if start_ns <= t <= end_ns]
    latencies, unmatched = match_latencies(leader.position_reads, writes)
    return {
        "latency": percentiles(latencies),
        "unmatched_goal_writes": unmatched,
        **write_rates(writes, start_ns, end_ns),
    }


def lerobot_loop(
    leader_port: Path, follower_port: Path, calibration: Path, rate_hz: float, duration_s: float
) -> tuple[dict, int, int]:
    """LeRobot's own teleoperation loop for `duration_s`: (its timings, start_ns, end_ns)."""
    from lerobot.robots.so_follower import SO101Follower, SO101FollowerConfig
    from lerobot.teleoperators.so_leader import SO101Leader, SO101LeaderConfig
    from lerobot.utils.robot_utils import precise_sleep

    robot = SO101Follower(
        SO101FollowerConfig(
            port=str(follower_port), id=FOLLOWER_ID, calibration_dir=calibration / "follower"
        )
    )
    teleop = SO101Leader(
        SO101LeaderConfig(
            port=str(leader_port), id=LEADER_ID, calibration_dir=calibration / "leader"
        )
    )
    robot.connect(calibrate=False)
    teleop.connect(calibrate=False)
    period = 1.0 / rate_hz
    work_ns, period_ns = [], []
    try:
        start_ns = time.monotonic_ns()
        last = start_ns
        while time.monotonic_ns() - start_ns < duration_s * 1e9:
            t0 = time.perf_counter()
            action = teleop.get_action()
            robot.send_action(action)
            robot.get_observation()
            work = time.perf_counter() - t0
            precise_sleep(max(period - work, 0.0))
            now = time.monotonic_ns()
            work_ns.append(int(work * 1e9))
            period_ns.append(now - last)
            last = now
        end_ns = time.monotonic_ns()
    finally:
        robot.disconnect()
        teleop.disconnect()
    late = sum(1 for w in work_ns if w > period * 1e9)
    return (
        {
            "iterations": len(work_ns),
            "loop_rate_hz": round(len(work_ns) / ((end_ns - start_ns) / 1e9), 2),
            "work": percentiles(work_ns),
            "period": percentiles(period_ns[1:]),
            "late_ticks": late,
        },
        start_ns,
        end_ns,
    )


def report(name: str, figures: dict) -> None:
    lat = figures["latency"]
    gap = figures["gap"]
    if lat.get("n"):
        print(
            f"{name}: leader read -> follower goal write p50 {lat['p50_ms']:.2f} ms, "
            f"p99 {lat['p99_ms']:.2f} ms, max {lat['max_ms']:.2f} ms over {lat['n']} goals "
            f"({figures['unmatched_goal_writes']} unmatched)"
        )
    else:
        print(f"{name}: no goal write matched a leader read")
    if gap.get("n"):
        print(
            f"{name}: {figures['rate_hz']:.1f} goal writes/s, gap p99 {gap['p99_ms']:.2f} ms, "
            f"max {gap['max_ms']:.2f} ms"
        )


def run(args: argparse.Namespace) -> tuple[int, dict]:
    if args.rate <= 0 or args.duration <= 0:
        raise BenchError("--rate and --duration must be positive")
    data = Path(args.data or tempfile.mkdtemp(prefix="teledemo-bench-leader-follower-"))
    data.mkdir(parents=True, exist_ok=True)
    calibration = data / "calibration"
    write_lerobot_calibration(calibration / "follower" / f"{FOLLOWER_ID}.json")
    write_lerobot_calibration(calibration / "leader" / f"{LEADER_ID}.json")
    leader = ArmProcess(data / "leader", script=LEADER_SCRIPT, calibration=SO101_CALIBRATION)
    follower = ArmProcess(data / "follower", calibration=SO101_CALIBRATION)
    result: dict = {
        "rate_hz": args.rate,
        "duration_s": args.duration,
        "leader_script": LEADER_SCRIPT,
    }
    with leader, follower:
        timings, start_ns, end_ns = lerobot_loop(
            leader.path, follower.path, calibration, args.rate, args.duration
        )
        baseline = {**timings, **bus_figures(leader, follower, start_ns, end_ns)}
    result["baseline_lerobot_loop"] = baseline
    work = baseline["work"]
    print(
        f"baseline, LeRobot's loop at {args.rate:g} Hz: {baseline['loop_rate_hz']:.1f} Hz "
        f"achieved, its work (leader read + send + follower read) p50 {work['p50_ms']:.2f} ms, "
        f"p99 {work['p99_ms']:.2f} ms; {baseline['late_ticks']} of {baseline['iterations']} "
        f"ticks over the period"
    )
    report("baseline", baseline)
    if baseline["latency"].get("n", 0) == 0:
        raise BenchError("the baseline produced no goal write that matched a leader read", code=1)
    return 0, result
