"""teledemo bench leader-follower: a leader's step to the follower's goal write, on emulated
SO-101 arms, against LeRobot's own loops over the same arms.

Two emulated SO-101 arms (`teledemo.common.servo_emulator`, each served from a process of
its own, as LeRobot's real Feetech bus code talks to them over a pty): a leader whose
scripted hand steps every joint between two poses about every 0.5 s (the `step` script;
each step falls in the 0.1 s after its half-second mark, so that steps meet a loop at every
phase of its period), and a follower. The emulators log every Present_Position answer and
every goal write, stamped on the clock the bench reads, so the headline latency is taken
on the buses themselves: from the step (the moment the leader's present position changes)
to the follower's first goal write that carries the new pose (every joint within the one
tick LeRobot's normalise/unnormalise round trip can take off).

Two headlines, each interleaved with its baseline run after run (A, B, A, B, ... over
--blocks; the ratio is of the medians of each run's p99):

1. at --fps (30) with two cameras recording: teledemo's leader-follower rig
   (rigs/so101_leader.yaml: the leader input process, the joint-target mapper, the
   lerobot_robot driver, the logger, two OpenCV cameras reading a 640x480 video file at
   30 fps) at --fps, recording an episode; against LeRobot's own `record_loop` of
   lerobot-record, called as lerobot-record calls it (default processors, a dataset made
   with lerobot-record's defaults: videos, 4 image-writer threads per camera), with two
   LeRobot OpenCVCameras on the same frames at 30 fps (bench/paced_camera.py: LeRobot's
   OpenCVCamera cannot play a file as a camera, so each reads a pipe fed at a camera's
   pace). Goal: ratio at most 0.6.
2. at --rate (100): the rig, its cameras recording as before, against LeRobot's bare
   teleoperation loop (read the leader, send to the follower, read the follower, sleep to
   the period), no cameras. Goal: ratio at most 1.5.

Below the headlines, the figures this bench gave before them, from one more run of the
rig at --rate and one of the bare loop with the leader sweeping (some joint always moving,
so that every goal write can be traced to the read it carries): the time from each leader
read to the goal write that carries it, and the control rate (goal writes per second on
the follower's bus, and the gaps between them). With the leader stepping, the rig writes
a goal only when it changes, LeRobot's loops every tick.
"""

from __future__ import annotations

import argparse
import bisect
import importlib.util
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from importlib.metadata import version
from pathlib import Path

from teledemo.bench.harness import BenchError, Headline, interleaved, percentiles
from teledemo.common.servo_emulator import (
    SO101_CALIBRATION,
    STEP_PERIOD_S,
    STEP_TICKS,
    ArmProcess,
    step_times_s,
    write_lerobot_calibration,
)
from teledemo.common.subcommands import add_rig_arguments

LEADER_SCRIPT = "step"
SWEEP_SCRIPT = "sweep"
"""The leader of the secondary figures: some joint always moving, so every read differs
from the last and every goal write can be traced to the one read it carries."""
FOLLOWER_ID, LEADER_ID = "bench_follower", "bench_leader"
TOLERANCE_TICKS = 1
"""How far a goal may be from the leader's read it came from: LeRobot's round trip through
its normalised units truncates, so a goal can be one tick under the read."""
MAX_LATENCY_NS = 500_000_000
"""A goal matching no leader read in the half second before it is counted as unmatched; a
step no goal carried within the half second after it (the next step) is counted as missed."""
STEP_PERIOD_NS = round(STEP_PERIOD_S * 1e9)

