"""The mobile base's export, judged by LeRobot's own loader.

One episode of the `room_base` rig is recorded for real (logger, sim_robot, one small
camera, the diff-drive mapper), the base driven by InputStates this test publishes: a
drive, an arc and a turn on the spot. The export is read back with `LeRobotDataset` and
compared with values this file computes from the raw MCAP messages on its own.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from teledemo.common.bus import Bus, PubMaster, SubMaster
from teledemo.common.episode_client import EpisodeClient
from teledemo.schemas import InputState, topics

from .conftest import LAUNCH, zenoh_override
from .harness import cli, wait_until

pytestmark = pytest.mark.slow  # every test here starts processes

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # the datasets are local: never ask the hub
FPS = 10
ROBOT_TYPE = "teledemo_sim_base"
DRIVE_S = 4.5


def drive_axes(t: float) -> dict[str, float]:
    """Keyboard axes t s into the episode: always changing, so each command differs from
    the one before, and turning enough (about 4 rad) to take the yaw past pi, where the
    export wraps it."""
    return {"x": 0.5 * math.cos(0.7 * t), "y": 0.6 + 0.3 * math.sin(3 * t)}


def base_rig(path: Path, prefix: str, zenoh_section: dict) -> Path:
    """The default rig made a base: no input process (this test is the operator), one
    160x120 camera at 10 Hz, no monitor, bridge or wrist camera."""
    rig = yaml.safe_load(LAUNCH.read_text())
    rig["rig"].update(prefix=prefix, robot_type=ROBOT_TYPE)
    rig["zenoh"] = zenoh_section
    keep = {"logger", "sim_robot", "camera_front", "mapper"}
    rig["processes"] = [p for p in rig["processes"] if p["name"] in keep]
    for name in ("camera_wrist", "monitor", "input"):
        del rig[name]
    rig["sim_robot"].update(robot="base", model="room_base")
    rig["mapper"].update(mode="diff-drive", smoothing="none")
    rig["camera_front"]["model"] = "room_base"
    rig["camera_front"]["cameras"][0].update(width=160, height=120, rate_hz=10)
    path.write_text(yaml.safe_dump(rig, sort_keys=False))
    return path


def wait_for_streams(sm: SubMaster, launch: subprocess.Popen, timeout_s: float = 60.0) -> None:
    def fresh() -> bool:
        return all(sm.fresh(t, 1.0) for t in (topics.ROBOT_STATE, "camera/front"))

    wait_until(
        "robot/state and camera/front from the rig",
        fresh,
        timeout_s,
        [launch],
        between=lambda: sm.update(timeout=0.1),
    )


def drive_one_episode(prefix: str, zenoh_section: dict, launch: subprocess.Popen) -> None:
    """Start an episode, publish drive_axes at 30 Hz as a keyboard would, stop it."""
    bus = Bus("keyboard", prefix, zenoh_section)
    try:
        pm = PubMaster(bus)
        wait_for_streams(SubMaster(bus, [topics.ROBOT_STATE, "camera/front"]), launch)
        episodes = EpisodeClient(bus)
        started = episodes.request("start", task="drive around the room", timeout_s=20)
        assert started.ok, started
        begun = time.monotonic()
        while (t := time.monotonic() - begun) < DRIVE_S:
            pm.send("input/keyboard", InputState(device="keyboard", axes=drive_axes(t)))
            time.sleep(1 / 30)
        for _ in range(10):  # at rest for the last moment of the episode
            pm.send("input/keyboard", InputState(device="keyboard", axes={}))
            time.sleep(1 / 30)
        stopped = episodes.request("stop", timeout_s=20)
        assert stopped.ok, stopped
    finally:
        bus.close()


@pytest.fixture
def recorded(zenoh_loopback, prefix, tmp_path) -> Path:
    config = base_rig(tmp_path / "rig.yaml", prefix, zenoh_loopback)
    data = tmp_path / "data"
    log = (tmp_path / "launch.log").open("w")
    launch = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "teledemo.tools.cli",
            "launch",
            str(config),
            "--data",
            str(data),
            "--episodes",
            "1",
            "--set",
            zenoh_override(zenoh_loopback),
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        try:
            drive_one_episode(prefix, zenoh_loopback, launch)
        except AssertionError as exc:
            raise AssertionError(f"{exc}\n{(tmp_path / 'launch.log').read_text()[-4000:]}") from exc
        assert launch.wait(timeout=60) == 0, (tmp_path / "launch.log").read_text()[-4000:]
    finally:
        if launch.poll() is None:
            launch.terminate()
            launch.wait(timeout=30)
        log.close()
    files = sorted(data.glob("episode_*.mcap"))
    assert len(files) == 1, (tmp_path / "launch.log").read_text()[-4000:]
    return files[0]


def raw_streams(path: Path) -> dict:
    """(publish stamp, body) of every robot state and command, and every front frame's stamp."""
    out: dict = {"state": [], "command": [], "frames": []}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            if channel.topic == "/robot/state":
                out["state"].append((message.publish_time, json.loads(message.data)))
            elif channel.topic == "/robot/command":
                out["command"].append((message.publish_time, json.loads(message.data)))
            elif channel.topic == "/camera/front" and channel.message_encoding == "protobuf":
                out["frames"].append(message.publish_time)
    return out


def wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def expected_rows(src: dict) -> list[dict]:
    """Per tick (k/FPS s after the latest first message of state, command and camera, up to
    the earliest last one), by brute force over every raw message: the base pose and
    velocity between the last state at or before the tick and the first after it (yaw the
    short way round), and the last command at or before it."""
    start = max(src["state"][0][0], src["command"][0][0], src["frames"][0])
    end = min(src["state"][-1][0], src["command"][-1][0], src["frames"][-1])
    rows = []
    k = 0
    while k * 10**9 <= (end - start) * FPS:
        t = start + k * 10**9 // FPS
        k += 1
        t0, s0 = max((r for r in src["state"] if r[0] <= t), key=lambda r: r[0])
        after = [r for r in src["state"] if r[0] > t]
        t1, s1 = min(after, key=lambda r: r[0]) if after else (t0, s0)
        w = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
        (x0, y0, yaw0), (x1, y1, yaw1) = s0["base_pose"], s1["base_pose"]
        v0, v1 = np.array(s0["base_velocity"]), np.array(s1["base_velocity"])
        command = max((c for c in src["command"] if c[0] <= t), key=lambda c: c[0])[1]
        rows.append(
            {
                "pose": [x0 + (x1 - x0) * w, y0 + (y1 - y0) * w, yaw0 + wrap(yaw1 - yaw0) * w],
                "velocity": v0 + (v1 - v0) * w,
                "action": command["base_velocity"],
            }
        )
    return rows


@pytest.mark.lerobot
def test_base_episode_exports_pose_velocity_and_commands(recorded, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = tmp_path / "dataset"
    run = cli(
        "export",
        "lerobot",
        str(recorded.parent),
        "--out",
        str(out),
        "--repo-id",
        "test/base",
        "--include-failed",
        "--fps",
        str(FPS),
        "--on-gap",
        "hold",
    )
    assert run.returncode == 0, run.stderr[-3000:]
    ds = LeRobotDataset("test/base", root=out)
    assert ds.meta.robot_type == ROBOT_TYPE and ds.meta.fps == FPS
    names = ds.meta.features["observation.state"]["names"]
    assert names[-5:] == ["base_x", "base_y", "base_yaw", "base_v", "base_w"]
    assert ds.meta.features["action"]["names"] == ["v", "w"]
    assert set(ds.meta.tasks.index) == {"drive around the room"}

    src = raw_streams(recorded)
    assert all(c[1]["mode"] == "base_velocity" for c in src["command"])
    rows = expected_rows(src)
    assert ds.meta.total_frames == len(rows) > 2 * FPS
    turning = driving = 0
    for k, row in enumerate(rows):
        item = ds.hf_dataset[k]
        state = item["observation.state"].numpy()[-5:]
        assert np.allclose(state[:2], row["pose"][:2], atol=1e-5), k
        assert abs(wrap(float(state[2]) - row["pose"][2])) < 1e-5, k
        assert np.allclose(state[3:], row["velocity"], atol=1e-5), k
        assert np.allclose(item["action"].numpy(), row["action"], atol=1e-6), k
        driving += abs(row["action"][0]) > 0.1
        turning += abs(row["action"][1]) > 0.1
    # The base really was driven, and the export tracks where it went.
    assert driving > FPS and turning > FPS
    path = np.diff([s["base_pose"][:2] for _t, s in src["state"]], axis=0)
    assert np.hypot(path[:, 0], path[:, 1]).sum() > 0.3
    assert max(abs(s["base_pose"][2]) for _t, s in src["state"]) > math.pi + 0.3
