"""teledemo bench logger: what recording costs, against a typical tutorial recorder.

A feeder process publishes three 640x480 JPEG cameras at 30 Hz (real MuJoCo renders of the
arm scene) and robot state, command and input at 100 Hz; a real logger process records
N back-to-back episodes. Measured:
- the logger's CPU time per second of recording, and per camera tick (three frames);
- frames lost: published while recording but not in the files (goal: 0);
- bytes written per second;
- the time from a stop until the logger has the next episode recording.
Baseline, in the same run on the same frames: a typical tutorial recorder, one HDF5 file
per episode, one group `frame_NNNN` per tick with a `timestamp` attribute, an `images`
group with one gzip-9 uint8 HxWx3 dataset per camera, an `actions` group of small
datasets, a `feedback` group of attributes, and file attributes for the episode index,
task, success and frame count. Headline: its write cost per tick over ours.
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from teledemo.bench.harness import Progress
from teledemo.common.config import load_launch
from teledemo.common.node import open_bus
from teledemo.common.subcommands import add_rig_arguments

CAMERAS = ("front", "wrist", "top")
FEED_HZ = 100.0
CAMERA_HZ = 30.0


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
) -> float:
    """Seconds the typical tutorial HDF5 recorder takes to write one episode."""
    import h5py

    n = min(len(v) for v in images.values())
    t0 = time.perf_counter()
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
    return time.perf_counter() - t0


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@dataclasses.dataclass
class Recording:
    """What `record` did: the episode files, the frame stamps sent for each, timings."""

    files: list[Path]
    sent: list[dict[str, list[int]]]
    start_after_stop_ms: list[float]
    recorded_s: float
    logger_cpu_s: float


def record(config: str, sets: list[str], data: Path, episodes: int, episode_s: float) -> Recording:
    """Record `episodes` back-to-back episodes of the feeder's three cameras with a real
    logger into `data`."""
    from teledemo.common.episode_client import EpisodeClient, NoAnswer

    launch = load_launch(config, sets)
    set_args = [a for s in sets for a in ("--set", s)]
    log = open(data / "bench-logger.log", "w")  # noqa: SIM115 (the child keeps it)
    logger = subprocess.Popen(
        [sys.executable, "-m", "teledemo.processes.logger", "--config", config,
         "--set", f"data_dir={data}", *set_args],
        stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    ctx = multiprocessing.get_context("spawn")  # Zenoh sessions do not survive fork
    parent, child = ctx.Pipe()
    feed = ctx.Process(target=feeder, args=(config, sets, child), daemon=True)
    feed.start()
    bus = open_bus("bench", launch)
    client = EpisodeClient(bus)

    def ask(action: str, timeout: float = 30.0) -> int:
        """The episode index of the logger's ok reply to `action`."""
        if logger.poll() is not None:
            raise RuntimeError(f"the logger exited ({logger.returncode}); see {log.name}")
        try:
            reply = client.request(action, task="bench", timeout_s=timeout)
        except NoAnswer as exc:
            raise RuntimeError(f"{exc}; see {log.name}") from exc
        if not reply.ok:
            raise RuntimeError(f"the logger refused {action}: {reply.message}")
        return reply.episode_index

    bar = Progress("bench logger", episodes, "episodes")
    try:
        if parent.recv() != "ready":
            raise RuntimeError("the feeder did not start")
        ask("stop_if_recording")  # answered once the logger is up: count its CPU from here
        cpu0 = _cpu_s(logger.pid)
        sent: list[dict[str, list[int]]] = []
        start_after_stop_ms: list[float] = []
        recorded_s = 0.0
        ask("start")
        for i in range(episodes):
            bar.update(i, f"recording episode {i + 1}")
            t0 = time.monotonic()
            parent.send(episode_s)
            sent.append(parent.recv())
            recorded_s += time.monotonic() - t0
            stop_sent = time.perf_counter()
            ask("stop")
            if i + 1 < episodes:  # the next one at once, as an operator would
                ask("start")
                start_after_stop_ms.append((time.perf_counter() - stop_sent) * 1000)
        deadline = time.monotonic() + 30
        while len(list(data.glob("episode_*.mcap"))) < episodes:
            if time.monotonic() > deadline:
                raise RuntimeError(f"the logger did not save {episodes} episodes")
            time.sleep(0.05)
        cpu_s = _cpu_s(logger.pid) - cpu0
        bar.update(episodes, "saved")
    finally:
        bar.close()
        parent.send(None)
        feed.join(timeout=10)
        logger.terminate()
        logger.wait(timeout=30)
        bus.close()

    return Recording(
        sorted(data.glob("episode_*.mcap")), sent, start_after_stop_ms, recorded_s, cpu_s
    )


