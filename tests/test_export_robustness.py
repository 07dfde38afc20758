"""A crash must never cost the other episodes: a data folder holding a recovered episode,
an unreadable file and a truncated one still exports, judged by LeRobot's own loader.

The recovered episode is made for real: the rig records with the scripted operator under
`teledemo launch --episodes 2`, its logger is SIGKILLed mid-episode (the supervisor
restarts it), and `teledemo recover` turns the .part into an episode.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
import yaml

from .conftest import LAUNCH, free_port, loopback_router
from .harness import cli, set_args

pytestmark = pytest.mark.slow  # every test here starts processes

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # the datasets are local: never ask the hub
WIDTH, HEIGHT = 160, 120


def small_rig(path: Path, prefix: str, zenoh_section: dict) -> Path:
    """The default rig with one small camera, no monitor: quick to record and export."""
    rig = yaml.safe_load(LAUNCH.read_text())
    rig["rig"]["prefix"] = prefix
    rig["zenoh"] = zenoh_section
    keep = {"logger", "sim_robot", "camera_front", "mapper", "input"}
    rig["processes"] = [p for p in rig["processes"] if p["name"] in keep]
    for name in ("camera_wrist", "monitor"):
        del rig[name]
    rig["camera_front"]["cameras"][0].update(width=WIDTH, height=HEIGHT)
    # No placing, a longer hold: an episode of about 4 s, long enough to be killed in.
    scripted = {"place": False, "hold_s": 1.5, "wait_for": ["robot/state", "camera/front"]}
    rig["input"]["scripted"].update(scripted)
    path.write_text(yaml.safe_dump(rig, sort_keys=False))
    return path


def kill_logger_in_second_episode(config: Path, data: Path, stop: threading.Event) -> list:
    """SIGKILL the logger 1 s into episode 1; returns the pids killed."""
    killed: list[int] = []
    while not stop.is_set() and not (data / "episode_000001.mcap.part").exists():
        time.sleep(0.05)
    if stop.wait(1.0):
        return killed
    # The supervisor's command line names the rig file; its children only their --name.
    sup = subprocess.run(["pgrep", "-f", f"cli launch {config}"], capture_output=True, text=True)
    for parent in sup.stdout.split():
        out = subprocess.run(
            ["pgrep", "-P", parent, "-f", "name logger$"], capture_output=True, text=True
        )
        killed += [int(p) for p in out.stdout.split()]
    for pid in killed:
        os.kill(pid, signal.SIGKILL)
    return killed


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Episodes 0 and 2 saved, episode 1 killed mid-way and recovered."""
    root = tmp_path_factory.mktemp("robust")
    data = root / "data"
    with loopback_router() as section:
        prefix = f"teledemo/test/robust_{free_port()}"
        config = small_rig(root / "rig.yaml", prefix, section)
        stop = threading.Event()
        killed: list[int] = []
        killer = threading.Thread(
            target=lambda: killed.extend(kill_logger_in_second_episode(config, data, stop))
        )
        killer.start()
        try:
            sets = set_args({"input.device": "scripted", "zenoh": section})
            run = cli(
                "launch", str(config), "--data", str(data), "--episodes", "2", *sets, timeout=240
            )
        finally:
            stop.set()
            killer.join()
    assert killed, "no logger to kill:\n" + run.stdout[-3000:]
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    names = sorted(p.name for p in data.glob("episode_*"))
    assert names == ["episode_000000.mcap", "episode_000001.mcap.part", "episode_000002.mcap"]
    recover = cli("recover", str(data))
    assert recover.returncode == 0, recover.stderr
    return {"data": data, "run": run}


def load(root: Path, repo_id: str):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(repo_id, root=root)


def sidecar(root: Path) -> list[dict]:
    lines = (root / "meta" / "teledemo_episodes.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines]


def test_episodes_n_is_carried_out_by_the_logger(recorded):
    """The logger saved two episodes, though killed and restarted between them (it
    counts what it saved in this run), then exited by itself, which ended the run."""
    out = recorded["run"].stdout
    assert "logger restarting exited with -9" in out, out[-3000:]
    assert "logger stopped exited (0) by itself" in out, out[-3000:]
    assert "stopping (2 episodes saved)" in out, out[-3000:]
    assert "2 episode(s) saved this run" in out
    assert "episode_000000.mcap" in out and "episode_000002.mcap" in out


@pytest.mark.lerobot
def test_a_folder_holding_a_recovered_episode_exports_it_too(recorded, tmp_path):
    out = tmp_path / "ds"
    run = cli(
        "export",
        "lerobot",
        str(recorded["data"]),
        "--out",
        str(out),
        "--repo-id",
        "t/robust",
        "--include-failed",
        "--codec",
        "h264",
    )
    assert run.returncode == 0, run.stderr[-3000:]
    ds = load(out, "t/robust")
    assert ds.meta.total_episodes == 3
    records = sidecar(out)
    assert [Path(r["source"]).name for r in records] == [f"episode_{i:06d}.mcap" for i in range(3)]
    recovered = records[1]
    assert recovered["recovered"] is True and recovered["frames"] > 10
    assert [r["recovered"] for r in records] == [False, True, False]
    assert list(ds.meta.features["observation.images.front"]["shape"]) == [HEIGHT, WIDTH, 3]
    first = records[0]["frames"]  # the recovered episode's first frame in the dataset
    for k in (first, first + recovered["frames"] - 1):
        item = ds[k]
        assert item["episode_index"].item() == 1
        image = item["observation.images.front"]
        assert tuple(image.shape) == (3, HEIGHT, WIDTH) and float(image.std()) > 0.02
    assert "skipped" not in run.stdout


@pytest.mark.lerobot
def test_an_unreadable_file_is_skipped_and_named_and_strict_fails(recorded, tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    good = recorded["data"] / "episode_000000.mcap"
    shutil.copy(good, data)
    (data / "episode_000007.mcap").write_bytes(b"this is not an MCAP file")
    whole = good.read_bytes()
    (data / "episode_000008.mcap").write_bytes(whole[: len(whole) // 2])  # truncated
    out = tmp_path / "ds"
    run = cli(
        "export",
        "lerobot",
        str(data),
        "--out",
        str(out),
        "--repo-id",
        "t/skip",
        "--include-failed",
        "--codec",
        "h264",
    )
    assert run.returncode == 0, run.stderr[-3000:]
    assert load(out, "t/skip").meta.total_episodes == 1
    assert [Path(r["source"]).name for r in sidecar(out)] == ["episode_000000.mcap"]
    summary = run.stdout[run.stdout.index("skipped 2 episode(s)") :]
    assert "episode_000007.mcap: not a readable MCAP file" in summary, run.stdout
    assert "episode_000008.mcap: not a readable MCAP file" in summary, run.stdout

    strict = cli(
        "export",
        "lerobot",
        str(data),
        "--out",
        str(tmp_path / "strict"),
        "--repo-id",
        "t/strict",
        "--include-failed",
        "--strict",
    )
    assert strict.returncode == 1
    assert "episode_000007.mcap: not a readable MCAP file" in strict.stderr, strict.stderr
    assert "(--strict)" in strict.stderr
    assert not (tmp_path / "strict").exists()
