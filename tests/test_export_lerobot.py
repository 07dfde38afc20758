"""`teledemo export lerobot`, judged by LeRobot's own loader.

Three sim episodes are recorded by the real rig with the scripted operator; the wrist
camera is killed in the second (the supervisor restarts it); the first is relabelled a
failure.
Every check below reads the dataset back with `LeRobotDataset` and compares it with
values this file computes from the MCAP on its own.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from .conftest import free_port, loopback_router
from .harness import cli
from .recordings import launch_cmd

pytestmark = [pytest.mark.lerobot, pytest.mark.slow]
os.environ.setdefault("HF_HUB_OFFLINE", "1")  # the datasets are local: never ask the hub
FPS = 30


def kill_wrist_camera_in_second_episode(
    prefix: str, data: Path, stop: threading.Event, killed: list
) -> None:
    """SIGKILL the wrist camera once episode 1 has been recording 0.7 s (a scripted
    episode lasts 2 s or more, and the camera's restart over 0.4 s must fit in it): the
    supervisor restarts it, and until then that camera captures nothing (a real gap). A SIGSTOP
    would not do: a sim camera renders the states it missed once it runs again.
    The pids killed go into `killed`, and a note if episode 1 had ended by then, for the
    main thread to check (an assert here, in a thread, would only be a warning)."""
    while not stop.is_set() and not (data / "episode_000001.mcap.part").exists():
        time.sleep(0.05)
    if stop.is_set():
        return
    time.sleep(0.7)
    # The supervisor's command line names the prefix; its children only their --name.
    sup = subprocess.run(["pgrep", "-f", f"cli launch .*{prefix}"], capture_output=True, text=True)
    pids = []
    for parent in sup.stdout.split():
        out = subprocess.run(
            ["pgrep", "-P", parent, "-f", "name camera_wrist$"], capture_output=True, text=True
        )
        pids += [int(p) for p in out.stdout.split()]
    for pid in pids:
        os.kill(pid, signal.SIGKILL)
        killed.append(pid)
    if not (data / "episode_000001.mcap.part").exists():
        killed.append("late: episode 1 was no longer recording")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    data = tmp_path_factory.mktemp("data")
    with loopback_router() as section:
        prefix = f"teledemo/test/export_{free_port()}"
        stop = threading.Event()
        killed: list[int] = []
        freezer = threading.Thread(
            target=kill_wrist_camera_in_second_episode, args=(prefix, data, stop, killed)
        )
        freezer.start()
        try:
            run = subprocess.run(
                launch_cmd(data, section, prefix, "--episodes", "3"),
                capture_output=True,
                text=True,
                timeout=300,
            )
        finally:
            stop.set()
            freezer.join()
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    assert killed and not any(isinstance(k, str) for k in killed), (
        f"the wrist camera was not killed while episode 1 recorded: {killed}\n" + run.stdout[-3000:]
    )
    files = sorted(data.glob("episode_*.mcap"))
    assert len(files) == 3
    out = cli("episode", "label", str(files[0]), "--failure")
    assert out.returncode == 0, out.stderr
    return data


def source_streams(path: Path) -> dict:
    """Stamps and values straight from the MCAP, for the checks."""
    out: dict = {"state": [], "command": [], "frames": {}}
    decoders = DecoderFactory()
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.topic == "/robot/state":
                out["state"].append((message.publish_time, json.loads(message.data)))
            elif channel.topic == "/robot/command":
                out["command"].append((message.publish_time, json.loads(message.data)))
            elif channel.topic.startswith("/camera/") and channel.message_encoding == "protobuf":
                image = decoders.decoder_for("protobuf", schema)(message.data)
                name = channel.topic.rsplit("/", 1)[1]
                out["frames"].setdefault(name, []).append((message.publish_time, bytes(image.data)))
    return out


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions w, x, y, z."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def rotate_part_way(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    """The orientation a fraction w of the shorter rotation from a to b: a times the
    relative rotation raised to the power w (axis and angle), not a slerp formula."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    rel = qmul(a * [1, -1, -1, -1], b)
    rel = -rel if rel[0] < 0 else rel
    half = np.arccos(min(1.0, rel[0]))
    if half < 1e-9:
        return a
    axis = rel[1:] / np.sin(half)
    return qmul(a, np.array([np.cos(w * half), *(np.sin(w * half) * axis)]))


def expected(
    src: dict, on_gap: str = "drop", tolerance_s: float | None = None, action: str = "joint-target"
) -> dict:
    """What the export must write, by brute force over every raw message, to the rule
    tools/export.py states (and tools/lib/resample.py implements):
    - ticks k/FPS s after the latest first message of state, command and each camera, as
      long as they are not after the earliest last one (stamp: start + floor(k 1e9/FPS) ns);
    - per camera, the frame whose stamp is nearest the tick among all its frames (a tie
      to the earlier); further than the tolerance (default half a period) is a gap, and
      a tick with a gap is left out;
    - joint positions and ee position linear between the last state at or before the
      tick and the first after it, the orientation turned the same fraction of the way;
      the gripper of the last state at or before;
    - action: that state's joint target and the last command's gripper at or before the
      tick (`delta`: that command's move over one frame, its ee_velocity / FPS, or its
      ee_delta in recordings made before commands carried velocities; and its gripper).
    """
    tol = Fraction(1, 2 * FPS) if tolerance_s is None else Fraction(tolerance_s)
    firsts = [src["state"][0][0], src["command"][0][0]] + [v[0][0] for v in src["frames"].values()]
    lasts = [src["state"][-1][0], src["command"][-1][0]] + [
        v[-1][0] for v in src["frames"].values()
    ]
    start, end = max(firsts), min(lasts)
    rows, gaps, grid = [], 0, 0
    k = 0
    while k * 10**9 <= (end - start) * FPS:
        t = start + k * 10**9 // FPS
        k += 1
        grid += 1
        chosen, gap = {}, False
        for name, frames in sorted(src["frames"].items()):
            i = min(range(len(frames)), key=lambda j: (abs(frames[j][0] - t), frames[j][0]))
            gap |= Fraction(abs(frames[i][0] - t), 10**9) > tol
            chosen[name] = i
        gaps += gap
        if gap and on_gap == "drop":
            continue
        at_or_before = [r for r in src["state"] if r[0] <= t]
        after = [r for r in src["state"] if r[0] > t]
        t0, s0 = max(at_or_before, key=lambda r: r[0])
        t1, s1 = min(after, key=lambda r: r[0]) if after else (t0, s0)
        w = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)

        def between(key: str, s0=s0, s1=s1, w=w) -> np.ndarray:
            return np.array(s0[key]) + (np.array(s1[key]) - np.array(s0[key])) * w

        cmd = max((r for r in src["command"] if r[0] <= t), key=lambda r: r[0])[1]
        if action == "delta":
            move = (
                [v / FPS for v in cmd["ee_velocity"]] if "ee_velocity" in cmd else cmd["ee_delta"]
            )
            act = [*move, cmd["gripper"]]
        else:
            act = [*s0["joint_target"], cmd["gripper"]]
        rows.append(
            {
                "t": t,
                "state": [*between("joint_pos"), s0["gripper"]],
                "action": act,
                "ee_pos": between("ee_pos"),
                "ee_quat": rotate_part_way(np.array(s0["ee_quat"]), np.array(s1["ee_quat"]), w),
                "frames": chosen,
            }
        )
    return {"rows": rows, "gaps": gaps, "grid": grid}


