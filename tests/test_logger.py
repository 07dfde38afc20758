"""The logger process on a real bus: episode lifecycle, late frames, indices."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from teledemo.common.bus import Bus, PubMaster, SubMaster
from teledemo.common.episode_client import EpisodeClient, new_request_id
from teledemo.schemas import (
    CameraFrame,
    EpisodeControl,
    EpisodeReply,
    EpisodeStatus,
    RobotState,
    topics,
)
from teledemo.schemas.codec import decode, encode

from .conftest import process_cmd, zenoh_override

pytestmark = pytest.mark.slow  # every test here starts processes


def start_logger(data: Path, zenoh_section: dict, prefix: str, *sets: str, **popen):
    """A real logger process on the test's bus, up and answering; and a tester's bus.
    Its log goes to data/logger.log (a pipe nobody reads could fill and block it)."""
    log = open(data / "logger.log", "a")  # noqa: SIM115 (the child keeps it)
    proc = subprocess.Popen(
        process_cmd(
            "logger",
            "--set",
            f"rig.prefix={prefix}",
            "--set",
            f"data_dir={data}",
            "--set",
            zenoh_override(zenoh_section),
            *sets,
        ),
        stderr=log,
        **popen,
    )
    log.close()
    bus = Bus("tester", prefix, zenoh_section)
    sm = SubMaster(bus, [topics.EPISODE_STATUS], queued=[topics.EPISODE_STATUS])
    pm = PubMaster(bus)
    deadline = time.monotonic() + 30
    while sm[topics.EPISODE_STATUS] is None:
        assert time.monotonic() < deadline and proc.poll() is None, "logger did not come up"
        sm.update(timeout=0.1)
    sm.drain()
    return proc, bus, pm, sm


def ask(pm: PubMaster, action: str, **kw) -> EpisodeReply:
    """One episode request from the tester's bus, and the logger's reply."""
    return EpisodeClient(pm.bus).request(action, timeout_s=5.0, **kw)


def every_reply(bus: Bus, request: EpisodeControl, timeout: float = 3.0) -> list[EpisodeReply]:
    """Every reply to one query sent to all the queryables on episode/request, none held
    back or merged, collected until the query ends."""
    replies = bus.session.get(
        bus.key(topics.EPISODE_REQUEST),
        payload=encode(request),
        timeout=timeout,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
    )
    return [decode(r.ok.payload.to_bytes(), EpisodeReply) for r in replies if r.ok is not None]


def stop_logger(proc: subprocess.Popen, bus: Bus, data: Path) -> str:
    """Its log lines."""
    if proc.poll() is None:
        proc.terminate()
    proc.wait(timeout=20)
    bus.close()
    return (data / "logger.log").read_text()


@pytest.fixture
def logger(tmp_path, zenoh_loopback, prefix):
    (tmp_path / "episode_000004.mcap").write_bytes(b"")  # an earlier run's last episode
    proc, bus, pm, sm = start_logger(
        tmp_path, zenoh_loopback, prefix, "--set", "logger.max_episodes=3"
    )
    yield pm, sm, tmp_path
    stop_logger(proc, bus, tmp_path)


def wait_status(
    sm: SubMaster, state: str, index: int | None = None, timeout: float = 5.0
) -> tuple[float, EpisodeStatus]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sm.update(timeout=0.01)
        for _t, _r, msg in sm.drain():
            if isinstance(msg, EpisodeStatus) and msg.state == state:
                if index is None or msg.episode_index == index:
                    return time.monotonic(), msg
    raise AssertionError(f"no {state!r} status for episode {index}")


def frame(stamp_ns: int, index: int) -> CameraFrame:
    return CameraFrame(
        stamp_ns=stamp_ns,
        camera="front",
        width=2,
        height=2,
        jpeg=b"\xff\xd8fake",
        intrinsics=np.ones(4),
        frame_index=index,
    )


def state(stamp_ns: int) -> RobotState:
    return RobotState(
        stamp_ns=stamp_ns,
        robot_type="arm",
        joint_names=["a"],
        joint_pos=np.zeros(1),
        joint_vel=np.zeros(1),
        ee_pos=np.zeros(3),
        ee_quat=np.array([1.0, 0, 0, 0]),
        gripper=0.0,
    )


def frames_in(path: Path) -> list[int]:
    with open(path, "rb") as f:
        return [
            m.sequence for _s, c, m in make_reader(f).iter_messages() if c.topic == "/camera/front"
        ]


def test_lifecycle_late_frames_and_indices(logger):
    pm, sm, data = logger
    ask(pm, "start", task="t1")
    _, rec = wait_status(sm, "recording")
    assert rec.episode_index == 5  # continues after episode_000004 already in the folder
    now = time.time_ns()
    for i in range(5):
        pm.send(topics.camera_topic("front"), frame(now + i * 1000, i))
    before_stop_ns = time.time_ns()
    stop = ask(pm, "stop", success=False)
    t_stop = time.monotonic()
    assert stop.ok and stop.episode_index == 5 and stop.state == "idle"
    # Captured just before the stop, arriving just after it: still part of episode 5.
    pm.send(topics.camera_topic("front"), frame(before_stop_ns, 5))
    ask(pm, "start", task="t2")
    t_next, nxt = wait_status(sm, "recording", index=6)
    assert t_next - t_stop < 1.0  # the next episode did not wait for the first to finish
    pm.send(topics.camera_topic("front"), frame(time.time_ns(), 6))  # after the stop: not 5
    _, saved = wait_status(sm, "saved")
    assert saved.episode_index == 5
    assert frames_in(Path(saved.path)) == [1, 2, 3, 4, 5, 6]  # seq numbers of frames 0..5
    ask(pm, "discard")
    _, gone = wait_status(sm, "discarded")
    assert gone.episode_index == 6
    assert not (data / "episode_000006.mcap.part").exists()
    assert not (data / "episode_000006.mcap").exists()
    with open(saved.path, "rb") as f:
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}["episode"]
    assert meta["task"] == "t1" and meta["success"] == "false" and meta["index"] == "5"


def test_the_scene_seed_is_the_one_stamped_before_the_start_even_if_it_comes_after(logger):
    """A reset just before the start: its robot/status may reach the logger after the
    start's request. The episode's seed is the newest stamped before its start; a reset
    during the episode does not change it."""
    from teledemo.schemas import RobotStatus

    pm, sm, _data = logger
    before_start = time.time_ns()
    old = RobotStatus(robot_type="arm", scene_seed=3, stamp_ns=before_start - 2_000_000)
    pm.send(topics.ROBOT_STATUS, old)
    rec = ask(pm, "start")
    assert rec.result == "ok", rec
    late = RobotStatus(robot_type="arm", scene_seed=7, stamp_ns=before_start - 1_000_000)
    pm.send(topics.ROBOT_STATUS, late)  # the reset's status, stamped before the start
    older = RobotStatus(robot_type="arm", scene_seed=5, stamp_ns=before_start - 3_000_000)
    pm.send(topics.ROBOT_STATUS, older)  # late too, but not the newest before the start
    pm.send(topics.ROBOT_STATUS, RobotStatus(robot_type="arm", scene_seed=9))  # a reset after
    assert ask(pm, "stop", success=True).result == "ok"
    _, saved = wait_status(sm, "saved", index=rec.episode_index)
    with open(saved.path, "rb") as f:
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}["episode"]
    assert meta["scene_seed"] == "7"


def test_the_scene_pre_labels_what_the_operator_did_not(logger):
    """The driver's robot/status says whether the task succeeded: an episode stopped
    without a label takes it (success_source: scene); the operator's own label wins."""
    from teledemo.schemas import RobotStatus

    pm, sm, _data = logger

    def episode(task_success: bool | None, **stop) -> dict[str, str]:
        # Published as a driver does, again and again: a request (a query) may overtake
        # a put, so the status is on the logger's side before the start and the stop.
        def scene() -> None:
            for _ in range(5):
                pm.send(
                    topics.ROBOT_STATUS,
                    RobotStatus(robot_type="arm", scene_seed=7, task_success=task_success),
                )
                sm.update(timeout=0.05)

        scene()
        rec = ask(pm, "start")
        assert rec.result == "ok", rec
        scene()
        assert ask(pm, "stop", **stop).result == "ok"
        _, saved = wait_status(sm, "saved", index=rec.episode_index)
        with open(saved.path, "rb") as f:
            return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}["episode"]

    meta = episode(True)
    assert (meta["success"], meta["success_source"], meta["scene_seed"]) == ("true", "scene", "7")
    meta = episode(True, success=False)
    assert (meta["success"], meta["success_source"]) == ("false", "operator")
    meta = episode(None)
    assert meta["success_source"] == "none" and meta["success"] not in ("true", "false")


