"""teledemo bench logger: what recording costs, against a typical tutorial recorder.

A feeder process publishes three 640x480 JPEG cameras at 30 Hz (real MuJoCo renders of the
arm scene) and robot state, command and input at 100 Hz; a real logger process records
N episodes, each stopped and the next started at once. Measured:
- the logger's CPU time per second of recording, and per camera tick (three frames);
- frames lost: published while recording but not in the files (goal: 0);
- bytes written per second;
- the time from a stop until the logger has the next episode recording.
Baseline, in the same run on the same frames: a typical tutorial recorder, one HDF5 file
per episode, one group `frame_NNNN` per tick with a `timestamp` attribute, an `images`
group with one gzip-9 uint8 HxWx3 dataset per camera, an `actions` group of small
datasets, a `feedback` group of attributes, and file attributes for the episode index,
task, success and frame count. It writes at stop, so its write is the operator's wait.
After each of our episodes is saved, the baseline writes that episode's first
--baseline-ticks camera ticks (A, B, A, B), while the logger waits, recording nothing.

Headlines: our longest wait from a stop to the next episode recording over the baseline's
median wait at stop, goal <= 0.01 (the logger saves in the background: the operator waits
for a reply, not a write); and our CPU per camera tick over the baseline's write CPU per
tick, goal <= 0.1 (the logger writes the JPEGs as captured, no re-encoding).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import multiprocessing
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from teledemo.bench.harness import BenchError, Headline, Progress, interleaved
from teledemo.common.config import load_launch
from teledemo.common.node import open_bus
from teledemo.common.subcommands import add_rig_arguments

CAMERAS = ("front", "wrist", "top")
FEED_HZ = 100.0
CAMERA_HZ = 30.0
BASELINE = "the tutorial HDF5 recorder (gzip-9), writing at stop"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_rig_arguments(p, positional=True)
    p.add_argument("--episodes", type=int, default=3, help="back-to-back episodes (default 3)")
    p.add_argument("--episode-s", type=float, default=10.0, help="seconds each (default 10)")
    p.add_argument(
        "--baseline-ticks", type=int, default=90,
        help="camera ticks the HDF5 baseline writes (default 90: 3 s; it is slow)",
    )  # fmt: skip
    p.add_argument("--data", help="where episodes go (default: a temporary folder)")


def render_frames(per_camera: int = 30) -> dict[str, list[bytes]]:
    """JPEGs of the arm scene from three cameras while the arm moves (quality 90)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import cv2
    import mujoco

    from teledemo.processes.drivers.sim_model import load_model

    model = load_model("arm_table")
    data = mujoco.MjData(model)
    renderer = mujoco.Renderer(model, 480, 640)
    out: dict[str, list[bytes]] = {c: [] for c in CAMERAS}
    rng = np.random.default_rng(0)
    for _ in range(per_camera):
        data.qpos[:6] = rng.uniform(-0.8, 0.8, 6)
        mujoco.mj_forward(model, data)
        for cam in CAMERAS:
            renderer.update_scene(data, camera=cam)
            ok, jpeg = cv2.imencode(
                ".jpg", renderer.render()[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90]
            )
            out[cam].append(jpeg.tobytes())
    renderer.close()
    return out


