"""A sim camera that keeps up renders every state due; one that falls behind skips to the
newest, counts what it skipped, and the sync report says so."""

from __future__ import annotations

import pytest

from teledemo.common.sync import SyncThresholds, sync_report
from teledemo.processes.cameras import SimCamera


def camera(rate_hz: float) -> SimCamera:
    """The decimation alone: no model, no renderer (render() sets last_sim_time)."""
    cam = SimCamera.__new__(SimCamera)
    cam.period_s = 1.0 / rate_hz
    cam.last_sim_time, cam.frames, cam.dropped, cam.skipped, cam.due_states = -1.0, 0, 0, 0, 0
    return cam


def rendered(cam: SimCamera, sim_time: float) -> None:
    cam.last_sim_time = sim_time
    cam.due_states += 1


@pytest.mark.parametrize(("rate_hz", "every"), [(30.0, 1), (15.0, 2)])
def test_a_camera_that_keeps_up_renders_every_state_due(rate_hz, every):
    cam = camera(rate_hz)
    picked = []
    for k in range(12):  # one 30 Hz state at a time, as a camera that keeps up gets them
        t = k / 30
        if cam.pick([t]) == 0:
            rendered(cam, t)
            picked.append(k)
    assert picked == list(range(0, 12, every)) and cam.skipped == 0


def test_a_camera_that_fell_behind_renders_the_newest_state_and_counts_the_rest():
    cam = camera(30.0)
    rendered(cam, 0.0)
    waiting = [k / 30 for k in range(1, 6)]  # five states queued while it rendered
    assert cam.pick(waiting) == 4  # the newest: the robot as it is now
    assert cam.skipped == 4 and cam.due_states == 5
    rendered(cam, waiting[4])
    assert cam.due_states == 6  # frame_index 6 after 1: the gap says 4 were skipped
    cam15 = camera(15.0)
    rendered(cam15, 0.0)
    assert cam15.pick([k / 30 for k in range(1, 6)]) == 3  # due: 2/30 and 4/30
    assert cam15.skipped == 1


def test_the_sync_report_counts_skipped_frames_and_flags_them():
    stamps = [k * 33_333_333 for k in range(100)]
    streams = {
        "camera/front": (stamps, list(range(1, 101)), stamps),
        "robot/state": (stamps, list(range(1, 101)), stamps),
    }
    indexes = [k for k in range(1, 121) if k % 6]  # every 6th frame skipped: 20 of 120
    report, flags = sync_report(
        streams,
        ["camera/front"],
        "robot/state",
        SyncThresholds(),
        frame_indexes={"camera/front": indexes[:100]},
    )
    assert report["camera/front"]["skipped"] == indexes[99] - 100
    assert any("frames skipped by the camera, which fell behind" in f for f in flags)
    report, flags = sync_report(
        streams,
        ["camera/front"],
        "robot/state",
        SyncThresholds(),
        frame_indexes={"camera/front": list(range(1, 101))},
    )
    assert report["camera/front"]["skipped"] == 0 and not flags


def test_a_restarted_camera_or_a_bus_drop_is_not_a_skipped_frame():
    from teledemo.common.sync import skipped_frames

    # 1..5; a restart (1, 2, 3); bus drops (seq 3 -> 9 -> 11, the index with it); a skip
    indexes = [1, 2, 3, 4, 5, 1, 2, 3, 9, 11, 12, 13, 15]
    seqs = [1, 2, 3, 4, 5, 1, 2, 3, 9, 11, 12, 13, 14]
    assert skipped_frames(indexes, seqs) == 1  # only 13 -> 15 on consecutive seqs


def test_states_that_never_came_are_counted_as_dropped_within_a_batch():
    cam = camera(30.0)
    rendered(cam, 0.0)
    cam.pick([1 / 30, 4 / 30])  # 2/30 and 3/30 never came
    assert cam.dropped == 2 and cam.skipped == 1
