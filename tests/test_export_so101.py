"""An SO-101 episode exported as lerobot-record would write it, judged by LeRobot itself.

A real logger records a test publisher that speaks as the so101_follower driver does on
the bus: RobotState with LeRobot's joint names, the positions read and the goal written
(joint_target), joint-target commands, and a camera. The export's observation.state and
action must be the features LeRobot declares for that robot (`hw_to_dataset_features` of
SO101Follower's observation_features and action_features), and hold the positions read and
the goals written.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from teledemo.schemas import CameraFrame, RobotCommand, RobotState, topics

from .conftest import free_port, loopback_router
from .harness import cli
from .test_logger import ask, start_logger, stop_logger, wait_status

pytestmark = [pytest.mark.lerobot, pytest.mark.slow]
os.environ.setdefault("HF_HUB_OFFLINE", "1")  # the datasets are local: never ask the hub

ROBOT_TYPE = "so101_follower"
MOTORS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")
NAMES = [f"{m}.pos" for m in MOTORS]
UNITS = ["-100..100"] * 5 + ["0..100"]  # LeRobot's SO-101 without use_degrees
FPS = 30
STATE_HZ = 100
EPISODE_S = 2.0
SLOPE = np.array([10.0, -20.0, 5.0, 40.0, -7.5, 25.0])  # units per second


def lerobot_declaration() -> dict:
    """LeRobot's own features for an SO-101 follower, straight from LeRobot: the robot
    built from its config (no port opened) and hw_to_dataset_features where this LeRobot
    version keeps it."""
    try:
        from lerobot.utils.feature_utils import hw_to_dataset_features  # 0.5 and later
    except ImportError:
        from lerobot.datasets.utils import hw_to_dataset_features  # 0.4
    from lerobot.robots.so_follower import SO101FollowerConfig
    from lerobot.robots.utils import make_robot_from_config

    with tempfile.TemporaryDirectory() as calibration:
        config = SO101FollowerConfig(port="/dev/null", id="t", calibration_dir=Path(calibration))
        robot = make_robot_from_config(config)
        return {
            **hw_to_dataset_features(robot.observation_features, "observation"),
            **hw_to_dataset_features(robot.action_features, "action"),
        }


def jpeg(index: int) -> bytes:
    image = np.full((48, 64, 3), (index * 7) % 256, dtype=np.uint8)
    ok, data = cv2.imencode(".jpg", image)
    assert ok
    return data.tobytes()


def publish_episode(pm) -> None:
    """EPISODE_S seconds of an SO-101 on the bus: state at 100 Hz (positions linear in
    time, the goal a new value every state), commands at 100 Hz, frames at 30 Hz."""
    t0 = time.time_ns()
    next_frame = 0
    i = 0
    while (now := time.time_ns()) - t0 < EPISODE_S * 1e9:
        dt = (now - t0) / 1e9
        pos = 20.0 + SLOPE * dt
        target = np.full(len(NAMES), float(i))
        pm.send(
            topics.ROBOT_STATE,
            RobotState(
                stamp_ns=now,
                robot_type=ROBOT_TYPE,
                joint_names=NAMES,
                joint_units=UNITS,
                joint_pos=pos,
                joint_vel=SLOPE.copy(),
                ee_pos=np.zeros(3),
                ee_quat=np.array([1.0, 0, 0, 0]),
                gripper=0.0,
                joint_target=target,
            ),
        )
        pm.send(
            topics.ROBOT_COMMAND,
            RobotCommand(
                stamp_ns=now,
                mode="joint_target",
                joint_names=NAMES,
                joint_target=target + 0.5,
            ),
        )
        if now - t0 >= next_frame * 1e9 / FPS:
            pm.send(
                topics.camera_topic("front"),
                CameraFrame(
                    stamp_ns=now,
                    camera="front",
                    width=64,
                    height=48,
                    jpeg=jpeg(next_frame),
                    intrinsics=np.array([50.0, 50.0, 32.0, 24.0]),
                    frame_index=next_frame,
                ),
            )
            next_frame += 1
        i += 1
        time.sleep(max(0.0, t0 / 1e9 + i / STATE_HZ - time.time()))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    data = tmp_path_factory.mktemp("so101")
    with loopback_router() as section:
        prefix = f"teledemo/test/so101_{free_port()}"
        proc, bus, pm, sm = start_logger(
            data, section, prefix, "--set", f"rig.robot_type={ROBOT_TYPE}"
        )
        try:
            ask(pm, "start", task="pick the cube")
            wait_status(sm, "recording")
            publish_episode(pm)
            assert ask(pm, "stop", success=True).ok
            wait_status(sm, "saved", timeout=10.0)
        finally:
            log = stop_logger(proc, bus, data)
    files = sorted(data.glob("episode_*.mcap"))
    assert len(files) == 1, log
    return files[0]


def source_states(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Stamps, joint positions and goals of the recorded states, and the first stamp every
    stream (state, command, camera) has data at: the dataset's first tick."""
    stamps, pos, target, firsts = [], [], [], {}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            firsts.setdefault(channel.topic, message.publish_time)
            if channel.topic == "/robot/state":
                state = json.loads(message.data)
                stamps.append(message.publish_time)
                pos.append(state["joint_pos"])
                target.append(state["joint_target"])
    start = max(firsts[t] for t in ("/robot/state", "/robot/command", "/camera/front"))
    order = np.argsort(stamps)
    return np.array(stamps)[order], np.array(pos)[order], np.array(target)[order], start