def same_orientation(a, b) -> bool:
    return min(np.abs(np.asarray(a) - b).max(), np.abs(np.asarray(a) + b).max()) < 1e-4


def load(root: Path, **kwargs):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("test/teledemo", root=root, **kwargs)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(float) - b.astype(float)) ** 2)
    return 10 * np.log10(255.0**2 / max(mse, 1e-9))


@pytest.fixture(scope="module")
def exported(recorded, tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "dataset"
    run = cli("export", "lerobot", str(recorded), "--out", str(out), "--repo-id", "test/teledemo")
    assert run.returncode == 0, run.stderr[-3000:]
    return out, run


def test_default_export_skips_the_failure_and_loads_in_lerobot(recorded, exported):
    out, run = exported
    assert "skipped episode_000000.mcap: success=false" in run.stderr
    ds = load(out)
    assert ds.meta.total_episodes == 2 and ds.meta.fps == FPS
    assert ds.meta.robot_type == "teledemo_sim_arm"
    feats = ds.meta.features
    joints = source_streams(recorded / "episode_000001.mcap")["state"][0][1]["joint_names"]
    assert len(joints) == 6
    assert feats["observation.state"]["names"] == [*joints, "gripper"]
    assert feats["action"]["names"] == [*joints, "gripper"]  # the joint target, by default
    assert feats["observation.ee_pose"]["names"] == ["x", "y", "z", "qw", "qx", "qy", "qz"]
    for cam in ("front", "wrist"):
        assert list(feats[f"observation.images.{cam}"]["shape"]) == [480, 640, 3]
    assert set(ds.meta.tasks.index) == {"pick up the red cube"}
    sidecar = [
        json.loads(x) for x in (out / "meta/teledemo_episodes.jsonl").read_text().splitlines()
    ]
    assert [Path(r["source"]).name for r in sidecar] == [
        "episode_000001.mcap",
        "episode_000002.mcap",
    ]
    assert all(r["success"] is True and r["action"] == "joint-target" for r in sidecar)


def test_state_action_and_images_match_the_mcap_at_every_tick(recorded, exported):
    out, _ = exported
    ds = load(out)
    sidecar = [
        json.loads(x) for x in (out / "meta/teledemo_episodes.jsonl").read_text().splitlines()
    ]
    starts = np.cumsum([0] + [r["frames"] for r in sidecar])
    for ep, record in enumerate(sidecar):
        src = source_streams(Path(record["source"]))
        want = expected(src)
        assert record["frames"] == len(want["rows"]) and record["gap_ticks"] == want["gaps"]
        assert record["grid_ticks"] == want["grid"]
        for k, row in enumerate(want["rows"]):
            item = ds.hf_dataset[int(starts[ep] + k)]
            assert np.allclose(item["observation.state"], row["state"], atol=1e-5), (ep, k)
            assert np.allclose(item["action"], row["action"], atol=1e-5), (ep, k)
            pose = item["observation.ee_pose"].numpy()
            assert np.allclose(pose[:3], row["ee_pos"], atol=1e-5), (ep, k)
            assert same_orientation(pose[3:], row["ee_quat"]), (ep, k)
        for k in np.linspace(0, len(want["rows"]) - 1, 5).astype(int):
            item = ds[int(starts[ep] + k)]
            for cam, i in want["rows"][k]["frames"].items():
                jpeg = cv2.imdecode(
                    np.frombuffer(src["frames"][cam][i][1], np.uint8), cv2.IMREAD_COLOR
                )
                video = (item[f"observation.images.{cam}"].numpy().transpose(1, 2, 0) * 255).round()
                assert psnr(video[:, :, ::-1], jpeg) > 30.0, (ep, k, cam)


def test_the_camera_gap_is_counted_and_handled(recorded, exported, tmp_path):
    out, run = exported
    sidecar = [
        json.loads(x) for x in (out / "meta/teledemo_episodes.jsonl").read_text().splitlines()
    ]
    frozen = next(r for r in sidecar if r["source"].endswith("episode_000001.mcap"))
    assert frozen["gap_ticks"] >= 12  # the camera's restart takes well over 0.4 s
    with open(frozen["source"], "rb") as f:  # and the sync report saw the same gap
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}["episode"]
    assert json.loads(meta["sync"])["camera/wrist"]["max_interval_s"] > 12 / FPS
    assert f"{frozen['gap_ticks']} of {frozen['grid_ticks']} ticks with a camera gap" in run.stderr
    fail = cli(
        "export",
        "lerobot",
        str(recorded),
        "--out",
        str(tmp_path / "f"),
        "--repo-id",
        "t/f",
        "--episodes",
        "1",
        "--on-gap",
        "fail",
    )
    assert (
        fail.returncode == 1
        and "episode_000001.mcap" in fail.stderr
        and "--on-gap fail" in fail.stderr
    )
    assert not (tmp_path / "f").exists() and not list(tmp_path.glob(".f.staging-*"))
    hold = cli(
        "export",
        "lerobot",
        str(recorded),
        "--out",
        str(tmp_path / "h"),
        "--repo-id",
        "t/h",
        "--episodes",
        "1",
        "--on-gap",
        "hold",
    )
    assert hold.returncode == 0, hold.stderr
    assert load(tmp_path / "h").meta.total_frames == frozen["grid_ticks"]


