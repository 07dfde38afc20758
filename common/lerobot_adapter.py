"""The one place where LeRobot versions differ for us:
- 0.4.4 (Python 3.11) takes `vcodec=`, 0.6 and later (Python 3.12+)
  `rgb_encoder=RGBEncoderConfig(vcodec=...)`;
- `hw_to_dataset_features` is in `lerobot.datasets.utils` in 0.4.4 and in
  `lerobot.utils.feature_utils` from 0.5.
Both get streaming encoding: frames go to the encoder as they are added, with no PNG
round-trip and no wait in save_episode(). An export is not live capture, so a frame waits
for the encoder rather than being dropped where the version lets us say so
(`encoder_drop_on_full=False`); and each camera's encoder runs on one thread, since three
encoders that each spread over every core spend their time contending for them.
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any

INSTALL_HINT = "install it with: pip install -e '.[lerobot]' (from the teledemo checkout)"


ENCODER_THREADS = 1
"""Threads per camera encoder: one each, the cameras' encoders side by side use the cores."""
ENCODER_QUEUE_FRAMES = 240
"""Frames each camera's streaming encoder may hold (8 s at 30 fps, about 220 MB at
640x480) in LeRobot 0.4.x, which drops frames past its queue instead of waiting: a busy
machine then gets a slower export instead of a refused one."""


class LeRobotMissing(ImportError):
    pass


def dataset_class() -> Any:
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ImportError as exc:
        raise LeRobotMissing(
            f"the lerobot package is not installed ({exc}); {INSTALL_HINT}"
        ) from exc
    return LeRobotDataset


def version() -> str:
    try:
        from importlib.metadata import version as v

        return v("lerobot")
    except Exception:
        return "unknown"


def _encoder_kwargs(func: Any, codec: str) -> dict:
    params = inspect.signature(func).parameters
    kwargs: dict[str, Any] = {}
    if "rgb_encoder" in params:  # 0.6.x
        from lerobot.configs import RGBEncoderConfig

        kwargs["rgb_encoder"] = RGBEncoderConfig(vcodec=codec)
    elif "vcodec" in params:  # 0.4.x
        kwargs["vcodec"] = codec
    if "streaming_encoding" in params:
        kwargs["streaming_encoding"] = True
    if "encoder_drop_on_full" in params:
        kwargs["encoder_drop_on_full"] = False
    elif "encoder_queue_maxsize" in params:  # 0.4.x drops frames once its queue is full
        kwargs["encoder_queue_maxsize"] = ENCODER_QUEUE_FRAMES
    if "encoder_threads" in params:
        kwargs["encoder_threads"] = ENCODER_THREADS
    return kwargs


def create(
    repo_id: str,
    root: Path,
    fps: int,
    features: dict,
    robot_type: str,
    codec: str,
) -> Any:
    cls = dataset_class()
    return cls.create(
        repo_id=repo_id,
        fps=fps,
        features=features,
        root=root,
        robot_type=robot_type,
        use_videos=True,
        **_encoder_kwargs(cls.create, codec),
    )


def open_for_append(repo_id: str, root: Path, codec: str) -> Any:
    cls = dataset_class()
    return cls(repo_id, root=root, **_encoder_kwargs(cls.__init__, codec))


def hw_to_dataset_features() -> Any:
    """LeRobot's hw_to_dataset_features, wherever this version keeps it."""
    try:
        from lerobot.utils.feature_utils import hw_to_dataset_features  # 0.5 and later
    except ImportError:
        from lerobot.datasets.utils import hw_to_dataset_features  # 0.4
    return hw_to_dataset_features


def short_videos(repo_id: str, root: Path, fps: int, first_episode: int) -> list[str]:
    """Every episode from `first_episode` on whose video of some camera holds fewer frames
    than its length (a streaming encoder that dropped frames), as 'episode N: KEY has F
    of L frames'. Read from the dataset's own episode metadata, as LeRobot's loader reads it."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(repo_id, root=root)
    short = []
    for row in meta.episodes:
        if row["episode_index"] < first_episode:
            continue
        for key in meta.video_keys:
            span = row[f"videos/{key}/to_timestamp"] - row[f"videos/{key}/from_timestamp"]
            frames = round(span * fps)
            if frames < row["length"]:
                short.append(
                    f"episode {row['episode_index']}: {key} has {frames} of {row['length']} frames"
                )
    return short
