"""The vectors a policy sees, named one way for the export and the rig, and the feature
names saved beside a checkpoint."""

import json

import numpy as np
import pytest

from teledemo.common import lerobot_policy, policy_features


def test_environment_state_names_are_each_bodys_pose_in_order():
    names = policy_features.environment_state_names(["cube", "bin"])
    assert names[:7] == ["cube.x", "cube.y", "cube.z", "cube.qw", "cube.qx", "cube.qy", "cube.qz"]
    assert names[7:] == [f"bin.{f}" for f in policy_features.POSE_FIELDS]
    assert policy_features.bodies_of(names) == ["cube", "bin"]
    with pytest.raises(ValueError, match="not whole body poses"):
        policy_features.bodies_of(names[:-1])


def test_body_rows_names_what_the_scene_lacks_and_what_it_has():
    assert policy_features.body_rows(["table", "bin", "cube"], ["cube", "bin"], "here") == [2, 1]
    with pytest.raises(ValueError, match=r"here: the scene has no lid \(its bodies: table, bin\)"):
        policy_features.body_rows(["table", "bin"], ["bin", "lid"], "here")


def test_environment_state_takes_the_chosen_rows_flattened():
    poses = np.arange(21, dtype=float).reshape(3, 7)
    got = policy_features.environment_state(poses, [2, 0])
    assert got.dtype == np.float32 and list(got) == [*range(14, 21), *range(0, 7)]


@pytest.mark.parametrize(("text", "size"), [("160x120", (160, 120)), (" 96X72 ", (96, 72))])
def test_image_size_is_width_by_height(text, size):
    assert policy_features.parse_image_size(text) == size


@pytest.mark.parametrize("text", ["160", "0x120", "axb", "160x120x3"])
def test_a_bad_image_size_is_refused_with_the_form_expected(text):
    with pytest.raises(ValueError, match="WIDTHxHEIGHT"):
        policy_features.parse_image_size(text)


def test_resize_keeps_uint8_hwc_and_averages_areas():
    image = np.zeros((4, 4, 3), np.uint8)
    image[:2, :2] = 200  # the top-left quarter
    small = policy_features.resize_rgb(image, (2, 2))
    assert small.shape == (2, 2, 3) and small.dtype == np.uint8
    assert small[0, 0].tolist() == [200] * 3 and small[1, 1].tolist() == [0] * 3
    assert policy_features.resize_rgb(image, None) is image
    assert policy_features.resize_rgb(image, (4, 4)) is image


INFO = {
    "fps": 30,
    "robot_type": "sim_arm",
    "features": {
        "observation.state": {"dtype": "float32", "shape": [2], "names": ["a", "b"]},
        "observation.environment_state": {
            "dtype": "float32",
            "shape": [7],
            "names": policy_features.environment_state_names(["cube"]),
        },
        "action": {"dtype": "float32", "shape": [2], "names": ["a", "b"]},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    },
}


def checkpoint_dir(tmp_path, input_features):
    ck = tmp_path / "pretrained_model"
    ck.mkdir()
    config = {"type": "act", "input_features": input_features, "chunk_size": 30}
    config["n_action_steps"] = 10
    (ck / "config.json").write_text(json.dumps(config))
    return ck


def test_features_beside_the_checkpoint_or_from_its_dataset(tmp_path):
    ck = checkpoint_dir(tmp_path, {"observation.state": {"type": "STATE", "shape": [2]}})
    dataset = tmp_path / "dataset"
    (dataset / "meta").mkdir(parents=True)
    (dataset / "meta" / "info.json").write_text(json.dumps(INFO))
    (ck / "train_config.json").write_text(json.dumps({"dataset": {"root": str(dataset)}}))
    read = policy_features.read_features(ck)  # through train_config.json's dataset
    assert read["fps"] == 30 and "timestamp" not in read["features"]
    assert read["features"]["observation.state"]["names"] == ["a", "b"]
    policy_features.write_features(ck, INFO, str(dataset), "0.4.4")
    (dataset / "meta" / "info.json").unlink()  # the file beside it is enough now
    ckpt = lerobot_policy.read_checkpoint(ck)
    assert ckpt.inputs == ["observation.state"] and ckpt.names("action") == ["a", "b"]
    assert ckpt.trained_with == "0.4.4" and (ckpt.chunk_size, ckpt.n_action_steps) == (30, 10)


def test_a_checkpoint_without_names_says_where_it_looked(tmp_path):
    ck = checkpoint_dir(tmp_path, {"observation.state": {"type": "STATE", "shape": [2]}})
    with pytest.raises(lerobot_policy.PolicyError, match="no teledemo_features.json beside it"):
        lerobot_policy.read_checkpoint(ck)


def test_a_training_folder_is_not_a_checkpoint_and_the_error_says_which_is(tmp_path):
    (tmp_path / "checkpoints" / "last").mkdir(parents=True)
    with pytest.raises(lerobot_policy.PolicyError, match="checkpoints/last/pretrained_model"):
        lerobot_policy.read_checkpoint(tmp_path)


def test_a_policy_input_its_dataset_lacks_or_shapes_otherwise_is_refused(tmp_path):
    ck = checkpoint_dir(tmp_path, {"observation.state": {"type": "STATE", "shape": [3]}})
    policy_features.write_features(ck, INFO, "", "0.4.4")
    with pytest.raises(lerobot_policy.PolicyError, match=r"shape \[3\] in the policy, \[2\]"):
        lerobot_policy.read_checkpoint(ck)
