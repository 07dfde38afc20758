"""The whole rig, for real: `teledemo launch` starts every process, the scripted operator
records episodes, and we read the MCAP files back with the mcap library."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from teledemo.schemas import SCHEMA_VERSION

from .conftest import LAUNCH, free_port, zenoh_loopback, zenoh_override  # noqa: F401

CAMERAS = ("front", "wrist")
EXPECTED_TOPICS = {
    "/camera/front",
    "/camera/wrist",
    "/robot/state",
    "/robot/command",
    "/sim/state",
    "/input/scripted",
    "/episode/control",
    "/episode/status",
    "/heartbeat/sim_robot",
}


def launch_cmd(data: Path, zenoh_section: dict, prefix: str, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "teledemo.tools.cli", "launch", str(LAUNCH),
        "--data", str(data),
        "--set", "input.device=scripted",
        "--set", f"rig.prefix={prefix}",
        "--set", zenoh_override(zenoh_section),
        *extra,
    ]  # fmt: skip


def read_episode(path: Path) -> dict:
    """Every message of an episode, decoded, per topic, plus metadata."""
    out: dict = {"topics": {}, "metadata": {}}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        out["metadata"] = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "json":
                body = json.loads(message.data)
            else:
                body = reader_decode(schema, message)
            out["topics"].setdefault(channel.topic, []).append((message, body))
    return out


_decoders = DecoderFactory()


def reader_decode(schema, message):
    return _decoders.decoder_for("protobuf", schema)(message.data)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Run the default rig headless for 2 episodes once; all tests below read its output."""
    data = tmp_path_factory.mktemp("data")
    gen = zenoh_loopback.__wrapped__()
    section = next(gen)
    prefix = f"teledemo/test/e2e_{free_port()}"
    try:
        run = subprocess.run(
            launch_cmd(data, section, prefix, "--episodes", "2"),
            capture_output=True,
            text=True,
            timeout=240,
        )
    finally:
        next(gen, None)  # closes the router
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    files = sorted(data.glob("episode_*.mcap"))
    return {
        "data": data,
        "run": run,
        "files": files,
        "episodes": [read_episode(f) for f in files],
    }


def test_two_episodes_saved_and_reported(recorded):
    assert [f.name for f in recorded["files"]] == ["episode_000000.mcap", "episode_000001.mcap"]
    assert not list(recorded["data"].glob("*.part"))
    assert "2 episode(s) saved this run" in recorded["run"].stdout
    assert str(recorded["files"][0]) in recorded["run"].stdout


def test_every_topic_is_present(recorded):
    for ep in recorded["episodes"]:
        assert EXPECTED_TOPICS <= set(ep["topics"])


def test_camera_frame_counts_match_rate_times_duration(recorded):
    for ep in recorded["episodes"]:
        meta = ep["metadata"]["episode"]
        start, end = int(meta["start_time_ns"]), int(meta["end_time_ns"])
        expected = 30.0 * (end - start) / 1e9
        for cam in CAMERAS:
            # Frames captured while the episode was recording (a camera running behind at
            # start also delivers a few frames captured just before it).
            stamps = [m.publish_time for m, _ in ep["topics"][f"/camera/{cam}"]]
            count = sum(start <= t <= end for t in stamps)
            assert abs(count - expected) <= 0.05 * expected, (cam, count, expected)


def test_images_are_real_jpegs_synchronized_with_sim_state(recorded):
    import cv2

    for ep in recorded["episodes"]:
        sim_stamps = {m.publish_time for m, _ in ep["topics"]["/sim/state"]}
        for cam in CAMERAS:
            frames = ep["topics"][f"/camera/{cam}"]
            for message, image in frames:
                assert image.format == "jpeg" and image.frame_id == cam
                stamp = image.timestamp.seconds * 10**9 + image.timestamp.nanos
                assert stamp == message.publish_time
                assert message.log_time >= message.publish_time
            # A frame carries the exact stamp of the sim state it shows. Frames of states
            # from before the episode's first recorded state have no match to look for.
            first = min(sim_stamps)
            later = [m.publish_time for m, _ in frames if m.publish_time >= first]
            matched = sum(t in sim_stamps for t in later)
            assert matched >= 0.95 * len(later), (cam, matched, len(later))
            pixels = cv2.imdecode(np.frombuffer(frames[-1][1].data, np.uint8), cv2.IMREAD_COLOR)
            assert pixels.shape == (480, 640, 3) and pixels.std() > 10


