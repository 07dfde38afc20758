"""teledemo bench export: how long `export lerobot` takes against LeRobot's own recorder.

It records episodes of three 640x480 JPEG cameras at 30 Hz with a real logger (the feeder
of `bench logger`), then times `teledemo export lerobot` (a subprocess, start-up and JPEG
decode included) against LeRobot's own recording path on the same frames: `add_frame` for
every frame, `save_episode` after each episode, `finalize` (frames decoded before each
episode, untimed: in lerobot-record they come decoded from the camera). By turns, `--pairs`
times: our AV1 export, then the baselines, so a machine whose speed moves moves them all.

Headlines (medians over the pairs):
- AV1 export time / LeRobot's recorder with lerobot-record's defaults in the installed
  version (read from its own DatasetRecordConfig: in 0.4.4 and 0.7.1, PNG frames on 4
  threads per camera, then libsvtav1 video at save_episode). Goal <= 0.75.
- AV1 export time / LeRobot 0.7.1's recorder with streaming encoding and the encoder
  settings our export gives it (lerobot_adapter.create): what our reading, decoding and
  start-up add. Goal <= 1.15. Measured under LeRobot 0.5 and later only (.venv312).
The h264 export is timed once, as a secondary figure.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from teledemo.bench import lerobot_recorder
from teledemo.bench import logger as bench_logger
from teledemo.bench.harness import BenchError, Headline, interleaved
from teledemo.common import lerobot_adapter
from teledemo.common.episode_file import EpisodeFile
from teledemo.common.subcommands import add_rig_arguments

CODECS = ("h264", "libsvtav1")
HEADLINE_CODEC = "libsvtav1"
FPS = 30
FRAME_SHAPE = (480, 640, 3)  # the feeder's cameras
STREAMING_SINCE = (0, 5)
"""The first LeRobot versions (Python 3.12) whose streaming recorder the second headline
is measured against; the brief of issue 21 asks it of 0.7.1, not of 0.4.4."""
LEROBOT_HINT = "LeRobot 0.4.4 is in .venv and 0.7.1 in .venv312: `make test-deps` installs them"

# lerobot-record's LeRobotDataset.create argument -> the DatasetRecordConfig field it
# passes (lerobot/scripts/lerobot_record.py in 0.4.4 and 0.7.1); image_writer_threads is
# num_image_writer_threads_per_camera x the cameras.
CREATE_ARGS_FROM_RECORD_CONFIG = {
    "use_videos": "video",
    "image_writer_processes": "num_image_writer_processes",
    "batch_encoding_size": "video_encoding_batch_size",
    "vcodec": "vcodec",  # 0.4.x
    "rgb_encoder": "rgb_encoder",  # 0.6 and later
    "depth_encoder": "depth_encoder",
    "streaming_encoding": "streaming_encoding",
    "encoder_queue_maxsize": "encoder_queue_maxsize",
    "encoder_threads": "encoder_threads",
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_rig_arguments(p, positional=True)
    p.add_argument(
        "--episodes", type=int, default=3, help="episodes to record and export (default 3)"
    )
    p.add_argument("--episode-s", type=float, default=20.0, help="seconds each (default 20)")
    p.add_argument(
        "--pairs",
        type=int,
        default=3,
        help="interleaved runs of our AV1 export and the baselines (default 3)",
    )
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


def decoded_frames(path: Path) -> dict[str, list[np.ndarray]]:
    """Every camera's frames of one episode as RGB arrays, as many for each camera (the
    fewest any camera has): what a camera hands lerobot-record's loop."""
    jpegs = camera_jpegs(path)
    n = min(len(v) for v in jpegs.values())
    return {cam: lerobot_recorder.decode_rgb(v[:n]) for cam, v in jpegs.items()}


def baseline_features() -> dict:
    """The features of the baseline's dataset: the feeder's cameras as videos, and a state
    and action of the sim arm's size."""
    return {
        "observation.state": {"dtype": "float32", "shape": (7,), "names": None},
        "action": {"dtype": "float32", "shape": (7,), "names": None},
        **{
            f"observation.images.{cam}": {
                "dtype": "video",
                "shape": FRAME_SHAPE,
                "names": ["height", "width", "channels"],
            }
            for cam in bench_logger.CAMERAS
        },
    }


def version_tuple(version: str) -> tuple[int, ...]:
    """'0.7.1' -> (0, 7, 1); the leading numbers of each part only ('1rc2' -> 1)."""
    return tuple(int(m.group()) for m in (re.match(r"\d+", p) for p in version.split(".")) if m)


