"""A teledemo checkpoint served by LeRobot's policy server (`lerobot-policy-server`, LeRobot
0.7 and newer), and the rig's client for it.

The server and the client state the same contract: the observation features with their
component names (the export's names, so the rig builds the vectors it was trained on),
the action with its names, the fps and one semantics string. `server_config()` writes it
for the server from the checkpoint's files; `RemotePolicy` reads it back from the
server's descriptor, so the rig needs no copy of the checkpoint. Observations go out as
raw arrays (float32 vectors, uint8 HWC images), action chunks come back, and the
processors (normalization) run on the server. Heavy imports happen in RemotePolicy, not
at import.
"""

from __future__ import annotations

import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from teledemo.common import lerobot_adapter, policy_features
from teledemo.common.lerobot_policy import Checkpoint, PolicyError

SEMANTICS = "teledemo/v1"
"""The convention both sides name: teledemo's export names, units and image layout."""
SERVER_MIN_VERSION = "0.7"


def feature_specs(checkpoint: Checkpoint) -> tuple[list[dict], dict]:
    """The checkpoint's observation features and its action as LeRobot FeatureSpec fields:
    vectors float32 with their component names, cameras uint8 HWC RGB."""
    specs = []
    for key in checkpoint.inputs:
        ft = checkpoint.features[key]
        shape = [int(n) for n in ft["shape"]]
        if ft["dtype"] in ("video", "image"):
            spec = dict(name=key, shape=shape, dtype="uint8", kind="rgb", names=[])
        else:
            spec = dict(name=key, shape=shape, dtype="float32", names=checkpoint.names(key))
        specs.append({**spec, "semantics": SEMANTICS})
    action = checkpoint.features[policy_features.ACTION]
    action_spec = dict(
        name=policy_features.ACTION,
        shape=[int(n) for n in action["shape"]],
        dtype="float32",
        names=checkpoint.names(policy_features.ACTION),
        semantics=SEMANTICS,
    )
    return specs, action_spec


def server_config(
    checkpoint: Checkpoint,
    deployment: str,
    listen: list[str],
    torch_device: str = "cpu",
    robot_type: str = "",
) -> dict[str, Any]:
    """`lerobot-policy-server --config_path` contents (LeRobot's ServerConfig) serving this
    checkpoint as `deployment`, listening on these Zenoh endpoints."""
    specs, action = feature_specs(checkpoint)
    return {
        "deployment": deployment,
        "model": {"repo_or_path": str(Path(checkpoint.path).resolve()), "device": torch_device},
        "execution": {"supported_modes": ["chunk"], "action_fps": checkpoint.fps},
        "zenoh": {"mode": "peer", "listen_endpoints": list(listen)},
        "semantics": SEMANTICS,
        "robot_type": robot_type,
        "features": specs,
        "action_feature": action,
    }


def checkpoint_from_contract(where: str, capabilities: Any) -> Checkpoint:
    """A Checkpoint (for ObservationBuilder) from a server's advertised capabilities."""
    features: dict[str, dict] = {}
    for spec in (*capabilities.features, capabilities.action_feature):
        dtype = "video" if spec.kind == "rgb" else spec.dtype
        features[spec.name] = {"dtype": dtype, "shape": list(spec.shape), "names": list(spec.names)}
    return Checkpoint(
        path=Path(where),
        policy_type="served",
        features=features,
        fps=1.0 / capabilities.action_interval,
        trained_with="",
        chunk_size=int(capabilities.prediction_steps),
        n_action_steps=int(capabilities.execution_steps),
    )


def _contract(capabilities: Any) -> tuple:
    return (capabilities.features, capabilities.action_feature, capabilities.action_interval)


def _client_classes() -> Any:
    try:
        from lerobot import inference, remote_inference
    except ImportError as exc:
        raise PolicyError(
            f"policy.server needs LeRobot {SERVER_MIN_VERSION} or newer (its policy server); "
            f"this is LeRobot {lerobot_adapter.version()}: run the policy in the rig with "
            f"policy.path instead ({exc})"
        ) from exc
    return inference, remote_inference


