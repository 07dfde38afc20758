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

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from teledemo.common.config import load_launch
from teledemo.schemas import SCHEMA_VERSION

from .conftest import LAUNCH, free_port
from .recordings import CAMERA_HZ, launch_cmd

pytestmark = pytest.mark.slow  # every test here starts processes

CAMERAS = ("front", "wrist")
EXPECTED_TOPICS = {
    "/camera/front",
    "/camera/wrist",
    "/robot/state",
    "/robot/command",
    "/sim/state",
    "/input/scripted",
    "/episode/request",
    "/episode/reply",
    "/episode/status",
    "/heartbeat/sim_robot",
    "/robot/joint_states",
    "/robot/ee_pose",
    "/tf",
    "/log",
}
LAYOUT = Path(__file__).resolve().parent.parent / "tools" / "layouts" / "default_rig.json"


def read_episode(path: Path) -> dict:
    """Every message of an episode, decoded, per topic, plus metadata."""
    out: dict = {"topics": {}, "metadata": {}}
    decoders = DecoderFactory()  # per file: it caches decoders by schema id
    with open(path, "rb") as f:
        reader = make_reader(f)
        out["metadata"] = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "json":
                body = json.loads(message.data)
                assert schema.encoding == "jsonschema"
                # Decodes with its declared schema, as Foxglove would.
                jsonschema.validate(body, json.loads(schema.data))
            else:
                assert channel.message_encoding == "protobuf" and schema.encoding == "protobuf"
                body = decoders.decoder_for("protobuf", schema)(message.data)
            out["topics"].setdefault(channel.topic, []).append((message, body))
    return out