def test_delta_timestamps_query(exported):
    out, _ = exported
    ds = load(
        out,
        delta_timestamps={"action": [0.0, 1 / FPS, 2 / FPS], "observation.state": [-1 / FPS, 0.0]},
    )
    item = ds[5]
    assert tuple(item["action"].shape) == (3, 7) and tuple(item["observation.state"].shape) == (
        2,
        7,
    )
    assert np.allclose(item["action"][0], ds.hf_dataset[5]["action"], atol=1e-6)


def test_include_failed_and_incremental_export(recorded, tmp_path):
    out = tmp_path / "inc"
    first = cli(
        "export",
        "lerobot",
        str(recorded),
        "--out",
        str(out),
        "--repo-id",
        "t/inc",
        "--include-failed",
        "--episodes",
        "0",
        "--codec",
        "h264",
    )
    assert first.returncode == 0, first.stderr
    assert load(out).meta.total_episodes == 1
    more = cli(
        "export",
        "lerobot",
        str(recorded),
        "--out",
        str(out),
        "--repo-id",
        "t/inc",
        "--include-failed",
        "--codec",
        "h264",
    )
    assert more.returncode == 0, more.stderr
    assert "exported 2 episode(s)" in more.stdout  # only the two it did not have
    ds = load(out)
    assert ds.meta.total_episodes == 3
    sidecar = [
        json.loads(x) for x in (out / "meta/teledemo_episodes.jsonl").read_text().splitlines()
    ]
    assert [r["success"] for r in sidecar] == [False, True, True]
    assert [r["episode_index"] for r in sidecar] == [0, 1, 2]
    again = cli(
        "export",
        "lerobot",
        str(recorded),
        "--out",
        str(out),
        "--repo-id",
        "t/inc",
        "--include-failed",
    )
    assert again.returncode == 0 and "nothing to export" in again.stdout
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    (bad / "meta/teledemo_episodes.jsonl").write_text("")
    mismatch = cli(
        "export",
        "lerobot",
        str(recorded),
        "--out",
        str(bad),
        "--repo-id",
        "t/inc",
        "--include-failed",
        "--fps",
        "15",
        "--episodes",
        "0",
    )
    assert mismatch.returncode == 1 and "15" in mismatch.stderr and "fps" in mismatch.stderr


