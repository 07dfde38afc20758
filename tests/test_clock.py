"""One clock across machines: the offset estimate on its own, an agent whose clock runs
40 ms ahead (libfaketime) measuring it over Zenoh, and a rig across two network
namespaces whose episode reports it, flags it and is exported with it corrected."""

from __future__ import annotations

import glob
import json
import os
import random
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from teledemo.common.bus import Bus, SubMaster
from teledemo.common.clock import ClockTrack, Exchange, clock_report, estimate
from teledemo.schemas import ClockOffset, topics
from teledemo.tools.lib.clock_sync import ClockServer

from .conftest import LAUNCH, zenoh_override
from .harness import stop_processes, wait_until

MS = 1_000_000
SHIFT_S = 0.04
"""How far ahead libfaketime sets the clock of machine B."""
FAKETIME_SITE = Path(__file__).resolve().parent / "faketime_site"


def faketime_env(shift_s: float = SHIFT_S) -> dict[str, str]:
    """The environment of a process whose wall clock is shift_s ahead: what `faketime -f
    +0.04` sets, without its wrapper process (which would keep signals from the process).
    FAKETIME_DONT_FAKE_MONOTONIC keeps the monotonic clock true, as on a real machine with
    a wrong clock; faketime_site/sitecustomize.py keeps time.sleep working with it."""
    libs = glob.glob("/usr/lib/*/faketime/libfaketime.so.1")
    if not libs:
        pytest.fail("libfaketime is needed: apt-get install faketime (make system-deps)")
    path = os.pathsep.join(p for p in (str(FAKETIME_SITE), os.environ.get("PYTHONPATH")) if p)
    return dict(
        os.environ,
        LD_PRELOAD=libs[0],
        FAKETIME=f"{shift_s:+g}",
        FAKETIME_DONT_FAKE_MONOTONIC="1",
        PYTHONPATH=path,
        PYTHONUNBUFFERED="1",
    )


def exchange(offset_ns: int, out_ns: int, back_ns: int, serve_ns: int, t_ns: int) -> Exchange:
    """The stamps of an exchange started at t_ns (server clock) by a client whose clock
    is offset_ns ahead, with these leg and serving times."""
    t1 = t_ns + offset_ns
    t2 = t_ns + out_ns
    t3 = t2 + serve_ns
    return Exchange(t1, t2, t3, t3 + back_ns + offset_ns)


def test_equal_legs_give_the_offset_exactly():
    e = exchange(40 * MS, out_ns=300_000, back_ns=300_000, serve_ns=50_000, t_ns=10**18)
    assert e.offset_ns == 40 * MS and e.rtt_ns == 600_000


def test_the_true_offset_is_within_half_the_round_trip_whatever_the_legs():
    rng = random.Random(7)
    for _ in range(2000):
        offset = rng.randint(-500 * MS, 500 * MS)
        e = exchange(
            offset,
            rng.randint(0, 5 * MS),
            rng.randint(0, 5 * MS),
            rng.randint(0, MS),
            1_700_000_000 * 10**9,
        )
        est = estimate([e])
        assert abs(est.offset_ns - offset) <= est.uncertainty_ns


def test_the_burst_keeps_its_shortest_round_trip():
    queued = exchange(40 * MS, out_ns=6 * MS, back_ns=200_000, serve_ns=10_000, t_ns=10**18)
    quick = exchange(40 * MS, out_ns=250_000, back_ns=150_000, serve_ns=10_000, t_ns=10**18)
    stepped = Exchange(10**18, 10**18 + 5 * MS, 10**18 + 9 * MS, 10**18 + MS)  # rtt < 0
    est = estimate([queued, quick, stepped])
    assert est.rtt_ns == 400_000 and est.uncertainty_ns == 200_000
    assert est.offset_ns == 40 * MS - 50_000  # the legs' difference, halved
    assert est.samples == 2  # the stepped clock's exchange is not usable
    assert est.sample_time_ns == (quick.received_ns + quick.replied_ns) // 2
    assert estimate([stepped]) is None and estimate([]) is None


