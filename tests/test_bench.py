"""The benches: each stop timed to its own reply and saved status; what they read from a
recorded episode; and the JSON a bench prints."""

import json
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from teledemo.bench import distributed, export
from teledemo.bench.rig import episode_frames, stop_delays, stop_exchange
from teledemo.common.episode_file import EpisodeFile
from teledemo.schemas import EpisodeControl, EpisodeReply, topics

from .conftest import LAUNCH
from .harness import bench

FIXTURE = Path(__file__).parent / "fixtures" / "episode_schema3.mcap"

MS = 1_000_000


def test_each_stop_is_timed_to_its_own_reply_and_its_own_saved_status():
    stops = {3: (0, 1 * MS), 4: (23_000 * MS, 23_002 * MS)}  # request and reply stamps
    saved = {4: 23_400 * MS, 3: 350 * MS}
    assert stop_delays(stops, saved) == ([1.0, 2.0], [350.0, 400.0], 0)


def test_a_saved_status_never_seen_is_counted_not_matched_to_another_episode():
    stops = {3: (0, 1 * MS), 4: (23_000 * MS, 23_002 * MS)}
    assert stop_delays(stops, {4: 23_400 * MS}) == ([1.0, 2.0], [400.0], 1)


@pytest.mark.slow
def test_a_sampler_that_dies_mid_bench_is_reported_with_what_it_had():
    from teledemo.bench import speed

    with speed.SpeedProbe() as probe:
        probe._proc.kill()
        probe._proc.wait(timeout=10)
    assert probe.result.loop_ms  # the first sample, taken before the block
    assert probe.result.sampler_failed == f"ended with code {-signal.SIGKILL} before the bench did"
    assert "the sampler ended with code" in probe.result.line()


def test_the_speed_loop_counts_its_cpu_time_not_its_waits():
    """The speed figure is the loop's CPU time: a loop that waits its turn (here for the
    GIL, behind a busy thread) takes about twice the wall time and no more CPU."""
    from teledemo.bench import speed

    running, stop = threading.Event(), threading.Event()

    def busy() -> None:
        running.set()
        while not stop.is_set():
            pass

    interval = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)  # the two threads take turns at the GIL every 0.5 ms
    rival = threading.Thread(target=busy)
    rival.start()
    try:
        assert running.wait(10)
        start = time.perf_counter()
        cpu_ms = speed.loop_cpu_ms()
        wall_ms = (time.perf_counter() - start) * 1e3
    finally:
        stop.set()
        rival.join()
        sys.setswitchinterval(interval)
    assert 0 < cpu_ms < 0.75 * wall_ms


def test_figures_with_numpy_scalars_print_as_json():
    """Figures computed with numpy (np.int64 counts, np.bool_ flags, np.float64 NaN) are
    plain JSON once through the bench's sanitizer; json.dumps refuses them as they are."""
    import numpy as np

    from teledemo.bench import json_ready

    figures = {
        "frames": np.int64(3),
        "ok": np.bool_(True),
        "p99": np.float64("nan"),
        "per_camera": [np.float32(1.5)],
        "hist": np.array([1, 2]),
    }
    text = json.dumps(json_ready(figures), allow_nan=False)
    assert json.loads(text) == {
        "frames": 3,
        "ok": True,
        "p99": None,
        "per_camera": [1.5],
        "hist": [1, 2],
    }


def _episode(tmp_path):
    """The recorded fixture episode (one 160x120 camera, 2.4 s), copied to tmp_path."""
    return Path(shutil.copy(FIXTURE, tmp_path / "episode_000000.mcap"))