RIG = Path(__file__).resolve().parent.parent / "rigs" / "so101_leader.yaml"
CAMERAS = ("front", "wrist")
CAMERA_SHAPE = (480, 640, 3)
ENGAGE_TIMEOUT_S = 60.0
LEROBOT_HINT = (
    "LeRobot is not installed in this interpreter: `pip install -e '.[lerobot]'` installs it "
    "(0.4.4 on Python 3.11, 0.7.1 on Python 3.12; `make test-deps` makes both venvs)"
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_rig_arguments(p, positional=True, default=str(RIG))
    p.add_argument(
        "--rate",
        type=float,
        default=100.0,
        help="control rate of the rig against LeRobot's bare loop, Hz (default 100)",
    )
    p.add_argument(
        "--fps",
        type=int,
        default=30,
        help="rate of the rig against lerobot-record's loop, both recording (default 30)",
    )
    p.add_argument("--duration", type=float, default=10.0, help="seconds each run (default 10)")
    p.add_argument(
        "--blocks",
        type=int,
        default=3,
        help="runs of each, interleaved with its baseline (default 3)",
    )
    p.add_argument(
        "--data", help="where ports, calibration and the episodes go (default: a temporary folder)"
    )
    p.add_argument("--no-baseline", action="store_true", help="skip LeRobot's own loops")
    p.add_argument("--no-rig", action="store_true", help="skip teledemo's rig (the baselines only)")


# -- matching the two buses' logs -----------------------------------------------------------

Log = list[tuple[int, dict[int, int]]]
"""An emulator's log: (time.monotonic_ns(), {servo id: ticks}), in time order."""


def carries(goals: dict[int, int], values: dict[int, int], tolerance: int) -> bool:
    """Whether a goal write carries these values: every joint within `tolerance` ticks."""
    return goals.keys() <= values.keys() and all(
        abs(goal - values[i]) <= tolerance for i, goal in goals.items()
    )


def match_latencies(
    reads: Log, writes: Log, tolerance: int = TOLERANCE_TICKS
) -> tuple[list[int], int]:
    """For each goal write, the nanoseconds since the latest leader answer before it whose
    values it carries (every joint within `tolerance` ticks); and how many writes matched
    no answer in the MAX_LATENCY_NS before them."""
    stamps = [t for t, _ in reads]
    latencies, unmatched = [], 0
    for t_write, goals in writes:
        k = bisect.bisect_right(stamps, t_write) - 1
        while k >= 0 and t_write - stamps[k] <= MAX_LATENCY_NS:
            if carries(goals, reads[k][1], tolerance):
                latencies.append(t_write - stamps[k])
                break
            k -= 1
        else:
            unmatched += 1
    return latencies, unmatched


def step_latencies(
    steps_ns: list[int], reads: Log, writes: Log, tolerance: int = TOLERANCE_TICKS
) -> tuple[list[int], int]:
    """For each step of the leader (when its present position changed), the nanoseconds to
    the first goal write after it that carries the new pose; and how many steps no write
    carried within MAX_LATENCY_NS. The new pose is the first leader answer after the step
    that differs from the last one before it (an answer to a request that came before the
    step still carries the old pose)."""
    read_stamps = [t for t, _ in reads]
    write_stamps = [t for t, _ in writes]
    latencies, missed = [], 0
    for step in steps_ns:
        k = bisect.bisect_left(read_stamps, step)
        before = reads[k - 1][1] if k > 0 else None
        new = next((v for _, v in reads[k:] if v != before), None)
        first = bisect.bisect_left(write_stamps, step)
        last = bisect.bisect_right(write_stamps, step + MAX_LATENCY_NS)
        carried = [t for t, goals in writes[first:last] if new and carries(goals, new, tolerance)]
        if carried:
            latencies.append(carried[0] - step)
        else:
            missed += 1
    return latencies, missed


Window = tuple[int, int]
"""A run's measured span, (start_ns, end_ns) on time.monotonic_ns()."""


def within(log: Log, windows: list[Window]) -> Log:
    return [(t, v) for t, v in log if any(a <= t <= b for a, b in windows)]


def write_rates(writes: Log, windows: list[Window]) -> dict:
    """The control rate seen on the follower's bus: goal writes per second over the
    windows, and the gaps between writes within each."""
    seconds = sum(b - a for a, b in windows) / 1e9
    gaps, count = [], 0
    for a, b in windows:
        stamps = [t for t, _ in writes if a <= t <= b]
        count += len(stamps)
        gaps += [y - x for x, y in zip(stamps, stamps[1:], strict=False)]
    return {
        "goal_writes": count,
        "rate_hz": round(count / seconds, 2) if seconds > 0 else 0.0,
        "gap": percentiles(gaps),
    }


def bus_figures(reads: Log, writes: Log, windows: list[Window]) -> dict:
    """Read-to-write latency and the control rate over the windows, from the emulators' logs."""
    latencies, unmatched = match_latencies(reads, within(writes, windows))
    return {
        "latency": percentiles(latencies),
        "unmatched_goal_writes": unmatched,
        **write_rates(writes, windows),
    }


def steps_in(leader: ArmProcess, window: Window) -> list[int]:
    """The leader's steps within a run, each with the period after it to reach the follower."""
    start_s = (window[0] - leader.started_ns) / 1e9
    end_s = (window[1] - leader.started_ns) / 1e9 - STEP_PERIOD_S
    return [leader.started_ns + round(t * 1e9) for t in step_times_s(start_s, end_s)]


# -- the runs ------------------------------------------------------------------------------


def write_video(path: Path, width: int = 640, height: int = 480) -> None:
    """A second of 30 fps MJPG video, changing every frame, for the cameras."""
    import cv2
    import numpy as np

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (width, height))
    for i in range(30):
        frame = np.full((height, width, 3), i * 8, np.uint8)
        cv2.putText(frame, str(i), (40, 240), cv2.FONT_HERSHEY_SIMPLEX, 4, (255, 255, 255), 8)
        writer.write(frame)
    writer.release()


