"""The vectors and images a policy sees, built one way for both sides: the export writes them
into the dataset, and the policy device builds them live from the bus, so a trained policy
gets at run time exactly the names, order and resolution it learned from."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

POSE_FIELDS = ("x", "y", "z", "qw", "qx", "qy", "qz")
"""A body's pose in observation.environment_state: position (m), then its unit quaternion."""

TASK_BODIES = ("cube", "bin")
"""The sim task's bodies its success depends on (sim_robot's object_body and goal_body)."""

STATE = "observation.state"
ENVIRONMENT_STATE = "observation.environment_state"
IMAGES = "observation.images."
ACTION = "action"


def environment_state_names(bodies: tuple[str, ...] | list[str]) -> list[str]:
    """`cube.x, cube.y, ..., cube.qz, bin.x, ...`: each body's pose fields, in order."""
    return [f"{body}.{field}" for body in bodies for field in POSE_FIELDS]


def bodies_of(names: list[str]) -> list[str]:
    """The bodies an environment state's names are made of, in order (the inverse of
    environment_state_names); a ValueError for names that are not whole poses."""
    bodies = list(dict.fromkeys(name.rsplit(".", 1)[0] for name in names))
    if environment_state_names(bodies) != list(names):
        raise ValueError(f"{ENVIRONMENT_STATE} names {names} are not whole body poses")
    return bodies


def body_rows(recorded: list[str], bodies: list[str] | tuple[str, ...], where: str) -> list[int]:
    """The index of each of `bodies` among the `recorded` scene frame names; a ValueError
    naming the missing ones and what the scene has."""
    missing = [b for b in bodies if b not in recorded]
    if missing:
        raise ValueError(
            f"{where}: the scene has no {', '.join(missing)} (its bodies: {', '.join(recorded)})"
        )
    return [recorded.index(b) for b in bodies]


def environment_state(poses: np.ndarray, rows: list[int]) -> np.ndarray:
    """The environment state from one scene's poses (N x 7, x y z qw qx qy qz per body):
    the chosen rows, flattened, float32."""
    return np.asarray(poses, dtype=np.float32)[rows].reshape(-1)


def parse_image_size(text: str) -> tuple[int, int]:
    """'WxH' -> (width, height)."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m or not int(m.group(1)) or not int(m.group(2)):
        raise ValueError(f"{text!r} is not WIDTHxHEIGHT (for example 160x120)")
    return int(m.group(1)), int(m.group(2))


def jpeg_to_rgb(jpeg: bytes) -> np.ndarray | None:
    """A JPEG as a contiguous HxWx3 uint8 RGB array (None if it is not one), the layout
    LeRobot takes as it is. OpenCV 4.11 and later decode straight to RGB
    (IMREAD_COLOR_RGB); older ones decode to BGR, then swap the channels: the same pixels
    either way."""
    import cv2

    rgb_flag = getattr(cv2, "IMREAD_COLOR_RGB", None)
    data = np.frombuffer(jpeg, np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_COLOR if rgb_flag is None else rgb_flag)
    if image is None or rgb_flag is not None:
        return image
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def resize_rgb(image: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    """The HxWx3 uint8 image at `size` (width, height), by area averaging (what OpenCV
    advises for shrinking), or as it is when `size` is None or already its size."""
    if size is None or (image.shape[1], image.shape[0]) == tuple(size):
        return image
    import cv2

    return cv2.resize(image, tuple(size), interpolation=cv2.INTER_AREA)


FEATURES_FILE = "teledemo_features.json"
"""Beside a checkpoint: the dataset's feature names, fps and image sizes (a checkpoint's own
config holds only types and shapes)."""


def policy_inputs_and_action(features: dict) -> dict:
    """A dataset's observation features and its action, with dtype, shape and names."""
    return {
        key: {"dtype": ft["dtype"], "shape": list(ft["shape"]), "names": ft.get("names")}
        for key, ft in features.items()
        if key.startswith("observation.") or key == ACTION
    }


def write_features(checkpoint: Path, info: dict, dataset: str, lerobot_version: str) -> Path:
    """Save the dataset's features (from its meta/info.json) beside `checkpoint`."""
    features = policy_inputs_and_action(info["features"])
    path = checkpoint / FEATURES_FILE
    body = {
        "fps": info["fps"],
        "robot_type": info.get("robot_type"),
        "dataset": dataset,
        "lerobot_version": lerobot_version,
        "features": features,
    }
    path.write_text(json.dumps(body, indent=1) + "\n")
    return path


def read_features(checkpoint: Path) -> dict:
    """The features a checkpoint was trained on, with their names: the file beside it
    (teledemo train writes it), else the dataset its train_config.json names. A
    ValueError says where it looked."""
    beside = checkpoint / FEATURES_FILE
    if beside.exists():
        return json.loads(beside.read_text())
    train_config = checkpoint / "train_config.json"
    root = None
    if train_config.exists():
        root = (json.loads(train_config.read_text()).get("dataset") or {}).get("root")
    info = Path(root) / "meta" / "info.json" if root else None
    if info is None or not info.exists():
        raise ValueError(
            f"{checkpoint}: no {FEATURES_FILE} beside it, and its train_config.json names no "
            f"dataset here ({info or 'no dataset.root'}): train it with `teledemo train`, or "
            "copy the dataset's meta/info.json features into "
            f"{beside}"
        )
    body = json.loads(info.read_text())
    return {
        "fps": body["fps"],
        "robot_type": body.get("robot_type"),
        "dataset": root,
        "features": policy_inputs_and_action(body["features"]),
    }