def lerobot_record_create_args(cameras: int) -> dict[str, Any]:
    """The LeRobotDataset.create arguments lerobot-record passes with its default
    settings, for `cameras` cameras: read from the installed LeRobot's own
    DatasetRecordConfig, so the baseline follows whatever version runs the bench."""
    import inspect

    try:
        from lerobot.configs.dataset import DatasetRecordConfig  # 0.6 and later
    except ImportError:
        from lerobot.scripts.lerobot_record import DatasetRecordConfig  # 0.4
    config = DatasetRecordConfig(repo_id="bench/lerobot_record", single_task="bench")
    accepted = inspect.signature(lerobot_adapter.dataset_class().create).parameters
    create_args = {
        arg: getattr(config, field)
        for arg, field in CREATE_ARGS_FROM_RECORD_CONFIG.items()
        if arg in accepted and hasattr(config, field)
    }
    create_args["image_writer_threads"] = config.num_image_writer_threads_per_camera * cameras
    return create_args


@dataclasses.dataclass
class RecorderRun:
    """One run of LeRobot's recorder over the episodes: its seconds and frames per camera."""

    seconds: float
    frames: int


def run_lerobot_recorder(files: list[Path], create: Callable[[], Any]) -> RecorderRun:
    """Seconds LeRobot's own recorder takes for the frames of the episode files: the
    dataset made by `create`, every frame added, each episode saved, then finalized. Each
    episode's frames are decoded before its timed span (the camera's work, not the
    recorder's), one episode at a time to bound memory."""
    elapsed, frames = 0.0, 0
    t0 = time.perf_counter()
    ds = create()
    elapsed += time.perf_counter() - t0
    state = np.zeros(7, dtype=np.float32)
    for path in files:
        images = decoded_frames(path)
        n = min(len(v) for v in images.values())
        t0 = time.perf_counter()
        for i in range(n):
            frame: dict[str, Any] = {"observation.state": state, "action": state, "task": "bench"}
            for cam, imgs in images.items():
                frame[f"observation.images.{cam}"] = imgs[i]
            ds.add_frame(frame)
        ds.save_episode()
        elapsed += time.perf_counter() - t0
        frames += n
        del images
    t0 = time.perf_counter()
    ds.finalize()
    elapsed += time.perf_counter() - t0
    return RecorderRun(elapsed, frames)


@dataclasses.dataclass
class ExportRun:
    """One `teledemo export lerobot`: its wall time (start-up included) and the frames it
    wrote per camera."""

    seconds: float
    frames: int


