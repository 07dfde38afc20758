"""The one place where LeRobot versions differ for us: 0.4.4 (Python 3.11) takes
`vcodec=`, 0.6.x (Python 3.12+) takes `rgb_encoder=RGBEncoderConfig(vcodec=...)`.
Both get streaming encoding when they have it: frames go to the encoder as they are
added, with no PNG round-trip and no wait in save_episode().
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any

INSTALL_HINT = "install it with: pip install -e '.[lerobot]' (from the teledemo checkout)"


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
