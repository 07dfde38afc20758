"""bench export: its baselines are LeRobot's own recorder as lerobot-record sets it up, and
its headlines are ratios to them."""

from __future__ import annotations

import pytest

from teledemo.bench import export

from .conftest import LAUNCH
from .harness import bench


def test_versions_compare_by_their_numbers():
    assert export.version_tuple("0.7.1") == (0, 7, 1)
    assert export.version_tuple("0.10.0rc1") >= export.STREAMING_SINCE
    assert export.version_tuple("0.4.4") < export.STREAMING_SINCE


@pytest.mark.slow  # LeRobot 0.7.1 runs ldconfig to find its libraries on import
@pytest.mark.lerobot
def test_the_defaults_baseline_is_what_lerobot_record_passes_by_default():
    """PNG frames on 4 threads a camera, no streaming, libsvtav1: read from the installed
    LeRobot's DatasetRecordConfig, whichever version runs."""
    create_args = export.lerobot_record_create_args(cameras=3)
    assert create_args["streaming_encoding"] is False
    assert create_args["image_writer_threads"] == 12
    assert create_args["image_writer_processes"] == 0
    assert create_args["use_videos"] is True
    codec = create_args.get("vcodec") or create_args["rgb_encoder"].vcodec
    assert codec == "libsvtav1"


@pytest.mark.slow
@pytest.mark.lerobot
def test_export_bench_reports_av1_time_as_ratios_to_lerobots_recorder(
    tmp_path, zenoh_loopback, prefix
):
    """Shortened to one pair on one short episode: the headlines hold ours, the baseline
    and their ratio; the streaming baseline is measured from LeRobot 0.5 on."""
    short = ["--episodes", "1", "--episode-s", "2", "--pairs", "1"]
    result, _ = bench(
        "export",
        str(LAUNCH),
        *short,
        "--data",
        str(tmp_path),
        rig=(prefix, zenoh_loopback),
        timeout=900,
    )
    figures = result["figures"]
    assert figures["cameras"] == 3 and figures["lerobot_version"] == result["versions"]["lerobot"]
    (pair,) = figures["pairs"]
    assert pair["ours_frames"] > 0
    assert abs(pair["ours_frames"] - pair["lerobot_record_defaults_frames"]) <= 2  # same frames
    defaults, streaming = result["headlines"]
    assert defaults["goal"] == "<= 0.75" and streaming["goal"] == "<= 1.15"
    assert defaults["baseline"] > 0 and defaults["ratio"] == defaults["ours"] / defaults["baseline"]
    assert isinstance(defaults["met"], bool)
    assert figures["lerobot_version"] in defaults["baseline_name"]
    if export.version_tuple(figures["lerobot_version"]) >= export.STREAMING_SINCE:
        assert streaming["baseline"] > 0 and streaming["ratio"] > 0
        assert abs(pair["ours_frames"] - pair["lerobot_streaming_frames"]) <= 2
    else:
        assert streaming["baseline"] is None and streaming["met"] is False
