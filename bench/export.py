"""teledemo bench export: how long `export lerobot` takes against the episode's duration.

It records episodes of three 640x480 JPEG cameras at 30 Hz with a real logger (the feeder
of `bench logger`), then times `teledemo export lerobot` for each codec. In the same run
the baseline is LeRobot's own recording path on the same frames: `add_frame` for every
frame and `save_episode`, with lerobot-record's defaults (4 image-writer threads per
camera, PNG frames, then libsvtav1 video at save time). Goal: AV1 export time / episode
duration at most 0.7, so the export keeps up with recording with room to spare.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from teledemo.bench import logger as bench_logger
from teledemo.bench.harness import BenchError
from teledemo.common.episode_file import EpisodeFile
from teledemo.common.subcommands import add_rig_arguments

CODECS = ("h264", "libsvtav1")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_rig_arguments(p, positional=True)
    p.add_argument(
        "--episodes", type=int, default=3, help="episodes to record and export (default 3)"
    )
    p.add_argument("--episode-s", type=float, default=20.0, help="seconds each (default 20)")
    p.add_argument("--data", help="where episodes and datasets go (default: a temporary folder)")
    p.add_argument("--no-baseline", action="store_true", help="skip LeRobot's recording path")


def camera_jpegs(path: Path) -> dict[str, list[bytes]]:
    """The JPEG of every frame of the feeder's cameras in one episode file, by camera
    name, in log-time order."""
    frames: dict[str, list[bytes]] = {}
    with EpisodeFile(path) as ep:
        for frame in ep.frames([f"/camera/{c}" for c in bench_logger.CAMERAS]):
            frames.setdefault(frame.camera, []).append(frame.jpeg)
    return frames


def episode_duration_s(path: Path) -> float:
    """The duration the logger wrote into the episode's metadata, in seconds."""
    with EpisodeFile(path) as ep:
        return float(ep.require_episode()["duration_s"])


def lerobot_record_baseline(path: Path, root: Path) -> float:
    """Seconds LeRobot's own recorder takes for the frames of one episode file."""
    import cv2

    from teledemo.common import lerobot_adapter

    frames = camera_jpegs(path)
    n = min(len(v) for v in frames.values())
    features = {
        "observation.state": {"dtype": "float32", "shape": (7,), "names": None},
        "action": {"dtype": "float32", "shape": (7,), "names": None},
        **{
            f"observation.images.{cam}": {"dtype": "video", "shape": (480, 640, 3),
                                          "names": ["height", "width", "channels"]}
            for cam in frames
        },
    }  # fmt: skip
    cls = lerobot_adapter.dataset_class()
    ds = cls.create(
        repo_id="bench/lerobot_record", fps=30, features=features, root=root,
        robot_type="bench", use_videos=True,
        image_writer_threads=4 * len(frames),  # lerobot-record: 4 per camera
    )  # fmt: skip
    images = {
        cam: [
            cv2.cvtColor(
                cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB
            )
            for j in v[:n]
        ]
        for cam, v in frames.items()
    }  # fmt: skip (decoded up front: the camera's work, not the recorder's)
    zeros = np.zeros(7, dtype=np.float32)
    t0 = time.perf_counter()
    for i in range(n):
        frame = {"observation.state": zeros, "action": zeros, "task": "bench"}
        for cam, imgs in images.items():
            frame[f"observation.images.{cam}"] = imgs[i]
        ds.add_frame(frame)
    ds.save_episode()
    ds.finalize()
    return time.perf_counter() - t0


def run(args: argparse.Namespace) -> tuple[int, dict]:
    data = Path(args.data or tempfile.mkdtemp(prefix="teledemo-bench-export-"))
    episodes = data / "episodes"
    episodes.mkdir(parents=True, exist_ok=True)
    rec = bench_logger.record(args.config, args.set, episodes, args.episodes, args.episode_s)
    durations = [episode_duration_s(path) for path in rec.files]
    total_s = sum(durations)
    result: dict = {
        "episodes": len(rec.files),
        "episode_s": round(total_s, 2),
        "cameras": len(bench_logger.CAMERAS),
        "export": {},
    }
    for codec in CODECS:
        out = data / f"dataset-{codec}"
        t0 = time.perf_counter()
        run_ = subprocess.run(
            [sys.executable, "-m", "teledemo.tools.cli", "export", "lerobot", str(episodes),
             "--out", str(out), "--repo-id", f"bench/{codec}", "--codec", codec, "--action", "delta",
             "--include-failed",  # the feeder's episodes are not labelled
             "--on-gap", "hold"],  # every tick exported: the work does not shrink with jitter
            capture_output=True, text=True,
        )  # fmt: skip
        wall = time.perf_counter() - t0
        if run_.returncode != 0:
            raise BenchError(f"export with {codec} failed:\n{run_.stderr[-2000:]}", code=1)
        result["export"][codec] = {
            "wall_s": round(wall, 2),
            "ratio_to_duration": round(wall / total_s, 3),
        }
        print(f"export lerobot, {codec}: {wall:.1f} s for {total_s:.1f} s of episodes: "
              f"{wall / total_s:.2f}x the duration")  # fmt: skip
    if not args.no_baseline:
        base = lerobot_record_baseline(rec.files[0], data / "lerobot-record")
        result["baseline_lerobot_record_s"] = round(base, 2)
        result["baseline_ratio_to_duration"] = round(base / durations[0], 3)
        print(f"baseline, LeRobot's recorder (add_frame + save_episode, lerobot-record defaults): "
              f"{base:.1f} s for a {durations[0]:.1f} s episode: {base / durations[0]:.2f}x")  # fmt: skip
    return 0, result
