"""The headlines of the logger, cameras, distributed and priorities benches: each figure
against its baseline from the same run, and the benches that print them."""

import shutil
from pathlib import Path

import pytest

from teledemo.bench import cameras, distributed, logger, priorities

from .conftest import LAUNCH
from .harness import bench


def ratios_of(result: dict, stderr: str) -> dict:
    """A bench's result, after checking that every headline has a figure and a ratio."""
    assert "headline: " in stderr
    for headline in result["headlines"]:
        assert headline["ours"] is not None and headline["ratio"] is not None, headline
    return result


FIXTURE = Path(__file__).parent / "fixtures" / "episode_schema3.mcap"

MS = 1_000_000


def test_priorities_pools_the_runs_of_a_phase_and_judges_real_time_on_its_p99():
    runs = [
        {"latency_ns": [1 * MS] * 99 + [2 * MS], "sent": 100, "frames": 10},
        {"latency_ns": [1 * MS] * 99 + [9 * MS], "sent": 100, "frames": 12},
    ]
    pooled = priorities.pooled(runs)
    assert pooled["n"] == pooled["sent"] == 200 and pooled["frames_received"] == 22
    assert pooled["max_ms"] == 9.0
    (headline,) = priorities.headlines({"p99_ms": 4.0}, {"p99_ms": 1.0})
    assert (headline.ours, headline.baseline, headline.ratio) == (1.0, 4.0, 0.25)
    assert headline.met
    (unmet,) = priorities.headlines({"p99_ms": 1.0}, {"p99_ms": 0.9})
    assert not unmet.met


def test_priorities_with_no_command_arrived_has_no_ratio():
    (headline,) = priorities.headlines(priorities.pooled([]), {"n": 0})
    assert headline.ratio is None and not headline.met


def _camera_run(hz: dict[str, list[float]], cpu: list[float]) -> dict:
    return {"render_hz": hz, "cpu": cpu, "robot_cpu": [8.0], "jitter": [30.0], "rtf": [1.0]}


def test_cameras_cpu_per_frame_is_a_process_cpu_over_its_render_rate():
    ours = cameras.summary(
        [
            _camera_run({"front": [30.0], "top": [27.0]}, [30.0]),
            _camera_run({"front": [30.0], "top": [27.0, 27.0]}, [24.0]),
        ]
    )
    assert ours["render_hz"] == {"front": 30.0, "top": 27.0}
    assert ours["camera_cpu_ms_per_frame"] == pytest.approx(10 * 27.0 / 28.5)
    base = cameras.summary([_camera_run({"front": [25.0]}, [100.0])])
    assert base["camera_cpu_ms_per_frame"] == pytest.approx(40.0)
    cpu, rate = cameras.headlines(ours, base)
    assert cpu.ratio == pytest.approx(ours["camera_cpu_ms_per_frame"] / 40.0) and cpu.met
    assert rate.ratio == pytest.approx(0.9) and not rate.met  # top at 27 of 30 Hz


def test_distributed_headlines_are_two_machines_over_one_host_p99s():
    def setup(scale: float) -> dict:
        return {
            k: {"n": 10, "p50_ms": 1.0 * scale, "p99_ms": 3.0 * scale} for k in distributed.METRICS
        }

    figures = {"one_host": setup(1.0), "two_machines": setup(2.5)}
    figures["two_machines"]["robot_state_to_logger"]["p99_ms"] = 4.5
    control, hop = distributed.headlines(figures)
    assert control.figure.startswith(distributed.METRICS["input_to_robot_receive"])
    assert (control.ours, control.baseline, control.ratio, control.met) == (7.5, 3.0, 2.5, False)
    assert (hop.ratio, hop.met) == (1.5, True)


def test_logger_headlines_take_our_worst_wait_and_the_baselines_median(tmp_path):
    episodes = [
        logger.Episode(tmp_path / "a", {}, wait_ms, 10.0, 2.0) for wait_ms in (2.0, 9.0, 3.0)
    ]
    writes = [logger.BaselineWrite(90, wall_s, 0.9 * wall_s, 1) for wall_s in (10.0, 12.0, 30.0)]
    wait, cpu = logger.headlines(episodes, writes, ticks=900)
    assert (wait.ours, wait.baseline) == (9.0, 12_000.0) and wait.met
    assert "first 90 camera ticks" in wait.baseline_name
    assert cpu.ours == pytest.approx(1000 * 6.0 / 900)
    assert cpu.baseline == pytest.approx(1000 * 0.9 * 12.0 / 90)
    assert cpu.met


def test_logger_baseline_reads_the_first_frames_of_a_recorded_episode(tmp_path):
    path = Path(shutil.copy(FIXTURE, tmp_path / "episode_000000.mcap"))
    images, stamps = logger.camera_images(path, ticks=5)
    assert len(images["front"]) == len(stamps) == 5
    assert images["front"][0].shape == (120, 160, 3)
    assert stamps == sorted(stamps)
    episode = logger.Episode(path, {"camera/front": [*stamps, 1]}, 1.0, 1.0, 0.1)
    assert logger.frames_lost(episode) == (6, 1)  # stamp 1 was never recorded


@pytest.mark.slow
def test_logger_bench_interleaves_our_episodes_with_the_hdf5_recorder(
    tmp_path, zenoh_loopback, prefix
):
    shortened = ["--episodes", "2", "--episode-s", "1.5", "--baseline-ticks", "5"]
    result = ratios_of(
        *bench(
            "logger",
            str(LAUNCH),
            *shortened,
            "--data",
            str(tmp_path),
            rig=(prefix, zenoh_loopback),
            timeout=240,
        )
    )
    figures = result["figures"]
    assert figures["episodes"] == 2 and figures["camera_frames_published"] > 0
    assert len(figures["stop_to_next_recording_ms"]) == 2
    assert len(figures["baseline_hdf5_wait_at_stop_ms"]) == 2 and figures["baseline_ticks"] == 5
    wait, cpu = result["headlines"]
    baseline_waits = figures["baseline_hdf5_wait_at_stop_ms"]  # rounded to 0.1 ms
    assert wait["baseline"] == pytest.approx(sum(baseline_waits) / 2, abs=0.1)
    assert wait["ours"] == pytest.approx(max(figures["stop_to_next_recording_ms"]), abs=0.1)
    assert cpu["unit"] == "ms" and cpu["baseline"] > 0
    assert sorted(p.name for p in tmp_path.glob("baseline_episode_*.h5")) == [
        "baseline_episode_0.h5",
        "baseline_episode_1.h5",
    ]


@pytest.mark.slow
def test_cameras_bench_runs_ours_and_the_default_rendering_by_turns(zenoh_loopback, prefix):
    shortened = ["--cameras", "front,top", "--seconds", "3", "--pairs", "1"]
    result = ratios_of(
        *bench("cameras", str(LAUNCH), *shortened, rig=(prefix, zenoh_loopback), timeout=240)
    )
    figures = result["figures"]
    assert set(figures["ours"]["render_hz"]) == {"front", "top"}
    assert figures["ours"]["camera_cpu_ms_per_frame"] > 0
    assert figures["baseline_default_rendering_one_camera"]["camera_cpu_ms_per_frame"] > 0
    cpu, rate = result["headlines"]
    assert (
        cpu["baseline"]
        == figures["baseline_default_rendering_one_camera"]["camera_cpu_ms_per_frame"]
    )
    assert rate["baseline"] is None and 0 < rate["ratio"] < 1.2
