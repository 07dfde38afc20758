"""Recordings that several test files read: each is made once per test session."""

from __future__ import annotations

import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

from .conftest import LAUNCH, camera_rate_overrides, free_port, loopback_router
from .harness import cli, cli_argv, set_args

CAMERA_HZ = 15
"""The recorded rig's camera rate, half the default: the tests check that every frame the
cameras make is recorded at their rate, and at 15 Hz the two renderers have CPU to spare on
2 cores. Whether this machine renders the default 30 Hz is `teledemo bench rig`'s to say."""


def launch_cmd(data: Path, zenoh_section: dict, prefix: str, *extra: str) -> list[str]:
    """`teledemo launch launch.yaml` with the scripted operator, on a bus of its own."""
    sets = set_args({"input.device": "scripted", "rig.prefix": prefix, "zenoh": zenoh_section})
    return cli_argv("launch", str(LAUNCH), "--data", str(data), *sets, *extra)


@dataclass
class Recording:
    data: Path
    """The data folder the rig wrote."""
    run: subprocess.CompletedProcess
    """The launcher's exit, with its output."""
    files: list[Path]
    """The saved episodes, in index order."""


@pytest.fixture(scope="session")
def scripted_episodes(tmp_path_factory) -> Recording:
    """The default rig run headless by the scripted operator for 2 episodes, cameras at
    CAMERA_HZ. Tests read it and never write to it."""
    data = tmp_path_factory.mktemp("scripted")
    with loopback_router() as section:
        run = subprocess.run(
            launch_cmd(
                data,
                section,
                f"teledemo/test/scripted_{free_port()}",
                "--episodes",
                "2",
                *camera_rate_overrides(CAMERA_HZ),
            ),
            capture_output=True,
            text=True,
            timeout=240,
        )
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    return Recording(data, run, sorted(data.glob("episode_*.mcap")))


@pytest.fixture(scope="session")
def state_export(scripted_episodes, tmp_path_factory) -> Path:
    """The scripted episodes exported with the environment state and no images: what a
    small policy learns from on a CPU."""
    dataset = tmp_path_factory.mktemp("state") / "dataset"
    export = cli(
        "export",
        "lerobot",
        str(scripted_episodes.data),
        "--out",
        str(dataset),
        "--repo-id",
        "test/policy",
        "--environment-state",
        "--no-images",
    )
    assert export.returncode == 0, export.stderr[-3000:]
    return dataset


@pytest.fixture(scope="session")
def tiny_checkpoint(state_export, tmp_path_factory) -> Path:
    """A small ACT trained for a few steps by LeRobot's own lerobot-train (`teledemo train`)
    on state_export: a real checkpoint of this LeRobot version, once per test session."""
    out = tmp_path_factory.mktemp("policy") / "train"
    train = cli(
        "train", str(state_export), "--out", str(out), "--steps", "20", "--set", "log_freq=10"
    )
    assert train.returncode == 0, train.stdout[-2000:] + train.stderr[-3000:]
    return out / "checkpoints" / "last" / "pretrained_model"
