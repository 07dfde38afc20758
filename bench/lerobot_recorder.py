"""LeRobot's own recorder as a baseline, on the frames of one recorded episode.

`bench export` runs it in its own interpreter (whatever LeRobot that venv has) and times
lerobot-record's defaults end to end. `bench rig` runs it under the LeRobot 0.7.1 venv
(Python 3.12), as a subprocess:

    python -m teledemo.bench.lerobot_recorder EPISODE.mcap ROOT OUT.json

which feeds the episode's frames to `add_frame` at the episode's rate and length, the way
lerobot-record's loop does (one frame a period, the latest from each camera), with
streaming encoding on and LeRobot's default encoder (libsvtav1, as `teledemo export`'s
default), and writes to OUT how long `save_episode()` then took: the wait that
lerobot-record imposes between two episodes.
"""

from __future__ import annotations

import argparse
import bisect
import importlib.metadata
import json
import time
from pathlib import Path

import numpy as np

from teledemo.common.episode_file import EpisodeFile

STATE_DIM = 7
"""observation.state and action: the sim arm's 7 joint positions (zeros: the videos are
what the recorder spends its time on)."""


def camera_jpegs(
    path: Path, topics: list[str] | None = None
) -> tuple[dict[str, list[int]], dict[str, list[bytes]]]:
    """Capture stamps and JPEG bytes of every frame, by camera name, in log-time order;
    `topics` picks cameras (default: all the episode has)."""
    stamps: dict[str, list[int]] = {}
    jpegs: dict[str, list[bytes]] = {}
    with EpisodeFile(path) as ep:
        for frame in ep.frames(topics):
            stamps.setdefault(frame.camera, []).append(frame.stamp_ns)
            jpegs.setdefault(frame.camera, []).append(frame.jpeg)
    return stamps, jpegs


def decode_rgb(jpegs: list[bytes]) -> list[np.ndarray]:
    """RGB HxWx3 uint8 images, as a LeRobot camera returns them; decoded up front, since
    decoding is the camera's work, not the recorder's."""
    import cv2

    return [
        cv2.cvtColor(cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        for j in jpegs
    ]


def video_features(cameras: list[str], height: int = 480, width: int = 640) -> dict:
    """LeRobot features: a state, an action and one video per camera."""
    return {
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        **{
            f"observation.images.{cam}": {
                "dtype": "video",
                "shape": (height, width, 3),
                "names": ["height", "width", "channels"],
            }
            for cam in cameras
        },
    }


def add_frames(dataset, images: dict[str, list[np.ndarray]], fps: float | None) -> list[float]:
    """One `add_frame` per tick, each camera's i-th image at tick i; paced at `fps` from
    absolute deadlines as lerobot-record's loop is (None: as fast as it goes). The
    seconds each add_frame took."""
    zeros = np.zeros(STATE_DIM, dtype=np.float32)
    ticks = min(len(v) for v in images.values())
    took = []
    start = time.perf_counter()
    for i in range(ticks):
        if fps is not None:
            time.sleep(max(0.0, start + i / fps - time.perf_counter()))
        frame = {"observation.state": zeros, "action": zeros, "task": "bench"}
        for cam, imgs in images.items():
            frame[f"observation.images.{cam}"] = imgs[i]
        t0 = time.perf_counter()
        dataset.add_frame(frame)
        took.append(time.perf_counter() - t0)
    return took


def latest_at_ticks(stamps: list[int], start_ns: int, ticks: int, fps: float) -> list[int]:
    """For each tick of an episode recorded at `fps` from `start_ns`, the index of the
    camera's latest frame captured by then (its first before its first frame): what a
    recorder that reads the latest frame each period gets."""
    return [
        max(bisect.bisect_right(stamps, start_ns + round(i * 1e9 / fps)) - 1, 0)
        for i in range(ticks)
    ]


def episode_ticks(path: Path, fps: float) -> tuple[dict[str, list[np.ndarray]], float]:
    """The episode's frames on a `fps` grid over its duration, by camera (one image a
    tick, the latest captured; repeated images are the same array), and its duration."""
    with EpisodeFile(path) as ep:
        meta = ep.require_episode()
    start, end = int(meta["start_time_ns"]), int(meta["end_time_ns"])
    duration = (end - start) / 1e9
    ticks = max(1, round(duration * fps))
    stamps, jpegs = camera_jpegs(path)
    images = {}
    for cam in stamps:
        by_stamp = sorted(zip(stamps[cam], jpegs[cam], strict=True), key=lambda f: f[0])
        picks = latest_at_ticks([stamp for stamp, _ in by_stamp], start, ticks, fps)
        used = sorted(set(picks))
        decoded = dict(zip(used, decode_rgb([by_stamp[i][1] for i in used]), strict=True))
        images[cam] = [decoded[i] for i in picks]
    return images, duration


def streaming_save_wait(path: Path, root: Path, fps: int = 30) -> dict:
    """LeRobot 0.6+ as lerobot-record sets it up with `--dataset.streaming_encoding=true`
    (its default encoder, 4 image-writer threads per camera), fed one recorded episode at
    `fps`: the seconds `save_episode()` took, the add_frame times, and the frames its
    encoder dropped (a full queue drops, lerobot-record's default)."""
    from lerobot.configs import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from teledemo.common.lerobot_adapter import short_videos

    images, duration = episode_ticks(path, fps)
    encoder = RGBEncoderConfig()  # LeRobot's default: libsvtav1
    height, width = next(iter(images.values()))[0].shape[:2]
    dataset = LeRobotDataset.create(
        repo_id="bench/lerobot_record_streaming",
        fps=fps,
        features=video_features(sorted(images), height, width),
        root=root,
        robot_type="bench",
        use_videos=True,
        image_writer_threads=4 * len(images),
        rgb_encoder=encoder,
        streaming_encoding=True,
    )
    took = add_frames(dataset, images, fps)
    t0 = time.perf_counter()
    dataset.save_episode()
    save_s = time.perf_counter() - t0
    dataset.finalize()
    ms = np.array(took) * 1e3
    return {
        "lerobot": importlib.metadata.version("lerobot"),
        "encoder": f"{encoder.vcodec} preset {encoder.preset}",
        "episode_s": duration,
        "frames": len(took),
        "save_episode_s": save_s,
        "add_frame_p50_ms": float(np.percentile(ms, 50)),
        "add_frame_p99_ms": float(np.percentile(ms, 99)),
        "short_videos": short_videos("bench/lerobot_record_streaming", root, fps, 0),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("episode", type=Path, help="a recorded episode (MCAP)")
    parser.add_argument("root", type=Path, help="where the LeRobot dataset goes (must not exist)")
    parser.add_argument("out", type=Path, help="where the figures go (JSON)")
    parser.add_argument("--fps", type=int, default=30, help="the rate of add_frame (default 30)")
    args = parser.parse_args()
    args.out.write_text(json.dumps(streaming_save_wait(args.episode, args.root, args.fps)))


if __name__ == "__main__":
    main()