def test_robot_state_and_commands_show_the_arm_moved(recorded):
    for ep in recorded["episodes"]:
        states = [body for _, body in ep["topics"]["/robot/state"]]
        commands = [body for _, body in ep["topics"]["/robot/command"]]
        assert len(commands) > 30 and any(np.any(np.array(c["ee_delta"]) != 0) for c in commands)
        ee = np.array([s["ee_pos"] for s in states])
        joints = np.array([s["joint_pos"] for s in states])
        assert ee[:, 2].max() - ee[:, 2].min() > 0.1  # it went down to the cube and lifted
        assert np.abs(joints - joints[0]).max() > 0.1
        assert max(s["gripper"] for s in states) > 0.2  # the gripper closed
        seqs = [m.sequence for m, _ in ep["topics"]["/robot/state"]]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


def test_metadata_is_right(recorded):
    for index, ep in enumerate(recorded["episodes"]):
        meta = ep["metadata"]["episode"]
        assert meta["index"] == str(index)
        assert meta["task"] == "pick up the red cube"
        assert meta["success"] == "true"  # the scripted operator held the cube at the top
        assert meta["schema_version"] == str(SCHEMA_VERSION)
        assert meta["robot_type"] == "teledemo_sim_arm"
        assert meta["ended_by"] == "stop"
        counts = json.loads(meta["message_counts"])
        assert counts == {t.lstrip("/"): len(v) for t, v in ep["topics"].items()}
        assert 1.0 < float(meta["duration_s"]) < 30.0