def export_lerobot(episodes: Path, out: Path, codec: str) -> ExportRun:
    """Time `teledemo export lerobot` of every episode into a new dataset `out`."""
    t0 = time.perf_counter()
    run_ = subprocess.run(
        [
            sys.executable,
            "-m",
            "teledemo.tools.cli",
            "export",
            "lerobot",
            str(episodes),
            "--out",
            str(out),
            "--repo-id",
            f"bench/{codec}",
            "--codec",
            codec,
            "--action",
            "delta",
            "--include-failed",  # the feeder's episodes are not labelled
            "--on-gap",
            "hold",
        ],  # every tick exported: the work does not shrink with jitter
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - t0
    if run_.returncode != 0:
        raise BenchError(f"export with {codec} failed:\n{run_.stderr[-2000:]}", code=1)
    done = re.search(r"exported \d+ episode\(s\), (\d+) frames", run_.stdout)
    return ExportRun(wall, int(done.group(1)) if done else 0)


class Runs:
    """Numbered output folders under `data`, one per run, so no run appends to another's
    dataset."""

    def __init__(self, data: Path):
        self.data, self.count = data, 0

    def next(self, name: str) -> Path:
        self.count += 1
        return self.data / f"{name}-{self.count}"


def run(args: argparse.Namespace) -> tuple[int, dict]:
    if args.pairs < 1:
        raise BenchError("--pairs must be at least 1")
    try:
        dataset_class = lerobot_adapter.dataset_class()
    except lerobot_adapter.LeRobotMissing as exc:
        raise BenchError(f"{exc}; {LEROBOT_HINT}") from exc
    version = lerobot_adapter.version()
    streaming = version_tuple(version) >= STREAMING_SINCE
    data = Path(args.data or tempfile.mkdtemp(prefix="teledemo-bench-export-"))
    episodes = data / "episodes"
    episodes.mkdir(parents=True, exist_ok=True)
    files = bench_logger.record(args.config, args.set, episodes, args.episodes, args.episode_s)
    total_s = sum(episode_duration_s(path) for path in files)
    cameras = len(bench_logger.CAMERAS)
    runs = Runs(data)
    result: dict = {
        "episodes": len(files),
        "episode_s": round(total_s, 2),
        "cameras": cameras,
        "lerobot_version": version,
        "pairs": [],
        "export": {},
    }

    def ours() -> ExportRun:
        done = export_lerobot(episodes, runs.next(f"dataset-{HEADLINE_CODEC}"), HEADLINE_CODEC)
        print(
            f"export lerobot, {HEADLINE_CODEC}: {done.seconds:.1f} s for {total_s:.1f} s "
            f"of episodes ({done.frames} frames a camera)"
        )
        return done

    defaults = lerobot_record_create_args(cameras)

    def baselines() -> dict[str, RecorderRun]:
        out = {
            "lerobot_record_defaults": run_lerobot_recorder(
                files,
                lambda: dataset_class.create(
                    repo_id="bench/lerobot_record",
                    fps=FPS,
                    features=baseline_features(),
                    root=runs.next("lerobot-record"),
                    robot_type="bench",
                    **defaults,
                ),
            )
        }
        print(
            f"baseline, LeRobot {version}'s recorder, lerobot-record defaults: "
            f"{out['lerobot_record_defaults'].seconds:.1f} s"
        )
        if streaming:
            out["lerobot_streaming"] = run_lerobot_recorder(
                files,
                lambda: lerobot_adapter.create(
                    "bench/lerobot_streaming",
                    runs.next("lerobot-streaming"),
                    FPS,
                    baseline_features(),
                    "bench",
                    HEADLINE_CODEC,
                ),
            )
            print(
                f"baseline, LeRobot {version}'s recorder, streaming encoding: "
                f"{out['lerobot_streaming'].seconds:.1f} s"
            )
        return out

    h264 = export_lerobot(episodes, runs.next("dataset-h264"), "h264")
    if args.no_baseline:
        ours_runs = [ours() for _ in range(args.pairs)]
        base_runs: list[dict[str, RecorderRun]] = [{} for _ in ours_runs]
    else:
        ours_runs, base_runs = interleaved(ours, baselines, args.pairs)  # figures of any kind
    for ours_run, base in zip(ours_runs, base_runs, strict=True):
        result["pairs"].append(
            {
                "ours_s": round(ours_run.seconds, 2),
                "ours_frames": ours_run.frames,
                **{f"{name}_s": round(r.seconds, 2) for name, r in base.items()},
                **{f"{name}_frames": r.frames for name, r in base.items()},
            }
        )
    av1_s = statistics.median(r.seconds for r in ours_runs)
    for codec, seconds in (("h264", h264.seconds), (HEADLINE_CODEC, av1_s)):
        result["export"][codec] = {
            "wall_s": round(seconds, 2),
            "ratio_to_duration": round(seconds / total_s, 3),
        }
        print(
            f"export lerobot, {codec}: {seconds:.1f} s for {total_s:.1f} s of episodes: "
            f"{seconds / total_s:.2f}x the duration"
        )

    def median_of(name: str) -> float | None:
        values = [b[name].seconds for b in base_runs if name in b]
        return statistics.median(values) if values else None

    record_s, streaming_s = median_of("lerobot_record_defaults"), median_of("lerobot_streaming")
    if record_s is not None:
        result["baseline_lerobot_record_s"] = round(record_s, 2)
        result["baseline_ratio_to_duration"] = round(record_s / total_s, 3)
    if streaming_s is not None:
        result["baseline_lerobot_streaming_s"] = round(streaming_s, 2)
    figure = (
        f"AV1 export time, {cameras} cameras, {total_s:.0f} s of episodes, median of {args.pairs}"
    )
    result["headlines"] = [
        Headline(
            figure,
            av1_s,
            record_s,
            f"LeRobot {version}'s recorder, lerobot-record defaults "
            f"(streaming_encoding={defaults.get('streaming_encoding')}, PNG frames then video)",
            "<= 0.75",
            "s",
        ),
        Headline(
            figure,
            av1_s,
            streaming_s,
            f"LeRobot {version}'s recorder, streaming encoding, our encoder settings"
            if streaming
            else f"LeRobot 0.7.1's streaming recorder: not measured under LeRobot {version} (.venv312)",
            "<= 1.15",
            "s",
        ),
    ]
    return 0, result