class RemotePolicy:
    """A policy on a LeRobot policy server, with lerobot_policy.Policy's interface:
    `reset()` at each episode start and handback, `act(observation)` once a tick. It asks
    for a chunk when the last one is used up, and plays it one action a tick.

    A server serves one session at a time, and a session that fails (an inference past
    the server's deadline, a server restart) does not recover: the step is dropped (a
    ValueError), the session closed, and the next step opens a new one, with the same
    contract or a PolicyError."""

    def __init__(self, deployment: str, endpoint: str, timeout_s: float = 20.0):
        self._inference, self._remote = _client_classes()
        from lerobot import transport

        self._lost = (TimeoutError, ConnectionError, transport.TransportError, ValueError)
        """What ends a session: the client's timeouts, a lost server, a refused request
        (LeRobot's ProtocolError is a ValueError)."""
        self.where = f"{deployment}@{endpoint}"
        self.deployment, self.endpoint, self.timeout_s = deployment, endpoint, timeout_s
        self._contract: tuple | None = None
        """The first session's features, action and interval: a new session must match."""
        self.client = self._open()
        caps = self.client.capabilities
        self.checkpoint = checkpoint_from_contract(self.where, caps)
        self._contract = _contract(caps)
        self.identity = str(self.client.artifact_identity)
        """The server's artifact identity: sha256 of the checkpoint's files and settings."""
        self._queue: list[np.ndarray] = []

    def _open(self) -> Any:
        """Connect and admit one session. A client that just left holds the server's one
        session until the server's idle timeout: admission is retried past it."""
        config = self._inference.RemoteInferenceConfig(
            endpoint=self.endpoint,
            deployment=self.deployment,
            semantics=SEMANTICS,
            mode="chunk",
            chunk_merge="append",
            handshake_timeout_s=self.timeout_s,
        )
        try:
            client = self._remote.RemoteClient.connect(config)
        except Exception as exc:  # ConnectionError, TimeoutError, ProtocolError
            raise PolicyError(f"policy server {self.where}: {exc}") from exc
        caps = client.capabilities
        if self._contract is not None and self._contract != _contract(caps):
            client.close()
            raise PolicyError(f"policy server {self.where}: now serves another contract")
        idle = float(client.descriptor.get("limits", {}).get("idle_timeout_s", 10.0))
        deadline = time.monotonic() + max(self.timeout_s, idle + 5.0)
        while True:
            try:
                client.admit(
                    features=tuple(caps.features),
                    action_feature=caps.action_feature,
                    semantics=SEMANTICS,
                    action_interval=caps.action_interval,
                    mode="chunk",
                )
                return client
            except self._remote.AdmissionDeniedError as exc:
                if time.monotonic() > deadline:
                    client.close()
                    raise PolicyError(f"policy server {self.where}: busy: {exc}") from exc
                time.sleep(0.5)
            except Exception as exc:
                client.close()
                raise PolicyError(f"policy server {self.where}: refused the rig: {exc}") from exc

    def _drop_session(self) -> None:
        if self.client is not None:
            self.close()
        self.client = None

    def reset(self) -> None:
        """Drop the queued actions and the server's history for this session."""
        self._queue = []
        if self.client is None:
            return  # the next session starts fresh
        try:
            self.client.control("reset", self.client.generation + 1)
        except self._lost:
            self._drop_session()

    def act(self, observation: dict[str, np.ndarray], task: str = "") -> np.ndarray:
        """One action (float32, the dataset's action names) for one observation."""
        if not self._queue:
            self._queue = list(self._chunk(observation, task))
        return self._queue.pop(0)

    def _chunk(self, observation: dict[str, np.ndarray], task: str) -> np.ndarray:
        inf = self._inference
        from lerobot.policies import QueueSnapshot

        if self.client is None:
            try:
                self.client = self._open()
            except PolicyError as exc:
                raise ValueError(str(exc)) from exc  # a dropped step; tried again next step
        generation = self.client.generation
        request = inf.ChunkRequest(
            observation=inf.ObservationSnapshot(
                features=observation,
                capture_time=time.monotonic(),
                task=task,
                observation_id=uuid.uuid4().hex,
            ),
            continuation=QueueSnapshot(generation, 0, 0, None, None, ()),
            request_id=uuid.uuid4().hex,
            generation=generation,
            mode=inf.ExecutionMode.CHUNK,
            delay=0,
            submitted_at=time.monotonic(),
        )
        try:
            chunk = self.client.infer(request)
        except self._lost as exc:
            self._drop_session()
            raise ValueError(f"policy server {self.where}: {exc}; a new session next step") from exc
        return chunk.canonical_actions.numpy().astype(np.float32)

    def close(self) -> None:
        try:
            if self.client is not None:
                self.client.close()
        except Exception:  # the server already gone: nothing to release
            pass