def following(leader: ArmProcess, follower: ArmProcess, stepping: bool) -> bool:
    """Whether the follower's goals carry the leader's pose now. A stepping leader: its
    last two steps reached the follower (a rig writes a goal only when it changes). A
    sweeping one: nine in ten goal writes of the last second carried a leader read."""
    now = time.monotonic_ns()
    if stepping:
        steps = steps_in(leader, (now - 4 * STEP_PERIOD_NS, now))
        carried, missed = step_latencies(steps, leader.position_reads, follower.goal_writes)
        return len(carried) >= 2 and not missed
    writes = [(t, g) for t, g in follower.goal_writes if t > now - 1_000_000_000]
    if len(writes) < 20:
        return False
    matched, unmatched = match_latencies(leader.position_reads, writes)
    return len(matched) >= 9 * unmatched


def wait_engaged(
    leader: ArmProcess, follower: ArmProcess, stepping: bool, launch, timeout_s: float
) -> None:
    """Until the follower follows the leader: the mapper has engaged and the driver writes
    what it sends."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if launch.poll() is not None:
            raise BenchError(f"the rig stopped (exit {launch.returncode}) before it engaged", 1)
        if following(leader, follower, stepping):
            return
        time.sleep(0.2)
    raise BenchError(f"the follower did not follow the leader within {timeout_s:g} s", code=1)


class Runs:
    """The bench's runs over one pair of emulated arms, each kind's measured windows kept
    for the figures: teledemo's rig at a rate, lerobot-record's loop, LeRobot's bare loop.
    With a `stepping` leader (the step script) each run is timed from the leader's steps;
    with a sweeping one, from each goal write back to the read it carries."""

    def __init__(
        self,
        args: argparse.Namespace,
        leader: ArmProcess,
        follower: ArmProcess,
        data: Path,
        stepping: bool,
    ):
        self.args, self.leader, self.follower = args, leader, follower
        self.stepping = stepping
        self.runs_dir = data / ("stepping" if stepping else "sweeping")
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self.calibration = data / "calibration"  # HF_LEROBOT_CALIBRATION's layout
        self.follower_dir = self.calibration / "robots" / "so_follower"
        self.leader_dir = self.calibration / "teleoperators" / "so_leader"
        write_lerobot_calibration(self.follower_dir / f"{FOLLOWER_ID}.json")
        write_lerobot_calibration(self.leader_dir / f"{LEADER_ID}.json")
        self.video = data / "camera.avi"
        write_video(self.video)
        self.windows: dict[str, list[Window]] = {}
        self.p99_ms: dict[str, list[float | None]] = {}
        self.steps: dict[str, list[int]] = {}
        self.missed: dict[str, int] = {}
        self.extra: dict[str, dict] = {}

    def measured(self, kind: str, window: Window) -> float | None:
        """Keep a run's window and step latencies; its step-to-goal p99 in ms (None with a
        sweeping leader)."""
        self.windows.setdefault(kind, []).append(window)
        if not self.stepping:
            return None
        latencies, missed = step_latencies(
            steps_in(self.leader, window), self.leader.position_reads, self.follower.goal_writes
        )
        self.steps.setdefault(kind, []).extend(latencies)
        self.missed[kind] = self.missed.get(kind, 0) + missed
        p99 = percentiles(latencies).get("p99_ms")
        self.p99_ms.setdefault(kind, []).append(p99)
        return p99

    def add(self, kind: str, key: str, value) -> None:
        """Add to a figure summed over the runs of a kind."""
        figures = self.extra.setdefault(kind, {})
        figures[key] = figures.get(key, 0) + value

    def rig(self, rate_hz: float) -> Callable[[], float | None]:
        kind = f"teledemo_{rate_hz:g}hz"

        def run() -> float | None:
            n = len(self.windows.get(kind, []))
            recorded, window = self.teledemo_rig(rate_hz, self.runs_dir / f"{kind}_{n}")
            self.add(kind, "episodes_recorded", recorded)
            self.extra[kind]["cameras"] = len(CAMERAS)
            return self.measured(kind, window)

        return run

    def teledemo_rig(self, rate_hz: float, data: Path) -> tuple[int, Window]:
        """The leader-follower rig under `teledemo launch` at `rate_hz`, two cameras, one
        episode recorded over the measured window: (episodes recorded, the window)."""
        from teledemo.common.config import load_launch
        from teledemo.common.episode_client import EpisodeClient
        from teledemo.common.node import open_bus

        args, leader, follower = self.args, self.leader, self.follower
        cameras = ", ".join(
            f"{{name: {name}, source: '{self.video}', width: 640, height: 480, rate_hz: 30, loop: true}}"
            for name in CAMERAS
        )
        prefix = f"teledemo/bench_leader_follower_{os.getpid()}"
        sets = [
            f"rig.prefix={prefix}",
            f"lerobot_robot.port={follower.path}",
            f"lerobot_robot.id={FOLLOWER_ID}",
            f"lerobot_robot.rate_hz={rate_hz:g}",
            f"mapper.rate_hz={rate_hz:g}",
            f"input.leader.port={leader.path}",
            f"input.leader.id={LEADER_ID}",
            f"input.leader.rate_hz={rate_hz:g}",
            f"camera_front.cameras=[{cameras}]",
            *args.set,
        ]
        env = {**os.environ, "HF_LEROBOT_CALIBRATION": str(self.calibration)}
        episodes = data / "episodes"
        launch = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "teledemo.tools.cli",
                "launch",
                args.config,
                "--data",
                str(episodes),
            ]
            + [a for s in sets for a in ("--set", s)],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        bus = open_bus("bench", load_launch(args.config, sets))
        try:
            wait_engaged(leader, follower, self.stepping, launch, ENGAGE_TIMEOUT_S)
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
        return len(sorted(episodes.glob("episode_*.mcap"))), (start_ns, end_ns)

    def lerobot_arms(self, cameras: dict | None = None):
        """LeRobot's SO-101 follower (with `cameras`, LeRobot camera configs by name) and
        leader on the emulated ports, connected. OpenCV cannot set the size or the rate of
        a pipe, which LeRobot's OpenCVCamera does when its config has them (and a robot's
        config must): each camera takes them from the stream instead, as it does for a
        config that leaves them out."""
        from lerobot.robots.so_follower import SO101Follower, SO101FollowerConfig
        from lerobot.teleoperators.so_leader import SO101Leader, SO101LeaderConfig

        robot = SO101Follower(
            SO101FollowerConfig(
                port=str(self.follower.path),
                id=FOLLOWER_ID,
                calibration_dir=self.follower_dir,
                cameras=cameras or {},
            )
        )
        teleop = SO101Leader(
            SO101LeaderConfig(
                port=str(self.leader.path), id=LEADER_ID, calibration_dir=self.leader_dir
            )
        )
        for camera in robot.cameras.values():
            camera.fps = camera.width = camera.height = None
        teleop.connect(calibrate=False)
        robot.connect(calibrate=False)
        return robot, teleop

    def bare_loop(self) -> float | None:
        """LeRobot's own teleoperation loop at --rate for --duration: read the leader
        (`get_action`), send the action (`send_action`), read the follower
        (`get_observation`), then `precise_sleep` to the period."""
        from lerobot.utils.robot_utils import precise_sleep

        kind = "baseline_lerobot_loop"
        robot, teleop = self.lerobot_arms()
        period = 1.0 / self.args.rate
        work_ns, period_ns = [], []
        try:
            start_ns = time.monotonic_ns()
            last = start_ns
            while time.monotonic_ns() - start_ns < self.args.duration * 1e9:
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
        timings = self.extra.setdefault(kind, {"work_ns": [], "period_ns": []})
        timings["work_ns"] += work_ns
        timings["period_ns"] += period_ns[1:]
        return self.measured(kind, (start_ns, end_ns))

    def record_loop(self) -> float | None:
        """lerobot-record's own `record_loop` at --fps for --duration, as lerobot-record
        runs it: the follower with two OpenCV cameras, the leader, LeRobot's default
        processors, and a dataset made with lerobot-record's defaults (videos, 4 image
        writer threads per camera) that every tick's frame is added to."""
        from lerobot.cameras.opencv import OpenCVCameraConfig
        from lerobot.processor import make_default_processors
        from lerobot.scripts.lerobot_record import record_loop

        from teledemo.common import lerobot_adapter

        kind = "baseline_lerobot_record"
        n = len(self.windows.get(kind, []))
        feeders = []
        try:
            configs = {}
            for name in CAMERAS:
                fifo = self.runs_dir / f"{kind}_{n}_{name}.mjpeg"
                os.mkfifo(fifo)
                feeders.append(
                    subprocess.Popen(
                        [
                            sys.executable,
                            "-m",
                            "teledemo.bench.paced_camera",
                            str(fifo),
                            str(self.video),
                            "30",
                        ]
                    )
                )
                configs[name] = OpenCVCameraConfig(
                    index_or_path=fifo, fps=30, width=CAMERA_SHAPE[1], height=CAMERA_SHAPE[0]
                )
            robot, teleop = self.lerobot_arms(configs)
            try:
                hw_to_dataset_features = lerobot_adapter.hw_to_dataset_features()
                dataset = lerobot_adapter.dataset_class().create(
                    "bench/lerobot_record",
                    self.args.fps,
                    root=self.runs_dir / f"{kind}_{n}",
                    robot_type=robot.robot_type,
                    features={
                        **hw_to_dataset_features(robot.action_features, "action"),
                        **hw_to_dataset_features(robot.observation_features, "observation"),
                    },
                    use_videos=True,
                    image_writer_processes=0,
                    image_writer_threads=4 * len(CAMERAS),
                )
                teleop_action, robot_action, robot_observation = make_default_processors()
                start_ns = time.monotonic_ns()
                record_loop(
                    robot=robot,
                    events={"exit_early": False},
                    fps=self.args.fps,
                    teleop_action_processor=teleop_action,
                    robot_action_processor=robot_action,
                    robot_observation_processor=robot_observation,
                    dataset=dataset,
                    teleop=teleop,
                    control_time_s=self.args.duration,
                    single_task="bench",
                )
                end_ns = time.monotonic_ns()
                # Saved as lerobot-record does after each episode, out of the timed loop.
                t0 = time.perf_counter()
                dataset.save_episode()
                dataset.finalize()
                self.add(kind, "save_episode_s_all_runs", round(time.perf_counter() - t0, 2))
                self.add(kind, "frames_recorded", dataset.meta.total_frames)
            finally:
                robot.disconnect()
                teleop.disconnect()
        finally:
            for feeder in feeders:
                feeder.kill()
                feeder.wait()
        self.extra[kind]["cameras"] = len(CAMERAS)
        return self.measured(kind, (start_ns, end_ns))

    def figures(self, kind: str) -> dict:
        """What the bench saw of one kind of run, over all its runs."""
        windows = self.windows[kind]
        extra = dict(self.extra.get(kind, {}))
        work, period = extra.pop("work_ns", None), extra.pop("period_ns", None)
        out: dict = {"runs": len(windows), **extra}
        if work is not None:
            seconds = sum(b - a for a, b in windows) / 1e9
            out.update(
                iterations=len(work),
                loop_rate_hz=round(len(work) / seconds, 2),
                work=percentiles(work),
                period=percentiles(period),
                late_ticks=sum(1 for w in work if w > 1e9 / self.args.rate),
            )
        writes = self.follower.goal_writes
        if not self.stepping:
            return {**out, **bus_figures(self.leader.position_reads, writes, windows)}
        out["step_to_goal"] = {
            **percentiles(self.steps[kind]),
            "missed_steps": self.missed[kind],
            "p99_ms_each_run": self.p99_ms[kind],
        }
        return {**out, **write_rates(writes, windows)}


