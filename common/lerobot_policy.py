"""A trained LeRobot policy, loaded and stepped with LeRobot's own API: the one place where
its versions differ for running a policy.
- Loading is the same in 0.4.4 and 0.7.1: `PreTrainedConfig.from_pretrained` (once the
  policy types are registered by importing `lerobot.policies`), the policy class's
  `from_pretrained`, and `make_pre_post_processors(..., pretrained_path=...)`, which loads
  the normalizer saved with the checkpoint (no dataset needed).
- One tick is `predict_action`: `lerobot.utils.control_utils` in 0.4.4,
  `lerobot.common.control_utils` in 0.7.1. It runs the policy's `select_action`, which
  keeps LeRobot's action queue: a chunk is predicted every `n_action_steps` calls.
- A checkpoint saved by a newer LeRobot may not parse in an older one (0.7.1 adds config
  keys 0.4.4 rejects): that is a PolicyError naming both versions, not a traceback.
Heavy imports (torch, lerobot) happen in `load()`, not at import."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from teledemo.common import lerobot_adapter, policy_features


class PolicyError(Exception):
    """A checkpoint that cannot be loaded or run here, said in one line."""


@dataclasses.dataclass
class Checkpoint:
    """What a checkpoint folder says about itself, read without torch."""

    path: Path
    policy_type: str
    features: dict
    """Feature key -> dtype, shape and names (policy_features.read_features)."""
    fps: float
    trained_with: str
    """The LeRobot version that trained it, where known ('' if not)."""
    chunk_size: int
    n_action_steps: int

    @property
    def inputs(self) -> list[str]:
        return [k for k in self.features if k.startswith("observation.")]

    def names(self, key: str) -> list[str]:
        names = self.features[key].get("names")
        return list(names) if isinstance(names, list) else []


def read_checkpoint(path: Path) -> Checkpoint:
    """The checkpoint's type, features with their names, fps and chunking, from its files."""
    path = Path(path)
    config_file = path / "config.json"
    if not config_file.exists():
        hint = ""
        if (path / "checkpoints").is_dir():
            hint = f" (a training folder: try {path}/checkpoints/last/pretrained_model)"
        raise PolicyError(f"{path}: not a LeRobot checkpoint, it has no config.json{hint}")
    try:
        config = json.loads(config_file.read_text())
        saved = policy_features.read_features(path)
        features, fps = saved["features"], float(saved["fps"])
    except (ValueError, KeyError, TypeError) as exc:  # JSONDecodeError is a ValueError
        raise PolicyError(f"{path}: its config or feature names cannot be read: {exc}") from exc
    for key, ft in config.get("input_features", {}).items():
        if key not in features:
            raise PolicyError(f"{path}: the policy takes {key}, which its dataset's features lack")
        shape = list(features[key]["shape"])
        if features[key]["dtype"] in ("video", "image") and len(shape) == 3:
            shape = [shape[2], shape[0], shape[1]]  # the dataset's HWC, the policy's CHW
        if shape != list(ft["shape"]):
            raise PolicyError(
                f"{path}: {key} has shape {ft['shape']} in the policy, "
                f"{features[key]['shape']} in its dataset's features"
            )
    inputs = set(config.get("input_features", {})) | {"action"}
    return Checkpoint(
        path=path,
        policy_type=config.get("type", ""),
        features={k: v for k, v in features.items() if k in inputs},
        fps=fps,
        trained_with=saved.get("lerobot_version", ""),
        chunk_size=int(config.get("chunk_size", 1)),
        n_action_steps=int(config.get("n_action_steps", 1)),
    )


def weights_sha256(checkpoint: Path) -> str:
    """The sha256 of the checkpoint's weights file (model.safetensors)."""
    digest = hashlib.sha256()
    with open(Path(checkpoint) / "model.safetensors", "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _predict_action() -> Any:
    try:
        from lerobot.common.control_utils import predict_action  # 0.7
    except ImportError:
        from lerobot.utils.control_utils import predict_action  # 0.4
    return predict_action


class Policy:
    """A loaded policy: `reset()` at each episode start and handback, `act(observation)`
    once a tick at the checkpoint's fps."""

    def __init__(self, checkpoint: Checkpoint, device: str = "cpu"):
        self.checkpoint = checkpoint
        try:
            import lerobot.policies  # noqa: F401  (registers the policy types)
            import torch
            from lerobot.configs.policies import PreTrainedConfig
            from lerobot.policies.factory import get_policy_class, make_pre_post_processors
        except ImportError as exc:
            raise lerobot_adapter.LeRobotMissing(
                f"the lerobot package is not installed ({exc}); {lerobot_adapter.INSTALL_HINT}"
            ) from exc
        path = str(checkpoint.path)
        here = lerobot_adapter.version()
        try:
            config = PreTrainedConfig.from_pretrained(path)
        except Exception as exc:  # draccus raises its own errors for unknown keys
            trained = checkpoint.trained_with or "another version"
            raise PolicyError(
                f"{path}: LeRobot {here} cannot read this checkpoint's config (trained with "
                f"LeRobot {trained}; train and roll out with the same version): "
                f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
            ) from exc
        config.device = device
        try:
            self.device = torch.device(device)
            self.policy = get_policy_class(config.type).from_pretrained(path, config=config)
            self.policy.eval()
            self.pre, self.post = make_pre_post_processors(
                config,
                pretrained_path=path,
                preprocessor_overrides={"device_processor": {"device": device}},
            )
        except Exception as exc:  # missing weights, a device torch lacks, a bad processor
            raise PolicyError(f"{path}: LeRobot {here} cannot load it on {device}: {exc}") from exc
        self._predict = _predict_action()
        self.where = str(checkpoint.path.resolve())
        """What the episode metadata names as the policy: the checkpoint folder."""
        self.identity = weights_sha256(checkpoint.path)

    def reset(self) -> None:
        """Forget the queued actions and any history: a new episode, or a handback."""
        self.policy.reset()
        self.pre.reset()
        self.post.reset()

    def act(self, observation: dict[str, np.ndarray], task: str = "") -> np.ndarray:
        """One action (float32, the dataset's action names) for one observation: float32
        vectors and uint8 HWC images, keyed as the checkpoint's features."""
        action = self._predict(
            observation, self.policy, self.device, self.pre, self.post, False, task or None, None
        )
        return np.asarray(action.detach().cpu().numpy(), dtype=np.float32).reshape(-1)

    def close(self) -> None:
        """Nothing held outside this process (RemotePolicy's interface)."""