def run(args: argparse.Namespace) -> tuple[int, dict]:
    import cv2

    from teledemo.common.episode_file import EpisodeFile

    load_launch(args.config, args.set)  # a bad file fails here, with its name
    data = Path(args.data or tempfile.mkdtemp(prefix="teledemo-bench-logger-"))
    data.mkdir(parents=True, exist_ok=True)
    rec = record(args.config, args.set, data, args.episodes, args.episode_s)
    files, sent, start_after_stop_ms = rec.files, rec.sent, rec.start_after_stop_ms
    recorded_s, cpu_s = rec.recorded_s, rec.logger_cpu_s
    lost = 0
    published = 0
    size = sum(p.stat().st_size for p in files)
    first_images: dict[str, list[np.ndarray]] = {}
    first_stamps: list[int] = []
    for k, path in enumerate(files):
        got: dict[str, set[int]] = {}
        with EpisodeFile(path) as ep:
            for frame in ep.frames([f"/camera/{c}" for c in CAMERAS]):
                got.setdefault(frame.topic.lstrip("/"), set()).add(frame.stamp_ns)
                if k == 0 and len(first_images.get(frame.topic, [])) < args.baseline_ticks:
                    img = cv2.imdecode(np.frombuffer(frame.jpeg, np.uint8), cv2.IMREAD_COLOR)
                    first_images.setdefault(frame.topic, []).append(img)
                    if frame.topic == "/camera/front":
                        first_stamps.append(frame.stamp_ns)
        for topic, stamps in sent[k].items():
            published += len(stamps)
            lost += len(set(stamps) - got.get(topic, set()))
    ticks = published / len(CAMERAS)
    ours_per_tick_ms = 1000 * cpu_s / ticks
    base_images = {t.rsplit("/", 1)[1]: v for t, v in first_images.items()}
    n_base = min(len(v) for v in base_images.values())
    baseline_s = tutorial_recorder(data / "baseline_episode_0.h5", 0, base_images, first_stamps)
    baseline_per_tick_ms = 1000 * baseline_s / n_base
    result = {
        "episodes": len(files),
        "recorded_s": round(recorded_s, 2),
        "camera_frames_published": published,
        "camera_frames_lost": lost,
        "logger_cpu_s_per_recorded_s": round(cpu_s / recorded_s, 4),
        "logger_cpu_ms_per_tick": round(ours_per_tick_ms, 3),
        "bytes_per_s": round(size / recorded_s),
        "stop_to_next_recording_ms": [round(v, 1) for v in start_after_stop_ms],
        "baseline_hdf5_ms_per_tick": round(baseline_per_tick_ms, 2),
        "baseline_hdf5_bytes_per_tick": round(
            (data / "baseline_episode_0.h5").stat().st_size / n_base
        ),
        "baseline_ticks": n_base,
        "write_cost_ratio_baseline_over_ours": round(baseline_per_tick_ms / ours_per_tick_ms, 1),
    }
    print(f"{len(files)} episodes, {recorded_s:.1f} s recorded in {data}")
    print(f"logger CPU: {result['logger_cpu_s_per_recorded_s']:.3f} s per s of recording "
          f"({ours_per_tick_ms:.2f} ms per tick of {len(CAMERAS)} cameras + state/command/input)")  # fmt: skip
    print(f"camera frames lost: {lost} of {published}")
    print(f"written: {result['bytes_per_s'] / 1e6:.2f} MB/s")
    if start_after_stop_ms:
        print(f"stop -> next episode recording: max {max(start_after_stop_ms):.1f} ms")
    print(f"baseline (tutorial HDF5 recorder, gzip-9): {baseline_per_tick_ms:.1f} ms per tick, "
          f"{result['baseline_hdf5_bytes_per_tick'] / 1e3:.0f} kB per tick; "
          f"write cost ratio baseline/ours: {result['write_cost_ratio_baseline_over_ours']}x")  # fmt: skip
    return (0 if lost == 0 else 1), result