def test_rig_reads_the_episode_metadata_camera_jpegs_and_stamps(tmp_path):
    path = _episode(tmp_path)
    meta, frames, stamps = episode_frames(path)
    assert meta["index"] == "0" and meta["duration_s"] == "2.401"
    counts = json.loads(meta["message_counts"])
    assert list(frames) == ["/camera/front"]
    assert len(frames["/camera/front"]) == counts["/camera/front"] == 24
    image = cv2.imdecode(np.frombuffer(frames["/camera/front"][0], np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (120, 160, 3)
    assert len(stamps["/sim/state"]) == counts["/sim/state"] == 72
    with EpisodeFile(path) as ep:
        assert stamps["/camera/front"] == [f.stamp_ns for f in ep.frames()]


def test_rig_pairs_the_stop_with_its_own_ok_reply(tmp_path):
    """An episode written by the logger's own writer: the start, a stop that failed, a
    reply to a request not in the file, then the stop that ended the episode."""
    from teledemo.processes.logger import Episode

    ep = Episode(tmp_path, "task", {"rig": "bench"}, chunk_size=1 << 16)
    ep.begin()
    exchange = [
        (
            EpisodeControl(action="start", request_id="r1", stamp_ns=100),
            EpisodeReply(
                request_id="r1", action="start", result="ok", state="recording", stamp_ns=110
            ),
        ),
        (
            EpisodeControl(action="stop", request_id="r2", stamp_ns=200),
            EpisodeReply(
                request_id="r2", action="stop", result="error", state="idle", stamp_ns=210
            ),
        ),
        (
            None,
            EpisodeReply(request_id="r9", action="stop", result="ok", state="idle", stamp_ns=250),
        ),
        (
            EpisodeControl(action="stop", request_id="r3", stamp_ns=300),
            EpisodeReply(request_id="r3", action="stop", result="ok", state="idle", stamp_ns=310),
        ),
    ]
    for request, reply in exchange:
        if request is not None:
            ep.write(topics.EPISODE_REQUEST, request.stamp_ns, request)
        ep.write(topics.EPISODE_REPLY, reply.stamp_ns, reply)
    path = ep.finish(ep.start_metadata())
    assert stop_exchange(path) == (300, 310)
    (tmp_path / "old").mkdir()
    assert stop_exchange(_episode(tmp_path / "old")) is None  # recorded before requests


def test_distributed_latencies_of_a_recorded_episode(tmp_path):
    path = _episode(tmp_path)
    with EpisodeFile(path) as ep:
        first = next(ep.frames())
        state_rows = len(ep.robot_state())
    listened = {first.stamp_ns: first.log_time_ns - 3_000_000}  # heard 3 ms before the logger
    got = distributed.episode_latencies(path, listened)
    assert len(got["camera_stamp_to_logger"]) == 24
    assert all(v > 0 for v in got["camera_stamp_to_logger"])
    assert got["camera_listener_to_logger"] == [3_000_000]
    assert len(got["robot_state_to_logger"]) == state_rows == 72
    assert got["input_to_mapper_command"] and got["input_to_robot_receive"]


def test_export_bench_reads_the_camera_jpegs_and_the_duration(tmp_path):
    path = _episode(tmp_path)
    jpegs = export.camera_jpegs(path)
    assert list(jpegs) == ["front"] and len(jpegs["front"]) == 24
    assert all(j[:2] == b"\xff\xd8" for j in jpegs["front"])
    assert export.episode_duration_s(path) == 2.401


def test_leader_follower_latency_pairs_each_goal_with_the_read_it_carries():
    from teledemo.bench.leader_follower import match_latencies

    reads = [(10 * MS, {1: 100, 2: 500}), (20 * MS, {1: 104, 2: 500}), (30 * MS, {1: 108, 2: 501})]
    writes = [
        (21 * MS, {1: 103, 2: 500}),  # the read at 20 ms, one tick off from LeRobot's rounding
        (35 * MS, {1: 104, 2: 500}),  # still the read at 20 ms: 15 ms late
        (36 * MS, {1: 150, 2: 500}),  # no read carried this
    ]
    assert match_latencies(reads, writes) == ([1 * MS, 15 * MS], 1)


@pytest.mark.slow
@pytest.mark.lerobot
def test_leader_follower_bench_measures_the_rig_and_lerobots_loop(tmp_path):
    """Both halves, shortened: the rig engages, records an episode with two cameras, and
    each goal write on the follower's bus is traced to the leader read it carries."""
    result, stderr = bench(
        "leader-follower", "--duration", "2", "--blocks", "1", "--data", str(tmp_path), timeout=300
    )
    assert result["bench"] == "leader-follower"
    headlines = result["headlines"]
    assert [h["goal"] for h in headlines] == ["<= 0.6", "<= 1.5"]
    for headline in headlines:
        assert headline["baseline"] is not None and headline["ratio"] is not None, headline
        assert isinstance(headline["met"], bool)
    for kind, steps in result["figures"]["step_runs"].items():
        assert steps["step_to_goal"]["n"] >= 2, kind
        assert steps["step_to_goal"]["missed_steps"] == 0, kind
    assert result["figures"]["step_runs"]["baseline_lerobot_record"]["frames_recorded"] > 30
    for half in ("teledemo", "baseline_lerobot_loop"):
        figures = result["figures"][half]
        assert figures["latency"]["n"] > 100, half
        assert figures["unmatched_goal_writes"] <= 2, half
        # LeRobot's loop writes once a period; the rig once per leader reading (100/s),
        # and again at a tick while a goal is held back by the speed limit.
        assert 50 < figures["rate_hz"] <= (101 if half == "baseline_lerobot_loop" else 110), half
    assert result["figures"]["teledemo"]["episodes_recorded"] == 1
    assert result["figures"]["teledemo"]["cameras"] == 2
    assert "teledemo rig (2 cameras recording): leader read -> follower goal write" in stderr


@pytest.mark.slow
def test_priorities_bench_times_commands_behind_frame_bursts(zenoh_loopback, prefix):
    result, stderr = bench(
        "priorities",
        str(LAUNCH),
        "--seconds",
        "1",
        "--command-hz",
        "100",
        rig=(prefix, zenoh_loopback),
        timeout=120,
    )
    figures = result["figures"]
    for phase in ("commands_alone", "with_frames_same_priority", "with_frames_real_time"):
        assert figures[phase]["n"] == figures[phase]["sent"] == 100, phase
    assert figures["commands_alone"]["frames_received"] == 0
    assert figures["with_frames_real_time"]["frames_received"] > 0
    assert figures["p99_ratio_same_to_real_time"] > 0
    (headline,) = result["headlines"]
    assert headline["ours"] == figures["with_frames_real_time"]["p99_ms"]
    assert headline["baseline"] == figures["with_frames_same_priority"]["p99_ms"]
    assert headline["ratio"] > 0 and headline["goal"] == "<= 0.5"
    assert isinstance(headline["met"], bool)


@pytest.mark.slow
def test_web_bench_drives_the_phone_and_console_pages_in_chromium(tmp_path, zenoh_loopback, prefix):
    """Shortened: the held phone page's messages become robot commands, one console draws
    both cameras, and the web process's CPU is measured with 0, 1 and 3 consoles."""
    result, stderr = bench(
        "web",
        str(LAUNCH),
        "--seconds",
        "2",
        "--pairs",
        "1",
        "--data",
        str(tmp_path),
        rig=(prefix, zenoh_loopback),
        timeout=300,
    )
    assert result["bench"] == "web" and result["arguments"]["seconds"] == 2
    figures = result["figures"]
    phone = figures["phone"]
    assert phone["held_samples"] > 20  # the page sends 50 a second
    for key in (
        "event_to_phone_sample_received",
        "event_to_input_state_received",
        "event_to_command_stamp",
        "event_to_command_received",
    ):
        assert phone[key]["n"] > 20 and phone[key]["p50_ms"] > 0, key
    frames = figures["frames"]
    assert set(frames["frame_to_shown"]) == {"front", "wrist"}
    assert set(frames["frame_to_bus_received"]) == {"front", "wrist"}
    assert frames["frame_to_shown_all"]["n"] > 0 and frames["frame_to_shown_all"]["p99_ms"] > 0
    cpu = figures["cpu"]
    assert set(cpu) == {"0", "1", "3"}
    assert all(cpu[n]["cpu_percent"] > 0 and len(cpu[n]["shown_fps"]) == int(n) for n in cpu)
    for n in ("1", "3"):
        assert {"cpu_percent_per_client", "cpu_percent_per_client_at_camera_rate"} <= set(cpu[n])
    assert set(figures["goals"]) == {
        "event_to_command_p99_ms",
        "frame_to_screen_p99_ms",
        "cpu_percent_per_client",
    }
    assert "goal event_to_command_p99_ms <= 10" in stderr  # the report went to stderr
    assert figures["phone_baseline"]["event_to_put"]["n"] > 20
    assert figures["frames_baseline"]["frame_to_shown_all"]["n"] > 0
    headlines = {h["figure"]: h for h in result["headlines"]}
    expected = {"phone event -> robot command p99", "camera frame -> drawn on screen p99"}
    assert set(headlines) == expected
    for headline in headlines.values():
        assert headline["baseline"] > 0 and headline["ratio"] > 0, headline
        assert headline["goal"] in ("<= 2", "<= 1.5") and isinstance(headline["met"], bool)


@pytest.mark.parametrize(
    ("ours", "baseline", "name", "goal", "ratio", "met"),
    [
        (2.0, 100.0, "LeRobot", "<= 0.02", 0.02, True),
        (3.0, 100.0, "LeRobot", "<= 0.02", 0.03, False),
        (0.9995, None, "", ">= 0.999", 0.9995, True),
        (0.99, None, "", ">= 0.999", 0.99, False),
        (1.0, 0.0, "bare loop", "<= 2", None, False),
        (None, 1.0, "bare loop", "<= 2", None, False),
        (float("nan"), 1.0, "bare loop", "<= 2", None, False),
    ],
)
def test_a_headline_is_judged_on_its_ratio_to_the_baseline(ours, baseline, name, goal, ratio, met):
    from teledemo.bench.harness import Headline

    headline = Headline("wait", ours, baseline, name, goal, unit="ms")
    assert headline.ratio == pytest.approx(ratio) if ratio is not None else headline.ratio is None
    assert headline.met is met
    as_json = headline.as_dict()
    assert {"ours", "baseline", "ratio", "goal", "met"} <= as_json.keys()
    assert ("NOT met" in headline.line()) is not met


def test_a_headline_goal_must_be_an_operator_and_a_bound():
    from teledemo.bench.harness import Headline

    with pytest.raises(ValueError, match="goal"):
        Headline("wait", 1.0, 2.0, "baseline", "0.5")


def test_interleaved_runs_take_turns():
    from teledemo.bench.harness import interleaved

    order = []
    ours, theirs = interleaved(
        lambda: order.append("A") or 1.0, lambda: order.append("B") or 2.0, 3
    )
    assert order == ["A", "B", "A", "B", "A", "B"]
    assert ours == [1.0] * 3 and theirs == [2.0] * 3
