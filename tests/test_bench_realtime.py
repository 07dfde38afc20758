"""bench realtime: its baselines (the bare chain, the bare loops), the figures taken from
them, and the JSON it prints (it took in `bench input-latency`'s figures)."""

import datetime
import os
import platform
import struct
import time
from pathlib import Path

import pytest
import zenoh

from teledemo.bench import realtime
from teledemo.bench.harness import GamepadFifo
from teledemo.common.bus import zenoh_config
from teledemo.common.config import load_launch
from teledemo.schemas import RobotState

from .conftest import LAUNCH, zenoh_override
from .harness import bench

MS = 1_000_000


def republished(stamp_ns: int, value: int) -> bytes:
    """What bare_republish.py puts: its stamp, then the report bare_input.py published."""
    report = struct.pack("llHHi", 0, 0, 3, 0, value) + struct.pack("llHHi", 0, 0, 0, 0, 0)
    return stamp_ns.to_bytes(8, "little") + report


def test_bare_chain_latency_is_from_each_write_to_its_first_republished_stamp():
    writes = {10000: 100 * MS, 10001: 200 * MS}
    payloads = [
        republished(101 * MS, 10000),
        republished(150 * MS, 1),  # a probe: not a measured report
        republished(203 * MS, 10001),
        republished(260 * MS, 10001),  # the same report again: counted once
    ]
    assert realtime.bare_chain_latencies(payloads, writes) == [1 * MS, 3 * MS]


def robot_state(stamp_ns: int, lateness_ms: float) -> RobotState:
    return RobotState(
        stamp_ns=stamp_ns,
        robot_type="t",
        joint_names=[],
        joint_pos=[],
        joint_vel=[],
        ee_pos=[0, 0, 0],
        ee_quat=[1, 0, 0, 0],
        gripper=0.0,
        loop_lateness_ms=lateness_ms,
    )