def test_errors_are_answered(logger):
    pm, sm, _data = logger
    err = ask(pm, "stop")
    assert (err.result, err.reason) == ("refused", "not_recording")
    assert "no episode is recording" in err.message
    for _ in range(3):
        ask(pm, "start")
        wait_status(sm, "recording")
        ask(pm, "stop")
        wait_status(sm, "saved")
    err = ask(pm, "start")
    assert (err.result, err.reason) == ("refused", "episode_limit")
    assert "episode limit reached (3)" in err.message


def test_episode_command_controls_the_logger_and_relabels(logger, zenoh_loopback, prefix):
    import json
    import sys

    from .conftest import LAUNCH

    _pm, _sm, data = logger

    def episode(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [
                sys.executable,
                "-m",
                "teledemo.tools.cli",
                "episode",
                *args,
                "--config",
                str(LAUNCH),
                "--set",
                f"rig.prefix={prefix}",
                "--set",
                zenoh_override(zenoh_loopback),
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )

    out = episode("start", "--task", "stack the blocks")
    assert out.returncode == 0 and "recording: episode 5" in out.stdout, out.stderr
    out = episode("label", "--failure")
    assert out.returncode == 0 and "labelled success=False" in out.stdout, out.stderr
    out = episode("stop")
    assert out.returncode == 0, out.stderr
    path = data / "episode_000005.mcap"
    deadline = time.monotonic() + 10
    while not path.exists():
        assert time.monotonic() < deadline
        time.sleep(0.1)

    def meta_and_count(p):
        with open(p, "rb") as f:
            reader = make_reader(f)
            meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}["episode"]
            msgs = [
                (c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                for _s, c, m in reader.iter_messages()
            ]
        return meta, msgs

    meta, before = meta_and_count(path)
    assert meta["success"] == "false" and meta["task"] == "stack the blocks"
    out = subprocess.run(
        [sys.executable, "-m", "teledemo.tools.cli", "episode", "label", str(path), "--success"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    meta, after = meta_and_count(path)
    assert meta["success"] == "true" and meta["success_source"] == "relabel"
    assert after == before  # every message kept as it was
    assert json.loads(meta["message_counts"])
    out = episode("stop")
    assert out.returncode == 1 and "no episode is recording" in out.stderr
    assert "refused (not_recording)" in out.stderr


def test_two_loggers_on_one_folder_never_share_an_index(tmp_path, zenoh_loopback, prefix):
    first = start_logger(tmp_path, zenoh_loopback, prefix)
    second = start_logger(tmp_path, zenoh_loopback, prefix, "--name", "logger2")
    _proc, bus, _pm, _sm = first

    def both(action: str) -> list[EpisodeReply]:
        request = EpisodeControl(action=action, request_id=new_request_id())
        deadline = time.monotonic() + 10
        while len(replies := every_reply(bus, request)) < 2:  # until both are known
            assert time.monotonic() < deadline, replies
        return replies

    try:
        for _ in range(3):  # both loggers take every start: each must take its own index
            started = both("start")
            assert [r.result for r in started] == ["ok", "ok"], started
            assert len({r.episode_index for r in started}) == 2, started
            both("stop")
    finally:
        stop_logger(*second[:2], tmp_path)
        stop_logger(*first[:2], tmp_path)
    saved = sorted(p.name for p in tmp_path.glob("episode_*.mcap"))
    assert saved == [f"episode_{i:06d}.mcap" for i in range(6)]
    for p in tmp_path.glob("episode_*.mcap"):
        with open(p, "rb") as f:
            assert make_reader(f).get_summary() is not None
