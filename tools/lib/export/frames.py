"""The pixels: each kept tick's JPEG decoded to the RGB array LeRobot's writer takes,
streamed from the file."""

from __future__ import annotations

import concurrent.futures
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from teledemo.common import policy_features
from teledemo.common.episode_file import EpisodeFile, EpisodeFileError, Frame
from teledemo.tools.lib.export.plan import Plan
from teledemo.tools.lib.export.streams import BadEpisode, Camera, Streams


def decode_jpeg(frame: Frame, camera: Camera, size: tuple[int, int] | None = None) -> np.ndarray:
    """The frame as HxWx3 uint8 RGB (policy_features.jpeg_to_rgb), resized to `size`
    (width, height) if given."""
    image = policy_features.jpeg_to_rgb(frame.jpeg)
    if image is None:
        raise BadEpisode(f"{frame.topic}: the frame at {frame.stamp_ns} is not a readable JPEG")
    if image.shape[:2] != (camera.height, camera.width):
        raise BadEpisode(
            f"{frame.topic}: a {image.shape[1]}x{image.shape[0]} frame among "
            f"{camera.width}x{camera.height} ones (the camera changed size)"
        )
    return policy_features.resize_rgb(image, size)


def frames(
    path: Path,
    streams: Streams,
    plan: Plan,
    pool: concurrent.futures.Executor,
    size: tuple[int, int] | None = None,
) -> Iterator[dict[str, np.ndarray]]:
    """The RGB images of every kept tick, in order, streamed from the file: frames are
    decoded (and resized to `size`) on the pool as they are read, and let go once their
    last tick is out. An export without cameras gets an empty dict per tick."""
    if not streams.cameras:
        yield from ({} for _ in plan.ticks)
        return
    uses: dict[tuple[str, int], list[int]] = {}
    for name, stamps in plan.frame_stamps.items():
        for k, stamp in enumerate(stamps):
            uses.setdefault((name, int(stamp)), []).append(k)
    cameras = {c.topic: c for c in streams.cameras}
    slots: dict[int, dict[str, concurrent.futures.Future]] = {}
    n_cams = len(streams.cameras)
    next_tick = 0
    try:
        with EpisodeFile(path) as ep:
            for frame in ep.frames(list(cameras)):
                camera = cameras[frame.topic]
                ticks = uses.pop((camera.name, frame.stamp_ns), None)
                if not ticks:
                    continue
                future = pool.submit(decode_jpeg, frame, camera, size)
                for k in ticks:
                    slots.setdefault(k, {})[camera.name] = future
                while next_tick in slots and len(slots[next_tick]) == n_cams:
                    yield {n: fut.result() for n, fut in slots.pop(next_tick).items()}
                    next_tick += 1
    except EpisodeFileError as exc:
        raise BadEpisode(str(exc)) from exc
    if next_tick != len(plan.ticks):
        raise BadEpisode(f"{path}: {len(plan.ticks) - next_tick} ticks lost their frames")