@pytest.fixture(scope="module")
def recorded(scripted_episodes):
    """The session's 2 scripted episodes of the default rig (cameras at CAMERA_HZ), read
    back once; all tests below read them."""
    return {
        "data": scripted_episodes.data,
        "run": scripted_episodes.run,
        "files": scripted_episodes.files,
        "episodes": [read_episode(f) for f in scripted_episodes.files],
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
        expected = CAMERA_HZ * (end - start) / 1e9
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
        assert len(commands) > 30 and any(np.any(np.array(c["ee_velocity"]) != 0) for c in commands)
        ee = np.array([s["ee_pos"] for s in states])
        joints = np.array([s["joint_pos"] for s in states])
        assert ee[:, 2].max() - ee[:, 2].min() > 0.1  # it went down to the cube and lifted
        assert np.abs(joints - joints[0]).max() > 0.1
        assert max(s["gripper"] for s in states) > 0.2  # the gripper closed
        seqs = [m.sequence for m, _ in ep["topics"]["/robot/state"]]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


def test_foxglove_3d_channels_follow_the_robot(recorded):
    for ep in recorded["episodes"]:
        states = [body for _, body in ep["topics"]["/robot/state"]]
        joints = [body for _, body in ep["topics"]["/robot/joint_states"]]
        poses = [body for _, body in ep["topics"]["/robot/ee_pose"]]
        assert len(joints) == len(poses) == len(states)
        assert [j.name for j in joints[-1].joints] == states[-1]["joint_names"]
        assert [j.position for j in joints[-1].joints] == pytest.approx(states[-1]["joint_pos"][:6])
        last = poses[-1].pose.position
        assert [last.x, last.y, last.z] == pytest.approx(states[-1]["ee_pos"])
        assert poses[-1].frame_id == "world"
        tf = [body for _, body in ep["topics"]["/tf"]]
        children = {t.child_frame_id: t for t in tf[-1].transforms}
        assert {"hand", "cube", "bin"} <= set(children)
        assert all(t.parent_frame_id == "world" for t in tf[-1].transforms)
        # The frames move as the arm does: the hand's frame, message by message, keeps the
        # ee site's fixed 0.09 m from the robot state of the same stamp, and so travels
        # as far as the end effector (a frozen /tf keeps the first pose and fails both).
        by_stamp = {m.publish_time: body for m, body in ep["topics"]["/robot/state"]}
        hand_z, offsets = [], []
        for message, frames in ep["topics"]["/tf"]:
            hand = next(t for t in frames.transforms if t.child_frame_id == "hand")
            stamp = hand.timestamp.seconds * 10**9 + hand.timestamp.nanos
            assert stamp == message.publish_time
            if stamp in by_stamp:
                p = hand.translation
                offsets.append(
                    np.linalg.norm([p.x, p.y, p.z] - np.array(by_stamp[stamp]["ee_pos"]))
                )
                hand_z.append(p.z)
        assert len(offsets) >= 0.95 * len(tf)
        assert np.allclose(offsets, 0.09, atol=1e-3), (min(offsets), max(offsets))
        assert max(hand_z) - min(hand_z) > 0.1
        logs = [body for _, body in ep["topics"]["/log"]]
        assert any("recording episode" in log.message and log.name == "logger" for log in logs)


def test_layout_names_only_recorded_topics(recorded):
    layout = json.loads(LAYOUT.read_text())
    assert set(layout["configById"]) == set(
        re.findall(r'"(\w+![\w]+)"', json.dumps(layout["layout"]))
    )
    topics = set(recorded["episodes"][0]["topics"])
    named = set()
    for config in layout["configById"].values():
        for key in ("topicToRender", "topicPath"):
            if key in config:
                named.add(config[key].split(".")[0])
        if "imageMode" in config and "imageTopic" in config["imageMode"]:
            named.add(config["imageMode"]["imageTopic"])
        for path in config.get("paths", []):
            named.add(re.match(r"(/[\w/]+)", path["value"]).group(1))
        named |= {t for t in config.get("topics", {}) if t.startswith("/")}
    named.discard("/input/keyboard")  # plotted for keyboard rigs; this run was scripted
    assert named and named <= topics, named - topics


def test_sync_report_is_clean_for_the_sim(recorded):
    for ep in recorded["episodes"]:
        meta = ep["metadata"]["episode"]
        sync = json.loads(meta["sync"])
        for cam in CAMERAS:
            report = sync[f"camera/{cam}"]
            assert report["frames"] == len(ep["topics"][f"/camera/{cam}"])
            assert report["skew_p99_ms"] <= 1.0  # a sim frame has its state's exact stamp
            assert report["outside_state_span"] <= 3  # the first frames, from before start
            assert 0.9 * CAMERA_HZ < report["rate_hz"] < 1.1 * CAMERA_HZ
        assert sync["robot/state"]["frames"] == len(ep["topics"]["/robot/state"])
        assert meta["flagged"] in ("true", "false")
        assert (meta["flagged"] == "true") == bool(json.loads(meta["flag_reasons"]))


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
        assert counts == {t: len(v) for t, v in ep["topics"].items()}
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
    summary = json.loads(out.stdout)["summary"]
    assert summary["episodes"] == 2 and summary["success_ratio"] == 1.0
    assert summary["tasks"] == {
        "pick up the red cube": {"episodes": 2, "success": 2, "failure": 0, "unknown": 0}
    }
    assert summary["total_duration_s"] == pytest.approx(sum(i["duration_s"] for i in infos))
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
            tmp_path,
            zenoh_loopback,
            prefix,
            "--set",
            "input.scripted.phase_timeout_s=30",
            "--set",
            "input.scripted.cube_pos=[0.4, 0.3, 0.4]",  # slow, out of reach
        ),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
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
    stopped = re.findall(r"^launch\s+\| (\w+) stopped \((-?\d+)\)$", out, re.MULTILINE)
    assert [name for name, _ in stopped] == [
        "input",
        "mapper",
        "camera_wrist",
        "camera_front",
        "sim_robot",
        "web",
        "bridge",
        "monitor",
        "logger",
    ]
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
    assert len(children) == len(load_launch(LAUNCH).processes)  # one each, no more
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
            found = re.search(r"sim_robot running pid (\d+)", line)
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
    assert "sim_robot restarting exited with -9; restarting in 0.5 s" in out, out[-3000:]
    # starting, then running (its liveliness token seen) after the restart too
    assert re.search(
        r"sim_robot restarting .*\n(.*\n)*.*sim_robot starting pid .*\n(.*\n)*.*sim_robot running pid",
        out,
    )
    assert len(re.findall(r"sim_robot starting pid \d+", out)) == 2
    assert "stopping (12 s elapsed)" in out
    assert proc.returncode == 0


def test_inspect_draws_a_contact_sheet(recorded, tmp_path):
    import cv2

    out = tmp_path / "sheet.png"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "teledemo.tools.cli",
            "inspect",
            str(recorded["files"][0]),
            "--contact-sheet",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    sheet = cv2.imread(str(out))
    assert sheet.shape == (2 * 240, 6 * 320, 3)  # a row per camera, six moments each
    top, bottom = sheet[:240].astype(float), sheet[240:].astype(float)
    assert np.abs(top - bottom).mean() > 10  # two different cameras, not one twice


def test_inspect_writes_a_readable_png_report(recorded, tmp_path):
    import cv2

    out = tmp_path / "report.png"
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "teledemo.tools.cli",
            "inspect",
            str(recorded["files"][0]),
            "--report",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    assert "sync:" in run.stdout and "camera/front" in run.stdout
    report = cv2.imread(str(out))
    assert report is not None and report.shape[1] >= 1000 and report.shape[0] >= 900
    # Plots (mostly white), camera frames (coloured), the sync text: not one flat picture.
    rows = report.reshape(report.shape[0], -1).std(axis=1)
    assert (rows > 40).mean() > 0.2