def test_a_track_puts_stamps_on_the_reference_clock_between_its_measurements():
    t0 = 1_700_000_000 * 10**9
    track = ClockTrack("A")
    track.add(t0, 40 * MS, 100_000)
    track.add(t0 + 10 * 10**9, 42 * MS, 100_000)  # drifting 0.2 ms a second
    local = np.array([t0 - 10**9, t0 + 40 * MS, t0 + 5 * 10**9 + 41 * MS, t0 + 20 * 10**9])
    assert track.offsets_at(local).tolist() == [40 * MS, 40 * MS, 41 * MS, 42 * MS]
    assert track.to_reference(local)[1] == t0  # exact to the ns
    assert ClockTrack().to_reference([5, 6]).tolist() == [5, 6]


def test_the_report_flags_an_offset_and_a_drift_past_the_threshold():
    t0 = 1_700_000_000 * 10**9
    good, ahead, drifting = ClockTrack("A"), ClockTrack("A"), ClockTrack("A")
    for i in range(5):
        good.add(t0 + i * 10**9, 300_000 + i * 100_000, 80_000)
        ahead.add(t0 + i * 10**9, 40 * MS + 10_000 * i, 150_000)
        drifting.add(t0 + i * 10**9, i * 700_000, 150_000)
    report, flags = clock_report({"good": good, "B": ahead, "C": drifting}, 2.0)
    assert report["B"] == {
        "reference": "A",
        "samples": 5,
        "offset_ms": 40.02,
        "offset_min_ms": 40.0,
        "offset_max_ms": 40.04,
        "uncertainty_ms": 0.15,
        "drift_ms": 0.04,
    }
    assert report["C"]["drift_ms"] == pytest.approx(2.8) and report["good"]["drift_ms"] == 0.4
    assert flags == [
        "clock of B: +40.0 ms from A's (±0.15 ms) > 2 ms",
        "clock of C: drifted +2.8 ms over the episode > 2 ms",
    ]


@pytest.mark.slow
def test_an_agent_measures_its_clock_40_ms_ahead_over_zenoh(zenoh_loopback, prefix):
    """A real agent process under libfaketime, the launcher's clock server in this one."""
    bus = Bus("launch", prefix, zenoh_loopback)
    server = ClockServer(bus, "A")
    sm = SubMaster(bus, [], queued=[topics.CLOCK_OFFSET_ALL])
    agent = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "teledemo.tools.cli",
            "agent",
            "--machine",
            "B",
            "--config",
            str(LAUNCH),
            "--set",
            f"rig.prefix={prefix}",
            "--set",
            zenoh_override(zenoh_loopback),
            "--clock-interval",
            "0.5",
        ],
        env=faketime_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    offsets: list[ClockOffset] = []

    def three() -> bool:
        sm.update(timeout=0.1)
        offsets.extend(m for _t, _r, m in sm.drain() if isinstance(m, ClockOffset))
        assert agent.poll() is None, agent.stdout.read()
        return len(offsets) >= 3

    try:
        wait_until("three clock offsets from B", three, timeout=30)
    finally:
        agent.send_signal(signal.SIGTERM)
        out, _ = agent.communicate(timeout=30)
        server.close()
        bus.close()
    assert agent.returncode == 0, out
    for offset in offsets:
        assert (offset.machine, offset.reference, offset.samples) == ("B", "A", 8)
        assert abs(offset.offset_ns - SHIFT_S * 1e9) < MS, offset
        assert 0 < offset.uncertainty_ns < MS and offset.rtt_ns == pytest.approx(
            2 * offset.uncertainty_ns, abs=1
        )
        # stamped by B's clock, measured on A's
        assert abs(offset.stamp_ns - offset.sample_time_ns - SHIFT_S * 1e9) < 2 * 10**9
    logged = re.search(r"clock: ([+-][\d.]+) ms from A's", out)
    assert logged and abs(float(logged.group(1)) - SHIFT_S * 1e3) < 1.0, out


CODE_BITS = 10
"""The video's frames carry their index as 10 black-or-white bars: one frame is known
again after JPEG, video encoding and decoding."""
VIDEO_FPS = 30
HALF_PERIOD_NS = 10**9 / VIDEO_FPS / 2


