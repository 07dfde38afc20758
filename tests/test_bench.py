"""The benches: each stop timed to its own reply and saved status; and the JSON a bench
prints."""

import datetime
import json
import os
import platform
import subprocess
import sys

from teledemo.bench.rig import stop_delays

from .conftest import LAUNCH, zenoh_override

MS = 1_000_000


def test_each_stop_is_timed_to_its_own_reply_and_its_own_saved_status():
    stops = {3: (0, 1 * MS), 4: (23_000 * MS, 23_002 * MS)}  # request and reply stamps
    saved = {4: 23_400 * MS, 3: 350 * MS}
    assert stop_delays(stops, saved) == ([1.0, 2.0], [350.0, 400.0], 0)


def test_a_saved_status_never_seen_is_counted_not_matched_to_another_episode():
    stops = {3: (0, 1 * MS), 4: (23_000 * MS, 23_002 * MS)}
    assert stop_delays(stops, {4: 23_400 * MS}) == ([1.0, 2.0], [400.0], 1)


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


def test_figures_with_numpy_scalars_print_as_json():
    """Figures computed with numpy (np.int64 counts, np.bool_ flags, np.float64 NaN) are
    plain JSON once through the bench's sanitizer; json.dumps refuses them as they are."""
    import numpy as np

    from teledemo.bench import json_ready

    figures = {"frames": np.int64(3), "ok": np.bool_(True), "p99": np.float64("nan"),
               "per_camera": [np.float32(1.5)], "hist": np.array([1, 2])}  # fmt: skip
    text = json.dumps(json_ready(figures), allow_nan=False)
    assert json.loads(text) == {"frames": 3, "ok": True, "p99": None, "per_camera": [1.5],
                                "hist": [1, 2]}  # fmt: skip
