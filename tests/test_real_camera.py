"""The real-camera path: a video file written with cv2.VideoWriter, played by the camera
process through OpenCV, and a source that is missing at first and then appears."""

from __future__ import annotations

import json
import os
import subprocess
import time

import cv2
import numpy as np
import pytest

from teledemo.common.bus import Bus, SubMaster
from teledemo.schemas import CameraFrame, CameraHealth

from .conftest import process_cmd, zenoh_override

pytestmark = pytest.mark.slow  # every test here starts processes

FRAMES = 60
FPS = 30.0


def write_video(path, frames=FRAMES, fps=FPS, size=(320, 240), fourcc="MJPG"):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, size)
    assert writer.isOpened()
    for i in range(frames):
        img = np.full((size[1], size[0], 3), (i * 4) % 256, np.uint8)
        cv2.putText(img, str(i), (20, 120), cv2.FONT_HERSHEY_SIMPLEX, 2, (0, 0, 255), 3)
        writer.write(img)
    writer.release()


def start_camera(source, zenoh_section, prefix, **extra):
    spec = {"name": "cam", "source": str(source), "width": 320, "height": 240, **extra}
    return subprocess.Popen(
        process_cmd(
            "cameras",
            "--name",
            "camera_front",
            "--set",
            f"rig.prefix={prefix}",
            "--set",
            zenoh_override(zenoh_section),
            "--set",
            f"camera_front.cameras={json.dumps([spec])}",
        ),
        stderr=subprocess.PIPE,
        text=True,
    )


def collect(sm, until, timeout=30.0):
    frames, health = [], []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not until(frames, health):
        sm.update(timeout=0.05)
        for _t, recv, msg in sm.drain():
            if isinstance(msg, CameraFrame):
                frames.append((recv, msg))
            elif isinstance(msg, CameraHealth):
                health.append(msg)
    return frames, health


@pytest.fixture
def listener(zenoh_loopback, prefix):
    bus = Bus("viewer", prefix, zenoh_loopback)
    sm = SubMaster(bus, [], queued=["camera/cam", "camera/cam/health"])
    yield sm
    bus.close()


def test_a_video_file_plays_at_its_fps(tmp_path, zenoh_loopback, prefix, listener):
    video = tmp_path / "clip.avi"
    write_video(video)
    proc = start_camera(video, zenoh_loopback, prefix)
    try:
        frames, health = collect(
            listener, lambda f, h: any(x.state == "ended" for x in h), timeout=40
        )
    finally:
        proc.terminate()
        proc.wait(timeout=20)
    # Every frame of the file was read and sent, in order. The listener may miss the very
    # first: it went out while the camera's new Zenoh session was still meeting its peer
    # (2 full-suite runs of 4 lost frame 1 of 60, the subscriber already declared). None after it.
    ended = [h for h in health if h.state == "ended"]
    assert ended and ended[-1].message == f"end of file after {FRAMES} frames"
    msgs = [m for _r, m in frames]
    indices = [m.frame_index for m in msgs]
    assert indices == list(range(indices[0], FRAMES + 1)) and indices[0] <= 2
    stamps = [m.stamp_ns for m in msgs]
    assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))  # monotonic
    span = (stamps[-1] - stamps[0]) / 1e9
    assert (len(stamps) - 1) / span == pytest.approx(FPS, rel=0.1)  # played at its fps
    assert all(m.stamp_ns <= recv for recv, m in frames)  # stamped at grab, before publish
    first = cv2.imdecode(np.frombuffer(msgs[0].jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert first.shape == (240, 320, 3)
    assert msgs[0].intrinsics[2:].tolist() == [160.0, 120.0]
    streaming = [h for h in health if h.state == "streaming"]
    assert streaming and max(h.rate_hz for h in streaming) == pytest.approx(FPS, rel=0.2)


@pytest.mark.slow
def test_a_looping_file_restarts_with_no_gap(tmp_path, zenoh_loopback, prefix, listener):
    """At the end of each pass a looping file used to reconnect (0.5 s of backoff, then a
    reopen): a 0.54 s gap in the frames that flagged every episode. It must rewind at
    once and keep the file's pace across the loop."""
    loop_frames = 20  # 0.67 s a pass at 30 fps
    video = tmp_path / "clip.mp4"
    write_video(video, frames=loop_frames, fourcc="mp4v")
    proc = start_camera(video, zenoh_loopback, prefix, loop=True)
    try:
        # Passes start at frames 21, 41, 61: three boundaries after the first pass.
        frames, health = collect(
            listener, lambda f, h: f and f[-1][1].frame_index >= 4 * loop_frames, timeout=40
        )
        health += collect(listener, lambda f, h: len(h) >= 1, timeout=5)[1]  # after the loops
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    msgs = [m for _r, m in frames]
    assert msgs and msgs[-1].frame_index >= 4 * loop_frames, f"camera said: {err[-2000:]}"
    indices = [m.frame_index for m in msgs]
    assert indices == list(range(indices[0], indices[-1] + 1))  # none lost
    # The first pass is the process starting up (its first frames jitter on a busy
    # machine); from its last frame on, every gap, the loop boundaries among them.
    looped = [m for m in msgs if m.frame_index >= loop_frames]
    boundaries = [m.frame_index for m in looped if (m.frame_index - 1) % loop_frames == 0]
    assert len(boundaries) >= 3
    gaps = np.diff([m.stamp_ns for m in looped]) / 1e9
    period = 1 / FPS
    worst = int(gaps.argmax())
    assert gaps.max() <= 1.5 * period, (
        f"largest gap {gaps.max():.3f} s, before frame {looped[worst + 1].frame_index}"
    )
    span = (looped[-1].stamp_ns - looped[0].stamp_ns) / 1e9
    assert (len(looped) - 1) / span == pytest.approx(FPS, rel=0.05)  # the file's pace
    assert health and all(h.state == "streaming" and h.reconnects == 0 for h in health)
    assert "reconnecting" not in err


def test_reconnects_when_the_source_appears(tmp_path, zenoh_loopback, prefix, listener):
    video = tmp_path / "later.avi"
    proc = start_camera(video, zenoh_loopback, prefix, reconnect_max_s=0.5)
    try:
        _, health = collect(listener, lambda f, h: any(x.state == "reconnecting" for x in h))
        assert health and health[-1].state == "reconnecting"
        assert proc.poll() is None  # still running
        staged = tmp_path / "staged.avi"
        write_video(staged, frames=30)
        os.rename(staged, video)  # the source comes (back)
        frames, health = collect(
            listener, lambda f, h: len(f) >= 30 and any(x.state == "streaming" for x in h)
        )
        assert len(frames) >= 30
        assert any(h.state == "streaming" for h in health)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    assert "reconnecting: cannot open" in err
    assert "streaming" in err


def test_cameras_list_says_where_it_looked():
    import glob
    import sys

    out = subprocess.run(
        [sys.executable, "-m", "teledemo.tools.cli", "cameras", "list", "--json"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    listed = [c["source"] for c in json.loads(out.stdout)]
    assert sorted(listed) == sorted(glob.glob("/dev/video*"))
    text = subprocess.run(
        [sys.executable, "-m", "teledemo.tools.cli", "cameras", "list"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    assert ("/dev/video" in text) if listed else ("no cameras found" in text)
