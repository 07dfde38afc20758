"""What a small policy learns from on a CPU: the export with the environment state, fewer
cameras or none, smaller videos; and the training recipe, run by LeRobot's lerobot-train."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from teledemo.common import lerobot_policy, policy_features

from .harness import cli

pytestmark = [pytest.mark.lerobot, pytest.mark.slow]
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def recorded_poses(path: Path, body: str) -> tuple[np.ndarray, np.ndarray]:
    """The body's recorded poses on /tf (x y z qw qx qy qz) and their stamps, read here."""
    stamps, poses = [], []
    decoders = DecoderFactory()
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(topics=["/tf"]):
            tf = decoders.decoder_for(channel.message_encoding, schema)(message.data)
            (t,) = [t for t in tf.transforms if t.child_frame_id == body]
            stamps.append(message.publish_time)
            poses.append(
                [
                    t.translation.x,
                    t.translation.y,
                    t.translation.z,
                    t.rotation.w,
                    t.rotation.x,
                    t.rotation.y,
                    t.rotation.z,
                ]
            )
    order = np.argsort(stamps)
    return np.array(stamps)[order], np.array(poses)[order]


def load(root: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("test/policy", root=root)


def test_the_environment_state_is_the_recorded_scene_at_each_tick(scripted_episodes, state_export):
    info = json.loads((state_export / "meta" / "info.json").read_text())
    env = info["features"]["observation.environment_state"]
    assert env["names"] == policy_features.environment_state_names(["cube", "bin"])
    assert not [k for k in info["features"] if k.startswith("observation.images.")]
    ds = load(state_export)
    sidecar = [json.loads(line) for line in (state_export / "meta/teledemo_episodes.jsonl").open()]
    for record in sidecar:
        assert record["environment_bodies"] == ["cube", "bin"]
        stamps, cube = recorded_poses(Path(record["source"]), "cube")
        frames = [
            i for i in range(len(ds)) if int(ds[i]["episode_index"]) == record["episode_index"]
        ]
        assert len(frames) == record["frames"] == record["grid_ticks"]  # no camera: no gap
        for k in (0, len(frames) // 2, len(frames) - 1):
            tick = record["first_tick_ns"] + k * 1e9 / info["fps"]
            want = [np.interp(tick, stamps, cube[:, c]) for c in range(3)]
            got = ds[frames[k]]["observation.environment_state"].numpy()
            assert np.allclose(got[:3], want, atol=1e-5), (k, got[:3], want)
            assert abs(np.linalg.norm(got[3:7]) - 1) < 1e-4  # a unit quaternion


def test_chosen_cameras_at_a_smaller_size(scripted_episodes, tmp_path):
    out = tmp_path / "small"
    run = cli(
        "export",
        "lerobot",
        str(scripted_episodes.data),
        "--out",
        str(out),
        "--repo-id",
        "test/policy",
        "--cameras",
        "front",
        "--image-size",
        "96x72",
    )
    assert run.returncode == 0, run.stderr[-3000:]
    ds = load(out)
    keys = [k for k in ds.meta.features if k.startswith("observation.images.")]
    assert keys == ["observation.images.front"]
    assert tuple(ds[0]["observation.images.front"].shape) == (3, 72, 96)


def test_a_camera_not_recorded_is_named_with_those_that_were(scripted_episodes, tmp_path):
    run = cli(
        "export",
        "lerobot",
        str(scripted_episodes.data),
        "--out",
        str(tmp_path / "x"),
        "--repo-id",
        "test/policy",
        "--cameras",
        "top",
    )
    assert run.returncode == 1
    assert "no camera top recorded (it has: front, wrist)" in run.stdout + run.stderr
    assert not (tmp_path / "x").exists()


def test_the_recipe_trains_a_checkpoint_that_loads_with_its_feature_names(
    tiny_checkpoint, state_export
):
    info = json.loads((state_export / "meta" / "info.json").read_text())
    saved = json.loads((tiny_checkpoint / policy_features.FEATURES_FILE).read_text())
    for key in ("observation.state", "observation.environment_state", "action"):
        assert saved["features"][key]["names"] == info["features"][key]["names"], key
    ckpt = lerobot_policy.read_checkpoint(tiny_checkpoint)
    assert ckpt.policy_type == "act" and ckpt.fps == info["fps"]
    fps = info["fps"]  # the cameras' rate: 15 Hz in the session's recording
    assert ckpt.chunk_size == ckpt.n_action_steps == round(fps)  # 1 s of the dataset's fps
    policy = lerobot_policy.Policy(ckpt)
    policy.reset()
    obs = {k: np.zeros(ckpt.features[k]["shape"], np.float32) for k in ckpt.inputs}
    action = policy.act(obs, "pick up the red cube")
    assert action.shape == (7,) and np.all(np.isfinite(action))


def test_a_checkpoint_this_lerobot_cannot_read_is_a_clear_error(tiny_checkpoint, tmp_path):
    """As a 0.7.1 checkpoint is in 0.4.4: its config has keys this version rejects."""
    copy = Path(shutil.copytree(tiny_checkpoint, tmp_path / "newer"))
    config = json.loads((copy / "config.json").read_text())
    (copy / "config.json").write_text(json.dumps({**config, "a_key_from_the_future": True}))
    features = json.loads((copy / policy_features.FEATURES_FILE).read_text())
    features["lerobot_version"] = "9.9.9"
    (copy / policy_features.FEATURES_FILE).write_text(json.dumps(features))
    with pytest.raises(lerobot_policy.PolicyError) as err:
        lerobot_policy.Policy(lerobot_policy.read_checkpoint(copy))
    assert "cannot read this checkpoint's config (trained with LeRobot 9.9.9" in str(err.value)
    assert "a_key_from_the_future" in str(err.value)
