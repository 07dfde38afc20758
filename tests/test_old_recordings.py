"""Recordings made before commands became velocities still inspect and export.

fixtures/episode_schema3.mcap was recorded by the real rig of message set 3 (RobotCommand
v2: per-tick ee_delta); fixtures/episode_schema3.launch.yaml is the rig that made it. The
exports are loaded with LeRobot's own LeRobotDataset and compared with the raw MCAP.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from .harness import cli

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # the datasets are local: never ask the hub
FIXTURE = Path(__file__).resolve().parent / "fixtures" / "episode_schema3.mcap"
JOINTS = ["waist", "shoulder", "elbow", "forearm_roll", "wrist_pitch", "wrist_roll"]


@pytest.fixture
def data(tmp_path) -> Path:
    """A data folder holding a copy of the fixture (inspect writes its report beside it)."""
    folder = tmp_path / "data"
    folder.mkdir()
    shutil.copy(FIXTURE, folder / "episode_000000.mcap")
    return folder


def raw(topic: str) -> list[dict]:
    with open(FIXTURE, "rb") as f:
        return [json.loads(m.data) for _s, _c, m in make_reader(f).iter_messages(topics=[topic])]


def load(root: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("test/old", root=root)


def actions(ds) -> np.ndarray:
    return np.array([np.asarray(ds[i]["action"]) for i in range(len(ds))])


def test_the_fixture_is_what_it_says():
    meta = {}
    with open(FIXTURE, "rb") as f:
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    assert meta["episode"]["schema_version"] == "3"
    commands = raw("/robot/command")
    assert {c["mode"] for c in commands} == {"ee_delta"} and "ee_velocity" not in commands[0]
    assert sum(any(c["ee_delta"]) for c in commands) > 30
    assert raw("/robot/state") and json.loads(meta["episode"]["cameras"])["front"]["width"] == 160


@pytest.mark.slow
def test_an_old_recording_inspects_with_its_report(data):
    out = cli("inspect", str(data / "episode_000000.mcap"), "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["topics"]["/robot/command"]["count"] == len(raw("/robot/command"))
    assert report["cameras"] == ["/camera/front"]
    png = data / "episode_000000.report.png"
    out = cli("inspect", str(data / "episode_000000.mcap"), "--report")
    assert out.returncode == 0, out.stderr
    assert png.exists() and png.stat().st_size > 10_000


@pytest.mark.slow
@pytest.mark.lerobot
def test_an_old_recording_exports_its_joint_targets_by_default(data, tmp_path):
    out = cli(
        "export", "lerobot", str(data), "--out", str(tmp_path / "ds"), "--repo-id", "test/old"
    )
    assert out.returncode == 0, out.stderr
    ds = load(tmp_path / "ds")
    assert ds.meta.total_episodes == 1 and ds.meta.fps == 10  # the camera's rate
    assert ds.meta.features["action"]["names"] == [*JOINTS, "gripper"]
    assert len(ds) >= 20  # 2.4 s at 10 fps
    targets = np.array([s["joint_target"] for s in raw("/robot/state")], dtype=np.float32)
    for row in actions(ds):  # each is a joint target the driver really servoed to
        assert np.abs(targets - row[:6]).max(axis=1).min() < 1e-6
    assert ds[0]["observation.images.front"].shape[-2:] == (120, 160)


CONTROL_HZ = 30  # sim_robot.rate_hz in fixtures/episode_schema3.launch.yaml
FPS = 10  # its camera's rate: the export's default fps


def recorded_velocities() -> np.ndarray:
    """Each recorded command as a velocity and its gripper: the old rig applied one
    ee_delta per control tick, so a delta times the control rate is the velocity."""
    rows = [[*np.multiply(c["ee_delta"], CONTROL_HZ), c["gripper"]] for c in raw("/robot/command")]
    return np.array(rows)


def assert_each_row_is_a_recorded_command(rows: np.ndarray, recorded: np.ndarray) -> None:
    """Every exported row matches one recorded command, within 1% (the control rate is
    read from the state stream's median interval) and float32's precision."""
    for row in rows:
        error = np.abs(recorded - row) - 0.01 * np.abs(recorded) - 1e-6
        assert error.max(axis=1).min() <= 0, row


@pytest.mark.slow
@pytest.mark.lerobot
def test_clock_correction_asked_of_an_old_recording_says_there_is_nothing_to_correct(
    data, tmp_path
):
    out = cli(
        "export",
        "lerobot",
        str(data),
        "--out",
        str(tmp_path / "ds"),
        "--repo-id",
        "test/old",
        "--clock-correct",
    )
    assert out.returncode == 0, out.stderr
    assert "no clock offsets recorded, stamps kept as recorded" in out.stdout + out.stderr


@pytest.mark.slow
def test_an_old_recording_exports_its_deltas_as_moves_per_dataset_frame(data, tmp_path):
    out = cli(
        "export",
        "lerobot",
        str(data),
        "--out",
        str(tmp_path / "ds"),
        "--repo-id",
        "test/old",
        "--action",
        "delta",
    )
    assert out.returncode == 0, out.stderr
    ds = load(tmp_path / "ds")
    assert ds.meta.features["action"]["names"] == [
        "dx",
        "dy",
        "dz",
        "droll",
        "dpitch",
        "dyaw",
        "gripper",
    ]
    per_frame = recorded_velocities()
    per_frame[:, :6] /= FPS  # 3 control ticks' deltas per dataset frame
    rows = actions(ds)
    assert_each_row_is_a_recorded_command(rows, per_frame)
    assert np.abs(rows[:, :3]).max() > 0.006  # and the arm was moving
    sidecar = (tmp_path / "ds" / "meta" / "teledemo_episodes.jsonl").read_text().splitlines()
    assert json.loads(sidecar[0])["action"] == "delta"


@pytest.mark.slow
@pytest.mark.lerobot
def test_an_old_recording_exports_its_commands_as_velocities(data, tmp_path):
    out = cli(
        "export",
        "lerobot",
        str(data),
        "--out",
        str(tmp_path / "ds"),
        "--repo-id",
        "test/old",
        "--action",
        "ee-velocity",
    )
    assert out.returncode == 0, out.stderr
    rows = actions(load(tmp_path / "ds"))
    assert_each_row_is_a_recorded_command(rows, recorded_velocities())
    assert np.abs(rows[:, :3]).max() > 0.06  # m/s: the arm was moving


@pytest.mark.slow
@pytest.mark.lerobot
def test_an_export_is_not_appended_to_a_dataset_of_another_action_kind(data, tmp_path):
    ds = tmp_path / "ds"
    args = ["export", "lerobot", str(data), "--out", str(ds), "--repo-id", "test/old"]
    assert cli(*args).returncode == 0
    # The same names in other units: as if the dataset came from a joint-velocity rig.
    sidecar = ds / "meta" / "teledemo_episodes.jsonl"
    rows = [json.loads(line) for line in sidecar.read_text().splitlines()]
    sidecar.write_text(
        "".join(
            json.dumps(r | {"action": "joint-velocity", "source_key": "x"}) + "\n" for r in rows
        )
    )
    out = cli(*args)
    assert out.returncode != 0
    assert "action is joint-velocity" in out.stderr and "joint-target" in out.stderr, out.stderr
