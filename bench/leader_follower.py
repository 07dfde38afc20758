"""teledemo bench leader-follower: leader read to follower goal write, on emulated SO-101 arms.

teledemo's half runs the leader-follower rig (rigs/so101_leader.yaml: the leader input
process, the joint-target mapper, the lerobot_robot driver, the logger) on the emulated arms
with two OpenCV cameras (640x480 at 30 Hz from a video file) and records an episode while it
measures.

Two emulated SO-101 arms (`teledemo.common.servo_emulator`, each served from a process of its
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
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from teledemo.bench.harness import BenchError, percentiles
from teledemo.common.servo_emulator import SO101_CALIBRATION, ArmProcess, write_lerobot_calibration
from teledemo.common.subcommands import add_rig_arguments

LEADER_SCRIPT = "sweep"  # some joint always moving: every read differs from the last
FOLLOWER_ID, LEADER_ID = "bench_follower", "bench_leader"
TOLERANCE_TICKS = 1
"""How far a goal may be from the leader's read it came from: LeRobot's round trip through
its normalised units truncates, so a goal can be one tick under the read."""
MAX_LATENCY_NS = 500_000_000
"""A goal matching no leader read in the half second before it is counted as unmatched."""


RIG = Path(__file__).resolve().parent.parent / "rigs" / "so101_leader.yaml"
CAMERAS = ("front", "wrist")
ENGAGE_TIMEOUT_S = 60.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_rig_arguments(p, positional=True, default=str(RIG))
    p.add_argument("--rate", type=float, default=100.0, help="control rate, Hz (default 100)")
    p.add_argument(
        "--duration", type=float, default=10.0, help="seconds each loop runs (default 10)"
    )
    p.add_argument(
        "--data", help="where ports, calibration and the episode go (default: a temporary folder)"
    )
    p.add_argument("--no-baseline", action="store_true", help="skip LeRobot's own loop")
    p.add_argument("--no-rig", action="store_true", help="skip teledemo's rig (the baseline only)")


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
    leader_port: Path,
    follower_port: Path,
    rate_hz: float,
    duration_s: float,
    follower_dir: Path,
    leader_dir: Path,
) -> tuple[dict, int, int]:
    """LeRobot's own teleoperation loop for `duration_s`: (its timings, start_ns, end_ns)."""
    from lerobot.robots.so_follower import SO101Follower, SO101FollowerConfig
    from lerobot.teleoperators.so_leader import SO101Leader, SO101LeaderConfig
    from lerobot.utils.robot_utils import precise_sleep

    robot = SO101Follower(
        SO101FollowerConfig(port=str(follower_port), id=FOLLOWER_ID, calibration_dir=follower_dir)
    )
    teleop = SO101Leader(
        SO101LeaderConfig(port=str(leader_port), id=LEADER_ID, calibration_dir=leader_dir)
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


def write_video(path: Path, width: int = 640, height: int = 480) -> None:
    """A second of 30 fps MJPG video, changing every frame, for the rig's OpenCV cameras."""
    import cv2
    import numpy as np

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (width, height))
    for i in range(30):
        frame = np.full((height, width, 3), i * 8, np.uint8)
        cv2.putText(frame, str(i), (40, 240), cv2.FONT_HERSHEY_SIMPLEX, 4, (255, 255, 255), 8)
        writer.write(frame)
    writer.release()


