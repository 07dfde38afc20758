"""The dataset the export writes through lerobot_adapter, under the installed LeRobot:
frames are encoded as they are added (no PNG per frame), and none is dropped when they
come faster than the encoder takes them (an export is not live capture) where the version
lets us say so; where it does not, a dropped frame is found."""

from __future__ import annotations

import av
import numpy as np
import pytest

from teledemo.common import lerobot_adapter

pytestmark = pytest.mark.lerobot
CAMERAS = ("front", "wrist", "top")
FRAMES = 90


def test_frames_stream_to_the_encoder_and_none_is_dropped(tmp_path):
    features = {
        "observation.state": {"dtype": "float32", "shape": (1,), "names": ["j"]},
        "action": {"dtype": "float32", "shape": (1,), "names": ["j"]},
        **{
            f"observation.images.{cam}": {
                "dtype": "video",
                "shape": (480, 640, 3),
                "names": ["height", "width", "channels"],
            }
            for cam in CAMERAS
        },
    }
    root = tmp_path / "ds"
    ds = lerobot_adapter.create("test/adapter", root, 30, features, "test", "libsvtav1")
    rng = np.random.default_rng(0)
    noise = [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(8)]
    for i in range(FRAMES):  # noise: the encoder's slowest input, fed as fast as it goes
        frame = {
            "observation.state": np.zeros(1, np.float32),
            "task": "t",
            "action": np.zeros(1, np.float32),
        }
        for k, cam in enumerate(CAMERAS):
            frame[f"observation.images.{cam}"] = noise[(i + k) % len(noise)]
        ds.add_frame(frame)
        assert not list(root.rglob("*.png")), f"frame {i} went through a PNG file"
    ds.save_episode()
    ds.finalize()
    decoded = {}
    for cam in CAMERAS:
        (path,) = (root / "videos" / f"observation.images.{cam}").rglob("*.mp4")
        with av.open(str(path)) as container:
            decoded[cam] = sum(1 for _ in container.decode(video=0))
    short = lerobot_adapter.short_videos("test/adapter", root, 30, 0)
    # short_videos tells exactly the videos that came out short, whatever the version.
    assert short == [
        f"episode 0: observation.images.{cam} has {n} of {FRAMES} frames"
        for cam, n in decoded.items()
        if n < FRAMES
    ]
    if can_wait_for_the_encoder():  # 0.5 and later: an export loses no frame
        assert decoded == dict.fromkeys(CAMERAS, FRAMES)


def can_wait_for_the_encoder() -> bool:
    """LeRobot 0.4.4 drops a frame its encoder has not taken within 0.1 s, and a loaded
    machine's encoder can be that slow (the export then fails, naming the video); later
    versions take encoder_drop_on_full=False."""
    import inspect

    create = lerobot_adapter.dataset_class().create
    return "encoder_drop_on_full" in inspect.signature(create).parameters