def median_p99(values: list[float | None]) -> float | None:
    """The median of the runs' p99s; None when no run had one."""
    known = [v for v in values if v is not None]
    return statistics.median(known) if known else None


RIG_LABEL = "teledemo rig (2 cameras recording)"
LABELS = {
    "baseline_lerobot_record": "baseline, lerobot-record's loop",
    "baseline_lerobot_loop": "baseline, LeRobot's bare loop",
}


def report(name: str, figures: dict) -> None:
    """The figures of one kind of run, as the report's lines."""
    if "work" in figures:
        work = figures["work"]
        print(
            f"{name}: {figures['loop_rate_hz']:.1f} Hz achieved, its work (leader read + send "
            f"+ follower read) p50 {work['p50_ms']:.2f} ms, p99 {work['p99_ms']:.2f} ms; "
            f"{figures['late_ticks']} of {figures['iterations']} ticks over the period"
        )
    steps, lat, gap = figures.get("step_to_goal"), figures.get("latency"), figures["gap"]
    if steps is not None:
        print(
            f"{name}: leader step -> follower goal write p50 {steps['p50_ms']:.2f} ms, "
            f"p99 {steps['p99_ms']:.2f} ms, max {steps['max_ms']:.2f} ms over {steps['n']} "
            f"steps ({steps['missed_steps']} missed)"
        )
    if lat is None:
        pass
    elif lat.get("n"):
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
    if args.rate <= 0 or args.fps <= 0 or args.duration <= 0 or args.blocks < 1:
        raise BenchError("--rate, --fps, --duration and --blocks must be positive")
    if args.rate == args.fps:
        raise BenchError("--rate and --fps must differ: each is a headline of its own")
    if args.no_baseline and args.no_rig:
        raise BenchError("--no-baseline and --no-rig leave nothing to measure")
    if importlib.util.find_spec("lerobot") is None:
        raise BenchError(LEROBOT_HINT)
    lerobot = version("lerobot")
    data = Path(args.data or tempfile.mkdtemp(prefix="teledemo-bench-leader-follower-"))
    data.mkdir(parents=True, exist_ok=True)
    leader = ArmProcess(data / "leader", script=LEADER_SCRIPT, calibration=SO101_CALIBRATION)
    follower = ArmProcess(data / "follower", calibration=SO101_CALIBRATION)
    result: dict = {
        "rate_hz": args.rate,
        "fps": args.fps,
        "duration_s": args.duration,
        "blocks": args.blocks,
        "leader_script": LEADER_SCRIPT,
        "step_period_s": STEP_PERIOD_S,
        "step_ticks": STEP_TICKS,
        "lerobot": lerobot,
    }
    pairs = [  # (figure, rig kind, baseline kind, baseline name, goal, rate)
        (
            f"leader step -> follower goal write p99, {args.fps} Hz, 2 cameras recording",
            f"teledemo_{args.fps:g}hz",
            "baseline_lerobot_record",
            f"LeRobot {lerobot}'s lerobot-record loop at {args.fps} fps, 2 OpenCV cameras, add_frame",
            "<= 0.6",
            float(args.fps),
        ),
        (
            f"leader step -> follower goal write p99, {args.rate:g} Hz",
            f"teledemo_{args.rate:g}hz",
            "baseline_lerobot_loop",
            f"LeRobot {lerobot}'s bare loop at {args.rate:g} Hz, no cameras",
            "<= 1.5",
            args.rate,
        ),
    ]
    headlines, code, step_runs = [], 0, {}
    with follower:
        with leader:
            runs = Runs(args, leader, follower, data, stepping=True)
            baselines = {
                "baseline_lerobot_record": runs.record_loop,
                "baseline_lerobot_loop": runs.bare_loop,
            }
            for figure, ours_kind, base_kind, base_name, goal, rate in pairs:
                ours, base = runs.rig(rate), baselines[base_kind]
                if args.no_rig or args.no_baseline:
                    for _ in range(args.blocks):
                        (base if args.no_rig else ours)()
                else:
                    interleaved(ours, base, args.blocks)
                print(f"at {rate:g} Hz, teledemo's rig against {base_name}:")
                for kind in (ours_kind, base_kind):
                    if kind in runs.windows:
                        got = step_runs[kind] = runs.figures(kind)
                        report(LABELS.get(kind, RIG_LABEL), got)
                        code = code or int(not got["step_to_goal"].get("n"))
                headlines.append(
                    Headline(
                        figure,
                        median_p99(runs.p99_ms.get(ours_kind, [])),
                        median_p99(runs.p99_ms.get(base_kind, [])),
                        base_name,
                        goal,
                        unit="ms",
                    )
                )
        result["step_runs"] = step_runs
        # The figures of before the headlines, as before: a sweeping leader, one run each.
        sweeping = ArmProcess(
            data / "leader_sweeping", script=SWEEP_SCRIPT, calibration=SO101_CALIBRATION
        )
        with sweeping:
            runs = Runs(args, sweeping, follower, data, stepping=False)
            print(
                f"at {args.rate:g} Hz, the leader sweeping: each goal write to the read it carries"
            )
            rig_kind = f"teledemo_{args.rate:g}hz"
            if not args.no_rig:
                runs.rig(args.rate)()
                result["teledemo"] = runs.figures(rig_kind)
            if not args.no_baseline:
                runs.bare_loop()
                result["baseline_lerobot_loop"] = runs.figures("baseline_lerobot_loop")
            for kind in ("teledemo", "baseline_lerobot_loop"):
                if kind in result:
                    report(LABELS.get(kind, RIG_LABEL), result[kind])
                    code = code or int(not result[kind]["latency"].get("n"))
    result["headlines"] = headlines
    return code, result