def test_so101_export_has_lerobots_own_state_and_action(recorded, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = tmp_path / "dataset"
    run = cli(
        "export",
        "lerobot",
        str(recorded.parent),
        "--out",
        str(out),
        "--repo-id",
        "test/so101",
        "--fps",
        str(FPS),
        "--codec",
        "h264",
    )
    assert run.returncode == 0, run.stderr[-3000:]
    assert "action: joint-target" in run.stdout

    ds = LeRobotDataset("test/so101", root=out)
    declared = lerobot_declaration()
    assert set(declared) == {"observation.state", "action"}
    for key, ft in declared.items():
        have = ds.meta.features[key]
        assert have["dtype"] == ft["dtype"] == "float32"
        assert tuple(have["shape"]) == tuple(ft["shape"]) == (6,)
        assert list(have["names"]) == list(ft["names"]) == NAMES
    extra = {k for k in ds.meta.features if k.startswith("observation.")} - set(declared)
    assert extra == {"observation.images.front"}  # no ee_pose: LeRobot's SO-101 has none
    assert ds.meta.robot_type == ROBOT_TYPE
    assert ds.meta.features["observation.images.front"]["shape"] in ([48, 64, 3], (48, 64, 3))

    stamps, pos, target, start = source_states(recorded)
    assert len(ds) >= EPISODE_S * FPS * 0.8
    for k in range(0, len(ds), 7):
        item = ds[k]
        tick = start + round(k * 1e9 / FPS)
        read = np.array([np.interp(tick, stamps, pos[:, j]) for j in range(len(NAMES))])
        written = target[np.searchsorted(stamps, tick, side="right") - 1]
        np.testing.assert_allclose(item["observation.state"].numpy(), read, atol=1e-3)
        np.testing.assert_array_equal(item["action"].numpy(), written.astype(np.float32))
        assert tuple(item["observation.images.front"].shape) == (3, 48, 64)
    (record,) = [json.loads(line) for line in (out / "meta/teledemo_episodes.jsonl").open()]
    assert record["joint_units"] == UNITS and record["action"] == "joint-target"


def test_so101_export_refuses_an_action_lerobot_does_not_declare(recorded, tmp_path):
    run = cli(
        "export",
        "lerobot",
        str(recorded.parent),
        "--out",
        str(tmp_path / "d"),
        "--repo-id",
        "test/so101",
        "--action",
        "delta",
    )
    assert run.returncode == 1
    assert "so101_follower" in run.stderr and "--action joint-target" in run.stderr
    assert not (tmp_path / "d").exists()