def wait_engaged(leader: ArmProcess, follower: ArmProcess, launch, timeout_s: float) -> None:
    """Until the follower's goals carry the leader's reads (the mapper has engaged and the
    driver follows): nine in ten goal writes of the last second matched."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if launch.poll() is not None:
            raise BenchError(f"the rig stopped (exit {launch.returncode}) before it engaged", 1)
        now = time.monotonic_ns()
        writes = [(t, g) for t, g in follower.goal_writes if t > now - 1_000_000_000]
        if len(writes) >= 20:
            matched, unmatched = match_latencies(leader.position_reads, writes)
            if len(matched) >= 9 * unmatched:
                return
        time.sleep(0.2)
    raise BenchError(f"the follower did not follow the leader within {timeout_s:g} s", code=1)


def teledemo_rig(
    args: argparse.Namespace,
    leader: ArmProcess,
    follower: ArmProcess,
    calibration_root: Path,
    data: Path,
) -> tuple[dict, int, int]:
    """The leader-follower rig under `teledemo launch`, two cameras, one episode recorded over
    the measured window: (what the rig saw, start_ns, end_ns)."""
    from teledemo.common.config import load_launch
    from teledemo.common.episode_client import EpisodeClient
    from teledemo.common.node import open_bus

    video = data / "camera.avi"
    write_video(video)
    cameras = ", ".join(
        f"{{name: {name}, source: '{video}', width: 640, height: 480, rate_hz: 30, loop: true}}"
        for name in CAMERAS
    )
    prefix = f"teledemo/bench_leader_follower_{os.getpid()}"
    sets = [
        f"rig.prefix={prefix}",
        f"lerobot_robot.port={follower.path}",
        f"lerobot_robot.id={FOLLOWER_ID}",
        f"lerobot_robot.rate_hz={args.rate:g}",
        f"input.leader.port={leader.path}",
        f"input.leader.id={LEADER_ID}",
        f"input.leader.rate_hz={args.rate:g}",
        f"camera_front.cameras=[{cameras}]",
        *args.set,
    ]
    env = {**os.environ, "HF_LEROBOT_CALIBRATION": str(calibration_root)}
    episodes = data / "episodes"
    launch = subprocess.Popen(
        [sys.executable, "-m", "teledemo.tools.cli", "launch", args.config, "--data", str(episodes)]
        + [a for s in sets for a in ("--set", s)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    bus = open_bus("bench", load_launch(args.config, sets))
    try:
        wait_engaged(leader, follower, launch, ENGAGE_TIMEOUT_S)
        client = EpisodeClient(bus)
        reply = client.request("start", timeout_s=10)
        if not reply.ok:
            raise BenchError(f"the rig did not start an episode: {reply}", code=1)
        start_ns = time.monotonic_ns()
        time.sleep(args.duration)
        end_ns = time.monotonic_ns()
        reply = client.request("stop", success=True, timeout_s=30)
        if not reply.ok:
            raise BenchError(f"the rig did not stop its episode: {reply}", code=1)
    finally:
        bus.close()
        launch.send_signal(signal.SIGINT)
        try:
            _, stderr = launch.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            launch.kill()
            _, stderr = launch.communicate()
    if launch.returncode not in (0, -signal.SIGINT):
        raise BenchError(f"teledemo launch exited {launch.returncode}:\n{stderr[-2000:]}", 1)
    recorded = sorted(episodes.glob("episode_*.mcap"))
    return {"episodes_recorded": len(recorded), "cameras": len(CAMERAS)}, start_ns, end_ns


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
    if args.no_baseline and args.no_rig:
        raise BenchError("--no-baseline and --no-rig leave nothing to measure")
    data = Path(args.data or tempfile.mkdtemp(prefix="teledemo-bench-leader-follower-"))
    data.mkdir(parents=True, exist_ok=True)
    calibration = data / "calibration"  # HF_LEROBOT_CALIBRATION's layout
    follower_dir = calibration / "robots" / "so_follower"
    leader_dir = calibration / "teleoperators" / "so_leader"
    write_lerobot_calibration(follower_dir / f"{FOLLOWER_ID}.json")
    write_lerobot_calibration(leader_dir / f"{LEADER_ID}.json")
    leader = ArmProcess(data / "leader", script=LEADER_SCRIPT, calibration=SO101_CALIBRATION)
    follower = ArmProcess(data / "follower", calibration=SO101_CALIBRATION)
    result: dict = {
        "rate_hz": args.rate,
        "duration_s": args.duration,
        "leader_script": LEADER_SCRIPT,
    }
    code = 0
    with leader, follower:
        if not args.no_rig:
            seen, start_ns, end_ns = teledemo_rig(args, leader, follower, calibration, data)
            ours = {**seen, **bus_figures(leader, follower, start_ns, end_ns)}
            result["teledemo"] = ours
            report(f"teledemo rig ({len(CAMERAS)} cameras recording)", ours)
            p99 = ours["latency"].get("p99_ms")
            result["goal_p99_within_5_ms"] = p99 is not None and p99 <= 5.0
            if p99 is None:
                code = 1
        if not args.no_baseline:
            timings, start_ns, end_ns = lerobot_loop(
                leader.path, follower.path, args.rate, args.duration, follower_dir, leader_dir
            )  # fmt: skip
            baseline = {**timings, **bus_figures(leader, follower, start_ns, end_ns)}
            result["baseline_lerobot_loop"] = baseline
            work = baseline["work"]
            print(
                f"baseline, LeRobot's loop at {args.rate:g} Hz: {baseline['loop_rate_hz']:.1f} Hz "
                f"achieved, its work (leader read + send + follower read) p50 {work['p50_ms']:.2f} "
                f"ms, p99 {work['p99_ms']:.2f} ms; {baseline['late_ticks']} of "
                f"{baseline['iterations']} ticks over the period"
            )
            report("baseline", baseline)
            if baseline["latency"].get("n", 0) == 0:
                code = 1
    return code, result
