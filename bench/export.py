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

from teledemo.bench import lerobot_recorder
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
    return lerobot_recorder.camera_jpegs(path, [f"/camera/{c}" for c in bench_logger.CAMERAS])[1]


def episode_duration_s(path: Path) -> float:
    """The duration the logger wrote into the episode's metadata, in seconds."""
    with EpisodeFile(path) as ep:
        return float(ep.require_episode()["duration_s"])


def lerobot_record_baseline(path: Path, root: Path) -> float:
    """Seconds LeRobot's own recorder takes for the frames of one episode file."""
    from teledemo.common import lerobot_adapter

    frames = camera_jpegs(path)
    n = min(len(v) for v in frames.values())
    cls = lerobot_adapter.dataset_class()
    ds = cls.create(
        repo_id="bench/lerobot_record",
        fps=30,
        features=lerobot_recorder.video_features(list(frames)),
        root=root,
        robot_type="bench",
        use_videos=True,
        image_writer_threads=4 * len(frames),  # lerobot-record: 4 per camera
    )
    images = {cam: lerobot_recorder.decode_rgb(v[:n]) for cam, v in frames.items()}
    t0 = time.perf_counter()
    lerobot_recorder.add_frames(ds, images, fps=None)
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
