"""`teledemo bench rig`: its LeRobot baseline (LeRobot's recorder fed an episode's frames on
the episode's own 30 fps grid), whether real time was granted, and its headline figures."""

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from teledemo.bench import lerobot_recorder
from teledemo.bench.harness import BenchError
from teledemo.bench.rig import default_lerobot_python, lerobot_version, realtime_granted
from teledemo.common.config import load_launch

from .conftest import LAUNCH
from .harness import bench

FIXTURE = Path(__file__).parent / "fixtures" / "episode_schema3.mcap"


def test_each_tick_gets_the_latest_frame_captured_by_then():
    # frames at 0, 40 and 100 ms; ticks every 33.3 ms from 10 ms
    stamps = [0, 40_000_000, 100_000_000]
    picks = lerobot_recorder.latest_at_ticks(stamps, 10_000_000, 5, 30.0)
    assert picks == [0, 1, 1, 2, 2]  # ticks at 10, 43, 77, 110, 143 ms
    # a tick before the camera's first frame gets that first frame
    assert lerobot_recorder.latest_at_ticks([50_000_000], 0, 2, 30.0) == [0, 0]


def test_the_episode_is_fed_on_its_own_grid_with_each_jpeg_decoded_once(tmp_path):
    """The fixture: one 160x120 camera, 24 frames over 2.401 s at 10 Hz: 72 ticks at 30 fps,
    each frame held three ticks, as a recorder reading the latest frame would get them."""
    images, duration = lerobot_recorder.episode_ticks(FIXTURE, 30)
    assert duration == pytest.approx(2.401, abs=1e-3)
    assert list(images) == ["front"] and len(images["front"]) == 72
    assert images["front"][0].shape == (120, 160, 3) and images["front"][0].dtype.name == "uint8"
    assert len({id(image) for image in images["front"]}) <= 24


def test_real_time_is_granted_only_when_every_heartbeat_says_so():
    launch = load_launch(str(LAUNCH), [])
    asked = [spec.name for spec in launch.processes if spec.realtime.priority]
    assert asked == ["sim_robot", "mapper", "input"]
    seen = {
        "sim_robot": {(True, "SCHED_FIFO 60", "")},
        "mapper": {(True, "SCHED_FIFO 55", ""), (False, "normal", "SCHED_FIFO 55 refused")},
        "camera_front": {(False, "normal", "")},  # asked for none: not in the verdict
    }
    assert realtime_granted(launch, seen) == {"sim_robot": True, "mapper": False, "input": None}


@pytest.mark.slow
def test_a_missing_lerobot_interpreter_says_how_to_install_it(tmp_path):
    with pytest.raises(BenchError, match="make test-deps"):
        lerobot_version(str(tmp_path / "nowhere" / "python"))
    old = tmp_path / "python"  # an interpreter whose LeRobot predates streaming encoding
    old.write_text("#!/bin/sh\necho 0.4.4\n")
    old.chmod(0o755)
    with pytest.raises(BenchError, match="0.4.4, without streaming encoding"):
        lerobot_version(str(old))


needs_lerobot_312 = pytest.mark.skipif(
    not default_lerobot_python().exists(), reason="no .venv312: `make test-deps` installs it"
)


# The rig bench's baseline is LeRobot 0.7.1 in .venv312, whichever interpreter runs the
# test: not marked lerobot, so the 3.12 suite does not run the same thing twice.
@pytest.mark.slow
@needs_lerobot_312
def test_lerobots_recorder_times_save_episode_on_the_episodes_frames(tmp_path):
    """The baseline under LeRobot 0.7.1, as bench rig runs it: every tick added, the
    dataset written, save_episode's wait measured."""
    out = tmp_path / "out.json"
    episode = shutil.copy(FIXTURE, tmp_path / "episode_000000.mcap")
    run = subprocess.run(
        [
            str(default_lerobot_python()),
            "-m",
            "teledemo.bench.lerobot_recorder",
            str(episode),
            str(tmp_path / "dataset"),
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    figures = json.loads(out.read_text())
    assert figures["lerobot"].startswith("0.7") and figures["encoder"].startswith("libsvtav1")
    assert figures["frames"] == 72 and figures["short_videos"] == []
    assert 0 < figures["save_episode_s"] < 60
    assert (tmp_path / "dataset" / "meta" / "info.json").exists()


@pytest.mark.slow
@needs_lerobot_312
def test_rig_bench_reports_both_headlines_against_lerobot(tmp_path, zenoh_loopback, prefix):
    """Shortened, hogs off: one episode, then LeRobot's recorder on its frames; the JSON
    holds the two headlines, the per-camera ratios and whether real time was granted."""
    result, stderr = bench(
        "rig",
        str(LAUNCH),
        "--episodes",
        "1",
        "--episode-s",
        "3",
        "--no-baseline",
        "--no-hogs",
        "--data",
        str(tmp_path),
        rig=(prefix, zenoh_loopback),
        timeout=600,
    )
    wait, frames = result["headlines"]
    assert wait["figure"].startswith("wait from an episode's stop to the next start")
    assert wait["baseline_name"].startswith("LeRobot 0.7")
    assert wait["ours"] > 0 and wait["baseline"] > 0 and wait["goal"] == "<= 0.02"
    assert wait["ratio"] == pytest.approx(wait["ours"] / wait["baseline"])
    assert isinstance(wait["met"], bool)
    assert "0 CPU hogs" in frames["figure"] and frames["baseline_name"] == ""
    assert frames["goal"] == ">= 0.999" and 0 < frames["ratio"] <= 1.05
    figures = result["figures"]
    assert frames["ours"] == min(figures["frame_ratio_min_per_camera"].values())
    assert set(figures["frame_ratio_min_per_camera"]) == {"front", "wrist"}
    assert set(figures["realtime_granted"]) == {"sim_robot", "mapper", "input"}
    assert figures["cpu_hogs"] == 0
    assert len(figures["lerobot_save_episode_ms_by_turn"]) == 1
    assert "headline: wait from an episode's stop" in stderr