def feeder(config: str, sets: list[str], conn) -> None:
    """Child process: publish on request for a given time; answer with what was sent."""
    from teledemo.common.bus import PubMaster
    from teledemo.common.rate import Ratekeeper
    from teledemo.schemas import CameraFrame, InputState, RobotCommand, RobotState, topics

    frames = render_frames()
    launch = load_launch(config, sets)
    bus = open_bus("bench_feeder", launch)
    pm = PubMaster(bus)
    for cam in CAMERAS:
        pm.declare(topics.camera_topic(cam), bulk=True)  # as the camera process does
    intrinsics = np.array([500.0, 500.0, 320.0, 240.0])
    conn.send("ready")
    while (seconds := conn.recv()) is not None:
        rk = Ratekeeper(FEED_HZ)
        sent: dict[str, list[int]] = {}
        t_end = time.monotonic() + seconds
        tick = 0
        while time.monotonic() < t_end:
            now = time.time_ns()
            pm.send(topics.ROBOT_STATE, RobotState(
                stamp_ns=now, robot_type="bench", joint_names=[f"j{i}" for i in range(6)],
                joint_pos=np.full(6, tick * 1e-3), joint_vel=np.zeros(6), ee_pos=np.zeros(3),
                ee_quat=np.array([1.0, 0, 0, 0]), gripper=0.5,
            ))  # fmt: skip
            pm.send(topics.ROBOT_COMMAND, RobotCommand(mode="ee_velocity", stamp_ns=now))
            pm.send(
                topics.input_topic("bench"),
                InputState(device="bench", axes={"x": 0.5}, stamp_ns=now),
            )
            if int(tick * CAMERA_HZ / FEED_HZ) != int((tick - 1) * CAMERA_HZ / FEED_HZ):
                for cam in CAMERAS:
                    jpeg = frames[cam][(tick // 3) % len(frames[cam])]
                    topic = topics.camera_topic(cam)
                    pm.send(topic, CameraFrame(
                        stamp_ns=now, camera=cam, width=640, height=480, jpeg=jpeg,
                        intrinsics=intrinsics,
                    ))  # fmt: skip
                    sent.setdefault(topic, []).append(now)
            tick += 1
            rk.keep_time()
        conn.send(sent)
    bus.close()


def tutorial_recorder(
    out: Path, index: int, images: dict[str, list[np.ndarray]], stamps: list[int]
) -> tuple[float, float]:
    """Seconds the typical tutorial HDF5 recorder takes to write one episode: (wall time,
    what its operator waits; its thread's CPU time, what it costs)."""
    import h5py

    n = min(len(v) for v in images.values())
    t0, cpu0 = time.perf_counter(), time.thread_time()
    with h5py.File(out, "w") as f:
        for i in range(n):
            group = f.create_group(f"frame_{i:04d}")
            group.attrs["timestamp"] = stamps[i] / 1e9
            image_group = group.create_group("images")
            for cam, frames in images.items():
                image_group.create_dataset(
                    cam, data=frames[i], compression="gzip", compression_opts=9
                )
            actions = group.create_group("actions")
            actions.create_dataset("ee_velocity", data=np.zeros(6))
            actions.create_dataset("gripper", data=np.array([0.5]))
            feedback = group.create_group("feedback")
            feedback.attrs["joint_pos"] = np.zeros(6)
            feedback.attrs["gripper"] = 0.5
        f.attrs.update({"episode_index": index, "task": "bench", "success": True, "frame_count": n})
    return time.perf_counter() - t0, time.thread_time() - cpu0


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@dataclasses.dataclass
class Episode:
    """One of our episodes: what was sent, how long the operator waited after its stop,
    what it cost the logger, its saved file."""

    path: Path
    sent: dict[str, list[int]]
    start_after_stop_ms: float
    recorded_s: float
    logger_cpu_s: float


class LoggerRig:
    """A real logger process, the feeder process and a client asking for episodes."""

    def __init__(self, config: str, sets: list[str], data: Path):
        from teledemo.common.episode_client import EpisodeClient

        launch = load_launch(config, sets)
        set_args = [a for s in sets for a in ("--set", s)]
        self.data = data
        self.log = open(data / "bench-logger.log", "w")  # noqa: SIM115 (the child keeps it)
        command = [sys.executable, "-m", "teledemo.processes.logger", "--config", config]
        command += ["--set", f"data_dir={data}", *set_args]
        self.logger = subprocess.Popen(command, stdout=self.log, stderr=subprocess.STDOUT)
        ctx = multiprocessing.get_context("spawn")  # Zenoh sessions do not survive fork
        self.feed_conn, child = ctx.Pipe()
        self.feed = ctx.Process(target=feeder, args=(config, sets, child), daemon=True)
        self.feed.start()
        self.bus = open_bus("bench", launch)
        self.client = EpisodeClient(self.bus)
        self.saved = 0

    def ask(self, action: str, timeout: float = 30.0) -> int:
        """The episode index of the logger's ok reply to `action`."""
        from teledemo.common.episode_client import NoAnswer

        if self.logger.poll() is not None:
            raise BenchError(
                f"the logger exited ({self.logger.returncode}); see {self.log.name}", 1
            )
        try:
            reply = self.client.request(action, task="bench", timeout_s=timeout)
        except NoAnswer as exc:
            raise BenchError(f"{exc}; see {self.log.name}", 1) from exc
        if not reply.ok:
            raise BenchError(f"the logger refused {action}: {reply.message}", 1)
        return reply.episode_index

    def begin(self) -> None:
        """Once the feeder and the logger are up, the first episode recording."""
        if self.feed_conn.recv() != "ready":
            raise BenchError("the feeder did not start", 1)
        self.ask("stop_if_recording")  # answered once the logger is up
        self.ask("start")

    def episode(self, seconds: float) -> Episode:
        """Feed the recording episode for `seconds`, stop it and start the next at once,
        as an operator would; wait for the stopped one's file. Its CPU is the logger's from
        the first frame to the saved file."""
        cpu0 = _cpu_s(self.logger.pid)
        t0 = time.monotonic()
        self.feed_conn.send(seconds)
        sent = self.feed_conn.recv()
        recorded_s = time.monotonic() - t0
        stop_sent = time.perf_counter()
        self.ask("stop")
        self.ask("start")
        wait_ms = (time.perf_counter() - stop_sent) * 1000
        self.saved += 1
        deadline = time.monotonic() + 30
        while len(files := sorted(self.data.glob("episode_*.mcap"))) < self.saved:
            if time.monotonic() > deadline:
                raise BenchError(f"the logger did not save episode {self.saved}", 1)
            time.sleep(0.05)
        cpu_s = _cpu_s(self.logger.pid) - cpu0
        return Episode(files[self.saved - 1], sent, wait_ms, recorded_s, cpu_s)

    def close(self) -> None:
        if self.logger.poll() is None:
            with contextlib.suppress(BenchError):
                self.ask("stop_if_recording", timeout=10)
        with contextlib.suppress(OSError):  # a feeder that died has closed its end
            self.feed_conn.send(None)
        self.feed.join(timeout=10)
        self.logger.terminate()
        self.logger.wait(timeout=30)
        self.bus.close()


def record(config: str, sets: list[str], data: Path, episodes: int, episode_s: float) -> list[Path]:
    """Record `episodes` episodes of `episode_s` s of the feeder's three cameras with a real
    logger into `data`, back to back; their files (what `bench export` exports)."""
    rig = LoggerRig(config, sets, data)
    try:
        rig.begin()
        files = [rig.episode(episode_s).path for _ in range(episodes)]
        rig.ask("discard")  # the one started after the last stop: not part of the set
        return files
    finally:
        rig.close()


def camera_images(path: Path, ticks: int) -> tuple[dict[str, list[np.ndarray]], list[int]]:
    """The first `ticks` frames of each camera of a recorded episode, decoded, and the
    front camera's stamps: what the baseline writes."""
    import cv2

    from teledemo.common.episode_file import EpisodeFile

    images: dict[str, list[np.ndarray]] = {c: [] for c in CAMERAS}
    stamps: list[int] = []
    with EpisodeFile(path) as ep:
        for frame in ep.frames([f"/camera/{c}" for c in CAMERAS]):
            cam = frame.topic.rsplit("/", 1)[1]
            if len(images[cam]) < ticks:
                images[cam].append(
                    cv2.imdecode(np.frombuffer(frame.jpeg, np.uint8), cv2.IMREAD_COLOR)
                )
                if cam == "front":
                    stamps.append(frame.stamp_ns)
    return images, stamps


def frames_lost(episode: Episode) -> tuple[int, int]:
    """(published, lost): camera frames sent while the episode recorded, and those of
    them not in its file."""
    from teledemo.common.episode_file import EpisodeFile

    got: dict[str, set[int]] = {}
    with EpisodeFile(episode.path) as ep:
        for frame in ep.frames([f"/camera/{c}" for c in CAMERAS]):
            got.setdefault(frame.topic.lstrip("/"), set()).add(frame.stamp_ns)
    published = sum(len(v) for v in episode.sent.values())
    lost = sum(len(set(v) - got.get(t, set())) for t, v in episode.sent.items())
    return published, lost


@dataclasses.dataclass
class BaselineWrite:
    """One episode's write by the tutorial recorder."""

    ticks: int
    wall_s: float
    cpu_s: float
    bytes: int


def headlines(episodes: list[Episode], writes: list[BaselineWrite], ticks: float) -> list[Headline]:
    """Our longest wait after a stop over the baseline's median write at stop; our logger
    CPU per camera tick over the baseline's write CPU per tick."""
    return [
        Headline(
            "stop to the next episode recording: our max, the baseline's median",
            max(e.start_after_stop_ms for e in episodes),
            float(np.median([1000 * w.wall_s for w in writes])),
            f"{BASELINE} the episode's first {writes[0].ticks} camera ticks",
            "<= 0.01",
            "ms",
        ),
        Headline(
            "CPU per camera tick (3 frames)",
            1000 * sum(e.logger_cpu_s for e in episodes) / ticks,
            float(np.median([1000 * w.cpu_s / w.ticks for w in writes])),
            BASELINE,
            "<= 0.1",
            "ms",
        ),
    ]


def run(args: argparse.Namespace) -> tuple[int, dict]:
    if args.episodes < 1 or args.episode_s <= 0 or args.baseline_ticks < 1:
        raise BenchError("--episodes and --baseline-ticks: at least 1; --episode-s: above 0")
    load_launch(args.config, args.set)  # a bad file fails here, with its name
    data = Path(args.data or tempfile.mkdtemp(prefix="teledemo-bench-logger-"))
    data.mkdir(parents=True, exist_ok=True)
    episodes: list[Episode] = []
    writes: list[BaselineWrite] = []

    def ours() -> float:
        bar.update(len(episodes), f"recording episode {len(episodes) + 1}")
        episodes.append(rig.episode(args.episode_s))
        return episodes[-1].start_after_stop_ms

    def baseline() -> float:
        bar.update(len(episodes), f"baseline writing episode {len(episodes)}")
        images, stamps = camera_images(episodes[-1].path, args.baseline_ticks)
        out = data / f"baseline_episode_{len(writes)}.h5"
        wall_s, cpu_s = tutorial_recorder(out, len(writes), images, stamps)
        ticks = min(len(v) for v in images.values())
        writes.append(BaselineWrite(ticks, wall_s, cpu_s, out.stat().st_size))
        return 1000 * wall_s

    rig = LoggerRig(args.config, args.set, data)
    bar = Progress("bench logger", args.episodes, "episodes")
    try:
        rig.begin()
        interleaved(ours, baseline, args.episodes)
        bar.update(args.episodes, "saved")
    finally:
        bar.close()
        rig.close()

    counts = [frames_lost(e) for e in episodes]
    published, lost = sum(c[0] for c in counts), sum(c[1] for c in counts)
    recorded_s = sum(e.recorded_s for e in episodes)
    cpu_s = sum(e.logger_cpu_s for e in episodes)
    size = sum(e.path.stat().st_size for e in episodes)
    ticks = published / len(CAMERAS)
    ours_per_tick_ms = 1000 * cpu_s / ticks
    base_ticks = sum(w.ticks for w in writes)
    baseline_per_tick_ms = 1000 * sum(w.wall_s for w in writes) / base_ticks
    waits = [e.start_after_stop_ms for e in episodes]
    result = {
        "episodes": len(episodes),
        "recorded_s": round(recorded_s, 2),
        "camera_frames_published": published,
        "camera_frames_lost": lost,
        "logger_cpu_s_per_recorded_s": round(cpu_s / recorded_s, 4),
        "logger_cpu_ms_per_tick": round(ours_per_tick_ms, 3),
        "bytes_per_s": round(size / recorded_s),
        "stop_to_next_recording_ms": [round(v, 1) for v in waits],
        "baseline_hdf5_ms_per_tick": round(baseline_per_tick_ms, 2),
        "baseline_hdf5_cpu_ms_per_tick": round(1000 * sum(w.cpu_s for w in writes) / base_ticks, 2),
        "baseline_hdf5_bytes_per_tick": round(sum(w.bytes for w in writes) / base_ticks),
        "baseline_hdf5_wait_at_stop_ms": [round(1000 * w.wall_s, 1) for w in writes],
        "baseline_ticks": writes[0].ticks,
        "write_cost_ratio_baseline_over_ours": round(baseline_per_tick_ms / ours_per_tick_ms, 1),
        "headlines": headlines(episodes, writes, ticks),
    }
    print(f"{len(episodes)} episodes, {recorded_s:.1f} s recorded in {data}")
    print(f"logger CPU: {result['logger_cpu_s_per_recorded_s']:.3f} s per s of recording "
          f"({ours_per_tick_ms:.2f} ms per tick of {len(CAMERAS)} cameras + state/command/input)")  # fmt: skip
    print(f"camera frames lost: {lost} of {published}")
    print(f"written: {result['bytes_per_s'] / 1e6:.2f} MB/s")
    print(f"stop -> next episode recording: max {max(waits):.1f} ms")
    print(f"baseline (tutorial HDF5 recorder, gzip-9): {baseline_per_tick_ms:.1f} ms per tick, "
          f"{result['baseline_hdf5_bytes_per_tick'] / 1e3:.0f} kB per tick; "
          f"write cost ratio baseline/ours: {result['write_cost_ratio_baseline_over_ours']}x")  # fmt: skip
    return (0 if lost == 0 else 1), result
