"""common/episode_file.py: the episode file's names and its reader, on files a real logger
wrote; `inspect --json` writes nothing; a logger told to exit at its limit does."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from teledemo.common import episode_file
from teledemo.common.episode_file import EpisodeFile, EpisodeFileError, EpisodeName
from teledemo.schemas import CameraFrame, topics

from .test_logger import ask, start_logger, state, stop_logger, wait_status


def test_names_parse_back_and_others_do_not():
    for name in (EpisodeName(3), EpisodeName(3, part=True), EpisodeName(12, True, "disk-full")):
        assert episode_file.parse(str(name)) == name
    assert str(EpisodeName(7, True, "write-error")) == "episode_000007.mcap.write-error.part"
    for other in (
        "episode_1.mcap",
        "episode_000001.mcap.relabel",
        "episode_000001.report.png",
        "episode_000001.mcap.recovering",
        "x_000001.mcap",
    ):
        assert episode_file.parse(other) is None, other
    with pytest.raises(ValueError):
        episode_file.episode_name(1, reason="disk-full")  # a reason marks a .part only


def test_the_folder_forms_and_the_next_index(tmp_path):
    for name in (
        "episode_000000.mcap",
        "episode_000002.mcap.part",
        "episode_000005.mcap.disk-full.part",
        "episode_000009.report.png",
        "notes.txt",
    ):
        (tmp_path / name).write_bytes(b"")
    assert [p.name for p in episode_file.finished(tmp_path)] == ["episode_000000.mcap"]
    assert [p.name for p in episode_file.unfinished(tmp_path)] == [
        "episode_000002.mcap.part",
        "episode_000005.mcap.disk-full.part",
    ]
    assert episode_file.next_index(tmp_path) == 6  # past the stopped one too


def test_jpeg_size_reads_the_frame_header():
    for width, height in ((640, 480), (33, 17)):
        ok, jpeg = cv2.imencode(".jpg", np.zeros((height, width, 3), np.uint8))
        assert ok and episode_file.jpeg_size(jpeg.tobytes()) == (width, height)
    with pytest.raises(ValueError):
        episode_file.jpeg_size(b"\xff\xd8fake")


def jpeg(width: int, height: int, value: int) -> bytes:
    return cv2.imencode(".jpg", np.full((height, width, 3), value, np.uint8))[1].tobytes()


def record_one(pm, sm, frames: int = 5) -> str:
    """One episode of frames (real 48x32 JPEGs) and states; its path."""
    ask(pm, "start", task="t")
    _, rec = wait_status(sm, "recording")
    for i in range(frames):
        now = time.time_ns()
        pm.send(topics.ROBOT_STATE, state(now))
        pm.send(
            topics.camera_topic("front"),
            CameraFrame(
                stamp_ns=now,
                camera="front",
                width=48,
                height=32,
                jpeg=jpeg(48, 32, i),
                intrinsics=np.ones(4),
                frame_index=i,
            ),
        )
        time.sleep(0.02)
    ask(pm, "stop", success=True)
    _, saved = wait_status(sm, "saved", index=rec.episode_index)
    return saved.path


@pytest.mark.slow
def test_the_reader_on_a_logger_episode_and_inspect_json_writes_nothing(
    tmp_path, zenoh_loopback, prefix
):
    proc, bus, pm, sm = start_logger(tmp_path, zenoh_loopback, prefix)
    try:
        path = record_one(pm, sm)
    finally:
        stop_logger(proc, bus, tmp_path)
    with EpisodeFile(path) as ep:
        assert ep.episode["task"] == "t" and ep.episode["success"] == "true"
        assert "episode_start" in ep.metadata and not ep.recovered
        assert ep.cameras() == {"front": "/camera/front"}
        assert ep.camera_sizes() == {"front": (48, 32)}
        frames = list(ep.frames())
        assert [f.sequence for f in frames] == [1, 2, 3, 4, 5]
        assert all(f.size == (48, 32) for f in frames)
        rows = ep.robot_state()
        assert len(rows) == 5 and rows[0][1]["joint_names"] == ["a"]
    before = sorted(p.name for p in tmp_path.iterdir())
    run = subprocess.run(
        [sys.executable, "-m", "teledemo.tools.cli", "inspect", path, "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout)["topics"]["/camera/front"]["count"] == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no report, nothing
    # A folder with an unreadable file: the others are still summarized, it is named.
    (tmp_path / "episode_000009.mcap").write_bytes(b"junk")
    run = subprocess.run(
        [sys.executable, "-m", "teledemo.tools.cli", "inspect", str(tmp_path), "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 1
    folder = json.loads(run.stdout)
    assert folder["summary"]["episodes"] == 1
    [problem] = folder["unreadable"]
    assert problem.startswith(f"{tmp_path / 'episode_000009.mcap'}: not a readable MCAP file")


def test_unreadable_files_are_errors_that_name_them(tmp_path):
    bad = tmp_path / "episode_000000.mcap"
    bad.write_bytes(b"not an mcap")
    with pytest.raises(EpisodeFileError, match="episode_000000.mcap: not a readable MCAP"):
        EpisodeFile(bad)


@pytest.mark.slow
def test_a_logger_told_to_exit_at_its_limit_exits_by_itself(tmp_path, zenoh_loopback, prefix):
    proc, bus, pm, sm = start_logger(
        tmp_path,
        zenoh_loopback,
        prefix,
        "--set",
        "logger.max_episodes=1",
        "--set",
        "logger.exit_at_limit=true",
        "--set",
        "logger.run=r1",
    )
    try:
        path = record_one(pm, sm)
        assert proc.wait(timeout=10) == 0
    finally:
        log = stop_logger(proc, bus, tmp_path)
    assert "1 episodes saved (max_episodes): exiting" in log
    with EpisodeFile(path) as ep:
        assert ep.episode["launch_run"] == "r1"
    # Restarted within the same run, it counts the episode it saved: the limit holds.
    proc, bus, pm, sm = start_logger(
        tmp_path,
        zenoh_loopback,
        prefix,
        "--set",
        "logger.max_episodes=2",
        "--set",
        "logger.run=r1",
    )
    try:
        ask(pm, "start")
        _, rec = wait_status(sm, "recording")
        ask(pm, "stop")
        _, saved = wait_status(sm, "saved", index=rec.episode_index)
        assert saved.saved_this_run == 2
        refused = ask(pm, "start")
        assert (refused.result, refused.reason) == ("refused", "episode_limit")
        assert "episode limit reached (2)" in refused.message
    finally:
        stop_logger(proc, bus, tmp_path)