def write_coded_video(path: Path, frames: int) -> None:
    import cv2

    width, height = 320, 240
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), VIDEO_FPS, (width, height))
    assert writer.isOpened()
    bar = width // CODE_BITS
    for i in range(frames):
        img = np.zeros((height, width, 3), np.uint8)
        for bit in range(CODE_BITS):
            if i >> bit & 1:
                img[:, bit * bar : (bit + 1) * bar] = 255
        writer.write(img)
    writer.release()


def frame_code(image: np.ndarray) -> int:
    """The index a coded frame shows (HxWx3, any channel order)."""
    bar = image.shape[1] // CODE_BITS
    middle = image[image.shape[0] // 4 : 3 * image.shape[0] // 4]
    return sum(
        1 << bit
        for bit in range(CODE_BITS)
        if middle[:, bit * bar + bar // 4 : (bit + 1) * bar - bar // 4].mean() > 127
    )


def two_machine_rig(tmp_path: Path, prefix: str, video: Path) -> Path:
    """The sim robot, logger, mapper, scripted operator and monitor on A; on B one real
    camera: OpenCV playing a video file, stamped by B's clock as it grabs each frame."""
    data = yaml.safe_load(LAUNCH.read_text())
    data["rig"]["prefix"] = prefix
    data["network"] = "lan"
    data["allow_unauthenticated"] = True  # the namespaces' veth pair is all the network there is
    data["processes"] = [
        {"name": "logger"},
        {"name": "monitor"},
        {"name": "sim_robot"},
        {"name": "camera_front", "module": "cameras", "machine": "B"},
        {"name": "mapper"},
        {"name": "input", "shutdown_on_exit": True},
    ]
    for name in ("bridge", "camera_wrist"):
        data.pop(name, None)
    data["camera_front"] = {
        "cameras": [
            {
                "name": "front",
                "source": str(video),
                "width": 320,
                "height": 240,
                "rate_hz": VIDEO_FPS,
                "loop": True,
            },
        ]
    }
    data["monitor"] = {"log_interval_s": 2}
    data["input"]["device"] = "scripted"
    data["input"]["scripted"].update(
        episodes=1,
        place=False,
        hold_s=2.0,
        wait_for=["robot/state", "episode/status", "camera/front"],
    )
    path = tmp_path / "clock_rig.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def export(data: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "teledemo.tools.cli",
            "export",
            "lerobot",
            str(data),
            "--out",
            str(out),
            "--repo-id",
            "test/clock",
            "--on-gap",
            "hold",
            "--codec",
            "h264",
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env=dict(os.environ, HF_HUB_OFFLINE="1"),
    )
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    return run


def frame_times_vs_ticks(out: Path, recorded: dict[int, list[int]]) -> np.ndarray:
    """For a sample of the dataset's rows: when its camera frame was really captured (its
    recorded stamp less the true shift of B's clock) minus the row's tick, in ns."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("test/clock", root=out)
    (record,) = [json.loads(line) for line in (out / "meta/teledemo_episodes.jsonl").open()]
    errors = []
    for k in np.linspace(0, len(ds) - 1, 40).astype(int):
        tick = record["first_tick_ns"] + int(k * 10**9 / VIDEO_FPS)
        image = (ds[int(k)]["observation.images.front"].numpy().transpose(1, 2, 0) * 255).round()
        stamps = recorded[frame_code(image)]  # that index's frames, one per loop of the video
        stamp = min(stamps, key=lambda s: abs(s - tick))
        errors.append(stamp - SHIFT_S * 1e9 - tick)
    return np.array(errors)


@pytest.mark.slow
def test_a_camera_on_a_machine_40_ms_ahead_is_measured_flagged_and_corrected(
    machines, tmp_path, prefix
):
    """Launcher and A's processes in namespace A; B's agent, its clock 40 ms ahead
    (libfaketime), runs a real OpenCV camera in namespace B."""
    import cv2
    from mcap.reader import make_reader

    from teledemo.schemas.recorded import image_jpeg

    from .harness import Output, cli_argv

    video = tmp_path / "coded.avi"
    write_coded_video(video, 900)  # 30 s: more than the episode, which loops it anyway
    rig = two_machine_rig(tmp_path, prefix, video)
    data = tmp_path / "data"
    agent = subprocess.Popen(
        machines.cmd(
            1, cli_argv("agent", "--machine", "B", "--config", str(rig), "--clock-interval", "1")
        ),
        env=faketime_env() | {"MUJOCO_GL": "egl"},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    agent_out = Output(agent)
    launcher = subprocess.Popen(
        machines.cmd(
            0,
            cli_argv(
                "launch",
                str(rig),
                "--data",
                str(data),
                "--machine",
                "A",
                "--episodes",
                "1",
                "--agent-timeout",
                "30",
            ),
        ),
        env=dict(os.environ, MUJOCO_GL="egl", PYTHONUNBUFFERED="1"),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    out = Output(launcher)
    try:
        assert launcher.wait(timeout=120) == 0, out.text[-4000:]
        # The monitor on A showed B's offset live.
        _, shown = out.wait(r"A/monitor +\| clock B: ([+-][\d.]+) ms ±([\d.]+) from A's", 5)
        assert abs(float(shown.group(1)) - SHIFT_S * 1e3) < 1.0, shown.group(0)
    finally:
        stop_processes((launcher, agent), timeout=30)
        print(f"--- launcher ---\n{out.text[-3000:]}\n--- agent B ---\n{agent_out.text[-3000:]}")
    assert agent.returncode == 0

    (path,) = data.glob("episode_*.mcap")
    offsets, frames = [], {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}["episode"]
        for _s, channel, message in reader.iter_messages(
            topics=["/clock/offset/B", "/camera/front"]
        ):
            if channel.topic == "/camera/front":
                assert channel.metadata["machine"] == "B"
                jpeg = np.frombuffer(image_jpeg(message.data), np.uint8)
                code = frame_code(cv2.imdecode(jpeg, cv2.IMREAD_COLOR))
                frames.setdefault(code, []).append(message.publish_time)
            else:
                offsets.append(json.loads(message.data))
    # Measured: within 1 ms of the 40 ms libfaketime set, in every recorded measurement.
    assert len(offsets) >= 3, offsets
    for o in offsets:
        assert (o["machine"], o["reference"]) == ("B", "A")
        assert abs(o["offset_ns"] - SHIFT_S * 1e9) < MS and 0 < o["uncertainty_ns"] < MS, o
    clock = json.loads(meta["clock"])["B"]
    assert abs(clock["offset_ms"] - SHIFT_S * 1e3) < 1.0 and abs(clock["drift_ms"]) < 1.0, clock
    print(f"measured: {clock}")
    # Flagged, machine B named; the camera's skew also given on A's clock.
    assert meta["flagged"] == "true"
    reasons = json.loads(meta["flag_reasons"])
    # +40 ms measured within 1 ms: +39.x or +40.x in the text.
    assert any(re.match(r"clock of B: \+(39|40)\.\d ms from A's", r) for r in reasons), reasons
    sync = json.loads(meta["sync"])["camera/front"]
    assert sync["machine"] == "B" and "corrected_skew_p99_ms" in sync, sync
    print(f"sync camera/front: {sync}")

    corrected = export(data, tmp_path / "corrected")
    assert re.search(
        r"clock correction: /camera/front from machine B moved by -(39|40)\.\d+ ms",
        corrected.stderr,
    ), corrected.stderr
    kept = export(data, tmp_path / "kept", "--no-clock-correct")
    assert "clock offsets recorded (B +" in kept.stderr and "stamps kept as recorded" in kept.stderr
    # With the correction the exported frames were captured within half a frame period
    # of their rows' robot states; without, about 40 ms before them. Camera and grid run
    # at the same rate, so the miss is about the same on every row: where in [-16.7,
    # 16.7] ms it lies depends on which stream's first sample starts the grid.
    errors = frame_times_vs_ticks(tmp_path / "corrected", frames)
    stale = frame_times_vs_ticks(tmp_path / "kept", frames)
    assert np.abs(errors).max() <= HALF_PERIOD_NS + MS, errors / 1e6
    assert np.all(np.abs(stale) > HALF_PERIOD_NS), stale / 1e6
    print(
        f"frame minus tick, ms: corrected {np.round(errors / 1e6, 1)}; "
        f"uncorrected {np.round(stale / 1e6, 1)}"
    )
