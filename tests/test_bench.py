"""The benches: the pairing of episode stops with the logger's answers, on recorded
timelines; and the JSON a bench prints."""

import datetime
import json
import os
import platform
import subprocess
import sys

from teledemo.bench.rig import answer_delays

from .conftest import LAUNCH, zenoh_override

MS = 1_000_000


def test_each_stop_gets_its_own_answer_even_one_seen_a_hair_before_it():
    stops = [0, 23_000 * MS, 46_000 * MS]
    answers = [1 * MS, 23_000 * MS - 20_000, 46_000 * MS + 2 * MS]  # the 2nd seen 20 us early
    delays, unseen = answer_delays(stops, answers)
    assert delays == [1.0, -0.02, 2.0] and unseen == 0


def test_a_stop_whose_answer_was_lost_is_counted_not_matched_to_the_next_episode():
    stops = [0, 23_000 * MS, 46_000 * MS]
    answers = [1 * MS, 46_000 * MS + 2 * MS]
    delays, unseen = answer_delays(stops, answers)
    assert delays == [1.0, 2.0] and unseen == 1


def test_bench_json_prints_one_object_with_date_machine_versions_and_figures(
    zenoh_loopback, prefix
):
    """The cheapest bench, shortened: stdout is the JSON object and nothing else."""
    proc = subprocess.run(
        [sys.executable, "-m", "teledemo.tools.cli", "bench", "input-latency", str(LAUNCH),
         "--events", "60", "--json",
         "--set", f"rig.prefix={prefix}", "--set", zenoh_override(zenoh_loopback)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout)  # fails on any other text on stdout
    assert result["bench"] == "input-latency"
    assert datetime.datetime.fromisoformat(result["date"]).tzinfo is not None
    assert result["machine"]["cores"] == os.cpu_count() and result["machine"]["cpu"]
    versions = result["versions"]
    assert versions["python"] == platform.python_version()
    assert versions["mujoco"] and versions["eclipse-zenoh"] and versions["teledemo"]
    assert result["arguments"]["events"] == 60
    figures = result["figures"]
    assert figures["events"] == 60
    assert 0 < figures["event_to_mapper_command"]["n"] <= 60
    assert figures["event_to_mapper_command"]["p50_ms"] > 0
    # the report and the progress bar went to stderr
    assert "latency from the FIFO write" in proc.stderr and "60/60 reports" in proc.stderr