def test_robot_lateness_is_taken_over_the_bare_loops_window_only():
    messages = [
        ("robot/state", 0, robot_state(t * MS, late))
        for t, late in ((5, 9.0), (10, 0.5), (20, 0.25), (30, 7.0))
    ]
    messages.append(("robot/command", 0, object()))
    assert realtime.robot_lateness_in_window(messages, 10 * MS, 20 * MS) == [MS // 2, MS // 4]


def test_headlines_pool_the_command_samples_and_take_each_rate_loop_on_its_own():
    samples = {
        30.0: {
            "command_ns": [2 * MS] * 100,
            "bare_chain_ns": [1 * MS] * 100,
            "robot_lateness_ns": [MS // 10] * 1000,
            "bare_loop_lateness_ns": [MS // 20] * 1000,
        },
        200.0: {
            "command_ns": [4 * MS] * 100,
            "bare_chain_ns": [1 * MS] * 100,
            "robot_lateness_ns": [MS] * 1000,
            "bare_loop_lateness_ns": [MS // 10] * 1000,
        },
    }
    command, loop30, loop200 = realtime.headlines(samples, hogs=2)
    assert "p99 (real time on, 2 CPU hogs)" in command.figure
    assert command.ours == pytest.approx(4.0) and command.baseline == pytest.approx(1.0)
    assert command.ratio == pytest.approx(4.0) and not command.met  # goal <= 2
    assert "30 Hz" in loop30.figure and loop30.ratio == pytest.approx(2.0) and loop30.met
    assert "200 Hz" in loop200.figure and loop200.ratio == pytest.approx(10.0)
    assert not loop200.met


@pytest.mark.slow
def test_bare_chain_republishes_each_fifo_report_stamped_after_its_write(tmp_path, zenoh_loopback):
    launch = load_launch(str(LAUNCH), [zenoh_override(zenoh_loopback)])
    keys = (f"test_bare/{os.getpid()}/event", f"test_bare/{os.getpid()}/republished")
    procs = realtime.start_bare_chain(launch, False, tmp_path / "event0", *keys)
    session = zenoh.open(zenoh_config(launch.zenoh))
    got: list[bytes] = []
    sub = session.declare_subscriber(keys[1], lambda s: got.append(s.payload.to_bytes()))
    try:
        pad = GamepadFifo(tmp_path / "event0", procs, timeout_s=30)
        deadline = time.monotonic() + 30
        while not got:  # the two processes and the bench's session found each other
            assert time.monotonic() < deadline and all(p.poll() is None for p in procs)
            pad.report(realtime.PROBE)
            time.sleep(0.1)
        writes = {10000 + i: pad.report((3, 0, 10000 + i)) for i in range(20)}
        deadline = time.monotonic() + 10
        while len(realtime.bare_chain_latencies(got, writes)) < 20:
            assert time.monotonic() < deadline, got[-3:]
            time.sleep(0.05)
        latencies = realtime.bare_chain_latencies(got, writes)
        assert all(0 < ns < 1000 * MS for ns in latencies)
        pad.close()  # bare_input.py ends at the end of its FIFO
        assert procs[1].wait(timeout=10) == 0
    finally:
        sub.undeclare()
        session.close()
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
            proc.wait()


@pytest.mark.slow
def test_bench_runs_the_rig_with_real_time_off_then_on_against_the_bare_chain(
    tmp_path, zenoh_loopback, prefix
):
    """Shortened, one hog: each phase records an episode with both cameras while the
    gamepad reports go through to the robot, and the bare chain runs beside it; stdout is
    the JSON object and nothing else; it holds every headline with its baseline and ratio,
    and the report compares the two phases."""
    result, stderr = bench(
        "realtime",
        str(LAUNCH),
        "--rates",
        "30",
        "--seconds",
        "3",
        "--hogs",
        "1",
        "--data",
        str(tmp_path),
        rig=(prefix, zenoh_loopback),
        timeout=300,
    )
    assert result["bench"] == "realtime"
    assert datetime.datetime.fromisoformat(result["date"]).tzinfo is not None
    assert result["machine"]["cores"] == os.cpu_count() and result["machine"]["cpu"]
    speed = result["machine"]["speed"]  # sampled before the bench starts, then every 5 s
    assert speed["samples"] >= 1 and speed["sampler_failed"] is None
    assert 1 < speed["loop_cpu_ms_p50"] < 500 and speed["copy_gbps_p50"] > 0.5
    assert result["versions"]["python"] == platform.python_version()
    versions = result["versions"]
    assert versions["mujoco"] and versions["eclipse-zenoh"] and versions["teledemo"]
    assert result["arguments"]["hogs"] == 1
    for phase in ("off", "on"):
        got = result["figures"]["rates"]["30"][phase]
        assert got["reports_written"] == got["bare_chain_reports_written"] == 300
        for key in (
            "event_to_input_state",
            "event_to_mapper_command",
            "event_to_command_at_a_bystander",
            "event_to_command_received_by_driver",
        ):
            assert got[key]["n"] > 0 and got[key]["p99_ms"] >= got[key]["p50_ms"] > 0, key
        assert 225 < got["bare_chain_event_to_republished"]["n"] <= 300, phase
        assert got["bare_loop_as_driver"]["p99.9_ms"] >= got["bare_loop_as_driver"]["p50_ms"]
        assert got["robot_loop_beside_baseline"]["n"] > 30, phase  # 3 s of a 30 Hz loop
    headlines = {h["figure"]: h for h in result["headlines"]}
    assert set(headlines) == {
        "input event -> mapper command p99 (real time on, 1 CPU hogs)",
        "robot loop lateness p99.9 at 30 Hz (real time on, 1 CPU hogs)",
    }
    for h in headlines.values():
        assert h["baseline"] > 0 and h["ratio"] == pytest.approx(h["ours"] / h["baseline"])
        assert h["goal"] == "<= 2" and h["met"] == (h["ratio"] <= 2) and h["unit"] == "ms"
    # the report and the progress bar went to stderr
    assert "300/300 reports" in stderr and "headline: input event -> mapper" in stderr
    assert "machine speed, median of" in stderr and "a 64 MB copy ran at" in stderr
    log = Path(tmp_path / "30hz_on" / "launch.log").read_text()
    assert "scheduling: SCHED_FIFO 60" in log
    figures = result["figures"]["rates"]["30"]
    for phase in ("off", "on"):
        got = figures[phase]
        assert got["reports_written"] == 300
        assert 200 < got["event_to_mapper_command"]["n"] <= 300, phase
        assert got["event_to_command_applied"]["n"] > 10, phase
        assert set(got["cameras"]) == {"camera/front", "camera/wrist"}, phase
        log = (tmp_path / f"30hz_{phase}" / "launch.log").read_text()
        assert all(c["frames"] > 30 for c in got["cameras"].values()), (phase, got, log[-3000:])
        assert got["robot_loop"]["lateness_max_ms"] >= got["robot_loop"]["lateness_p50_ms"] >= 0
        assert set(got["gc_in_control_processes"]) == {"input", "mapper", "sim_robot"}, phase
        bare = got["bare_loop"]  # the baseline: on each CPU, 3 s of ticks at the robot's 30 Hz
        assert set(bare["per_cpu"]) == {str(c) for c in os.sched_getaffinity(0)}, phase
        for cpu in bare["per_cpu"].values():
            assert 60 <= cpu["n"] <= 91 and cpu["max_ms"] >= cpu["p50_ms"] >= 0, (phase, bare)
        assert bare["n"] == sum(cpu["n"] for cpu in bare["per_cpu"].values())
    row = figures["compare"]["event_to_mapper_command_p99_ms"]
    assert row["off_on"] == pytest.approx(row["off"] / row["on"])
    assert "event_to_mapper_command_p99_ms" in stderr and "goals (real time on)" in stderr
    assert "baseline_bare_loop_lateness_max_ms" in stderr
    assert "baseline bare loops, real time on, lateness p99/max: CPU " in stderr
    logs = {p: (tmp_path / f"30hz_{p}" / "launch.log").read_text() for p in ("off", "on")}
    assert "scheduling: SCHED_FIFO 60" in logs["on"] and "SCHED_FIFO" not in logs["off"]