def test_inspect_json_agrees(recorded):
    out = subprocess.run(
        [sys.executable, "-m", "teledemo.tools.cli", "inspect", str(recorded["data"]), "--json"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    infos = json.loads(out.stdout)["episodes"]
    assert len(infos) == 2
    for info, ep in zip(infos, recorded["episodes"], strict=True):
        assert {t: v["count"] for t, v in info["topics"].items()} == {
            t: len(v) for t, v in ep["topics"].items()
        }
        assert info["metadata"]["episode"]["index"] == ep["metadata"]["episode"]["index"]
        assert sorted(info["cameras"]) == ["/camera/front", "/camera/wrist"]
        for cam in CAMERAS:
            stamps = [m.publish_time for m, _ in ep["topics"][f"/camera/{cam}"]]
            gap = max(b - a for a, b in zip(stamps, stamps[1:], strict=False)) / 1e9
            assert info["topics"][f"/camera/{cam}"]["max_gap_s"] == pytest.approx(gap, abs=1e-6)
        logs = [m.log_time for msgs in ep["topics"].values() for m, _ in msgs]
        assert info["duration_s"] == pytest.approx((max(logs) - min(logs)) / 1e9, abs=1e-3)


def test_sigint_mid_episode_leaves_a_complete_mcap(tmp_path, zenoh_loopback):
    prefix = f"teledemo/test/sigint_{free_port()}"
    proc = subprocess.Popen(
        launch_cmd(
            tmp_path, zenoh_loopback, prefix,
            "--set", "input.scripted.phase_timeout_s=30",
            "--set", "input.scripted.cube_pos=[0.4, 0.3, 0.4]",  # slow, out of reach
        ),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while not list(tmp_path.glob("episode_*.mcap.part")):
            if time.monotonic() > deadline or proc.poll() is not None:
                proc.kill()
                pytest.fail("no episode started:\n" + proc.communicate()[0][-4000:])
            time.sleep(0.1)
        time.sleep(2.0)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out[-3000:]
    assert not list(tmp_path.glob("*.part"))
    (path,) = tmp_path.glob("episode_*.mcap")
    ep = read_episode(path)
    meta = ep["metadata"]["episode"]
    assert meta["ended_by"] == "shutdown"
    assert float(meta["duration_s"]) >= 1.9
    for cam in CAMERAS:
        assert len(ep["topics"][f"/camera/{cam}"]) >= 50
    assert len(ep["topics"]["/robot/state"]) >= 50
    # The input stopped first and the logger last: the episode's end covers both.
    stopped = re.findall(r"^launch\s+\| stopped (\w+) \((-?\d+)\)$", out, re.MULTILINE)
    assert [name for name, _ in stopped] == [
        "input", "mapper", "camera_wrist", "camera_front", "sim_robot", "monitor", "logger"
    ]  # fmt: skip
    assert all(rc == "0" for _, rc in stopped)


def test_a_killed_supervisor_leaves_no_orphans_and_loses_no_episode(tmp_path, zenoh_loopback):
    prefix = f"teledemo/test/kill_{free_port()}"
    proc = subprocess.Popen(
        launch_cmd(tmp_path, zenoh_loopback, prefix, "--set", "input.scripted.hold_s=30"),
        stdout=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob("episode_*.mcap.part")):
        assert time.monotonic() < deadline and proc.poll() is None, "no episode started"
        time.sleep(0.1)
    time.sleep(1.0)
    children = subprocess.run(
        ["pgrep", "-P", str(proc.pid)], capture_output=True, text=True
    ).stdout.split()
    assert len(children) == 7
    proc.kill()  # SIGKILL: the supervisor gets no chance to stop anything itself
    proc.wait()
    deadline = time.monotonic() + 30
    alive = children
    while alive and time.monotonic() < deadline:
        alive = [
            pid
            for pid in children
            if Path(f"/proc/{pid}").exists()
            and "teledemo" in Path(f"/proc/{pid}/cmdline").read_text(errors="replace")
        ]
        time.sleep(0.2)
    survivors = [Path(f"/proc/{pid}/cmdline").read_text().replace("\0", " ") for pid in alive]
    assert alive == [], f"processes outlived their supervisor: {survivors}"
    (path,) = tmp_path.glob("episode_*.mcap")  # the logger closed the open episode
    assert read_episode(path)["metadata"]["episode"]["ended_by"] == "shutdown"


def test_restart_policy_and_duration(tmp_path, zenoh_loopback):
    """A crashed process is restarted by its policy; --duration ends the run by itself."""
    prefix = f"teledemo/test/restart_{free_port()}"
    proc = subprocess.Popen(
        launch_cmd(tmp_path, zenoh_loopback, prefix, "--duration", "12"),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []
    try:
        for line in proc.stdout:
            lines.append(line)
            found = re.search(r"started sim_robot \(pid (\d+)\)", line)
            if found:
                time.sleep(3.0)
                os.kill(int(found.group(1)), signal.SIGKILL)
                break
        lines += proc.stdout.readlines()
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    out = "".join(lines)
    assert "sim_robot exited with -9; restarting in 0.5 s" in out, out[-3000:]
    assert len(re.findall(r"started sim_robot \(pid \d+\)", out)) == 2
    assert "stopping (12 s elapsed)" in out
    assert proc.returncode == 0


def test_inspect_draws_a_contact_sheet(recorded, tmp_path):
    import cv2

    out = tmp_path / "sheet.png"
    subprocess.run(
        [sys.executable, "-m", "teledemo.tools.cli", "inspect", str(recorded["files"][0]),
         "--contact-sheet", str(out)],
        capture_output=True, text=True, timeout=60, check=True,
    )  # fmt: skip
    sheet = cv2.imread(str(out))
    assert sheet.shape == (2 * 240, 6 * 320, 3)  # a row per camera, six moments each
    top, bottom = sheet[:240].astype(float), sheet[240:].astype(float)
    assert np.abs(top - bottom).mean() > 10  # two different cameras, not one twice