def test_sigkill_mid_export_leaves_the_old_dataset_loadable(recorded, tmp_path):
    out = tmp_path / "kill"
    first = cli(
        "export",
        "lerobot",
        str(recorded),
        "--out",
        str(out),
        "--repo-id",
        "t/kill",
        "--episodes",
        "1",
    )
    assert first.returncode == 0, first.stderr
    before = sorted(str(p.relative_to(out)) for p in out.rglob("*"))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "teledemo.tools.cli",
            "export",
            "lerobot",
            str(recorded),
            "--out",
            str(out),
            "--repo-id",
            "t/kill",
            "--include-failed",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".kill.staging-*/data")) and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(2.0)  # well into the new episodes
    assert proc.poll() is None, "the export ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*")) == before
    ds = load(out)
    assert ds.meta.total_episodes == 1 and len(ds) == ds.meta.total_frames
    again = cli(
        "export",
        "lerobot",
        str(recorded),
        "--out",
        str(out),
        "--repo-id",
        "t/kill",
        "--include-failed",
    )
    assert again.returncode == 0, again.stderr
    assert load(out).meta.total_episodes == 3
    assert not list(tmp_path.glob(".kill.staging-*"))  # the killed run's staging is gone


def test_without_lerobot_the_export_says_how_to_install(recorded, tmp_path):
    code = (
        "import sys; sys.modules['lerobot'] = None\n"
        "from teledemo.tools.cli import main\n"
        f"sys.exit(main(['export', 'lerobot', {str(recorded)!r}, '--out', {str(tmp_path / 'x')!r},"
        " '--repo-id', 'a/b']))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 1 and "pip install -e '.[lerobot]'" in out.stderr, out.stderr


def test_action_delta_task_tolerance_and_skip_flagged(recorded, tmp_path):
    """--action delta, --task and --tolerance change what is written as the rule says
    (checked against the brute-force expectation); --skip-flagged leaves out the episode
    whose camera was killed, which its sync report flagged."""
    source = recorded / "episode_000001.mcap"
    out = tmp_path / "delta"
    run = cli(
        "export",
        "lerobot",
        str(recorded),
        "--out",
        str(out),
        "--repo-id",
        "t/delta",
        "--episodes",
        "1",
        "--action",
        "delta",
        "--task",
        "put it in the bin",
        "--tolerance",
        "0.1",
        "--codec",
        "h264",
    )
    assert run.returncode == 0, run.stderr
    ds = load(out)
    assert ds.meta.features["action"]["names"] == [
        "dx",
        "dy",
        "dz",
        "droll",
        "dpitch",
        "dyaw",
        "gripper",
    ]
    assert set(ds.meta.tasks.index) == {"put it in the bin"}
    want = expected(source_streams(source), tolerance_s=0.1, action="delta")
    default = expected(source_streams(source))
    assert want["gaps"] < default["gaps"]  # a 0.1 s tolerance bridges part of the camera gap
    (record,) = [
        json.loads(x) for x in (out / "meta/teledemo_episodes.jsonl").read_text().splitlines()
    ]
    assert record["gap_ticks"] == want["gaps"] and record["frames"] == len(want["rows"])
    assert record["task"] == "put it in the bin" and record["action"] == "delta"
    assert len(ds.hf_dataset) == len(want["rows"])
    for k, row in enumerate(want["rows"]):
        item = ds.hf_dataset[k]
        assert np.allclose(item["action"], row["action"], atol=1e-6), k
        assert np.allclose(item["observation.state"], row["state"], atol=1e-5), k
    assert any(np.any(np.array(r["action"][:6]) != 0) for r in want["rows"])

    with open(source, "rb") as f:
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}["episode"]
    assert meta["flagged"] == "true"
    skip = cli(
        "export",
        "lerobot",
        str(recorded),
        "--out",
        str(tmp_path / "s"),
        "--repo-id",
        "t/s",
        "--episodes",
        "1",
        "--skip-flagged",
    )
    assert skip.returncode == 1 and "skipped episode_000001.mcap: flagged" in skip.stderr
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize(("kind", "per_frame"), [("ee-velocity", 1.0), ("delta", 1.0 / FPS)])
def test_velocity_commands_export_as_velocities_or_moves_per_frame(
    recorded, tmp_path, kind, per_frame
):
    """--action ee-velocity is the command in force at each tick; --action delta the move
    it makes over one dataset frame (velocity / fps), checked against the raw commands."""
    out = tmp_path / kind
    run = cli(
        "export",
        "lerobot",
        str(recorded),
        "--out",
        str(out),
        "--repo-id",
        "t/v",
        "--episodes",
        "2",
        "--action",
        kind,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    ds = load(out)
    src = source_streams(recorded / "episode_000002.mcap")
    rows = expected(src)["rows"]
    assert ds.meta.total_frames == len(rows)
    moving = 0
    for k, row in enumerate(rows):
        in_force = max((c for c in src["command"] if c[0] <= row["t"]), key=lambda c: c[0])[1]
        want = [*(np.array(in_force["ee_velocity"]) * per_frame), in_force["gripper"]]
        assert np.allclose(ds.hf_dataset[k]["action"], want, atol=1e-6), (kind, k)
        moving += any(in_force["ee_velocity"])
    assert moving > len(rows) / 2  # the scripted operator moves most of the time
