"""The scripted operator's start-up wait, against a real input process over Zenoh: a test
publisher stands in for the robot, the logger and a camera whose frames come late."""

from __future__ import annotations

import re
import subprocess
import time

import pytest
import zenoh

from teledemo.common.bus import Bus, PubMaster
from teledemo.common.episode_client import Answerer
from teledemo.schemas import EpisodeControl, EpisodeReply, EpisodeStatus, topics

from .conftest import process_cmd, zenoh_override
from .test_logger import frame, state

pytestmark = pytest.mark.slow  # every test here starts processes


def first_reset_after(camera_lag_s: float, tmp_path, zenoh_section, prefix) -> tuple[float, str]:
    """Seconds from the input's start to its first request (the reset), and its log."""
    log = tmp_path / "input.log"
    common = ["--set", f"rig.prefix={prefix}", "--set", zenoh_override(zenoh_section)]
    bus = Bus("test", prefix, zenoh_section)
    pm = PubMaster(bus)
    resets: list[EpisodeControl] = []

    def driver(req: EpisodeControl, _recv_ns: int) -> EpisodeReply:  # stands in for one
        resets.append(req)
        return EpisodeReply(request_id=req.request_id, action=req.action, result="ok")

    reset_requests = Answerer(bus, topics.ROBOT_RESET, driver)
    with log.open("w") as out:
        proc = subprocess.Popen(
            process_cmd(
                "input",
                *common,
                "--set",
                "input.device=scripted",
                "--set",
                "input.scripted.wait_for=[robot/state,episode/status,camera/front]",
                "--set",
                "input.scripted.catch_up_timeout_s=5",
                "--set",
                "input.scripted.wait_timeout_s=30",
            ),
            stderr=out,
        )
    started = time.monotonic()
    try:
        tick = 0
        while time.monotonic() - started < 25:
            now = time.time_ns()
            pm.send(topics.ROBOT_STATE, state(now))
            pm.send(topics.camera_topic("front"), frame(now - int(camera_lag_s * 1e9), tick + 1))
            if tick % 30 == 0:
                pm.send(topics.EPISODE_STATUS, EpisodeStatus(state="idle"))
            tick += 1
            time.sleep(1 / 30)
            reset_requests.answer()
            if resets:
                return time.monotonic() - started, log.read_text()
        pytest.fail("no reset request in 25 s:\n" + log.read_text())
    finally:
        proc.terminate()
        proc.wait(timeout=20)
        bus.close()


def test_a_camera_in_step_starts_at_once(tmp_path, zenoh_loopback, prefix):
    seconds, log = first_reset_after(0.0, tmp_path, zenoh_loopback, prefix)
    assert seconds < 5, log  # counted from Popen: start-up and discovery included
    assert "behind" not in log


def test_a_camera_that_never_catches_up_starts_after_the_catch_up_time_with_a_warning(
    tmp_path, zenoh_loopback, prefix
):
    """A machine that renders slower than the cameras' rate still records, flagged."""
    seconds, log = first_reset_after(0.5, tmp_path, zenoh_loopback, prefix)
    assert seconds >= 5, log
    behind = re.search(r"starting with camera/front (\d+) ms behind", log)
    assert behind and 450 <= int(behind[1]) <= 650, log


def test_a_stopped_operator_does_not_wait_out_a_request_nobody_answers(
    tmp_path, zenoh_loopback, prefix
):
    """SIGTERM while the operator's reset waits for a reply (a driver that takes the query
    and never answers, as a hung one would): the input process exits at once, not after
    request_timeout_s (10 s)."""
    common = ["--set", f"rig.prefix={prefix}", "--set", zenoh_override(zenoh_loopback)]
    bus = Bus("test", prefix, zenoh_loopback)
    pm = PubMaster(bus)
    hung = bus.session.declare_queryable(
        bus.key(topics.ROBOT_RESET), zenoh.handlers.FifoChannel(64)
    )
    held = []  # kept unanswered: the query stays open until the asker's own timeout
    log = tmp_path / "input.log"
    with log.open("w") as out:
        proc = subprocess.Popen(
            process_cmd(
                "input",
                *common,
                "--set",
                "input.device=scripted",
                "--set",
                "input.scripted.wait_for=[robot/state,episode/status]",
            ),
            stderr=out,
        )
    try:
        deadline = time.monotonic() + 25
        tick = 0
        while not held:
            assert time.monotonic() < deadline, "no reset request:\n" + log.read_text()
            pm.send(topics.ROBOT_STATE, state(time.time_ns()))
            if tick % 30 == 0:
                pm.send(topics.EPISODE_STATUS, EpisodeStatus(state="idle"))
            tick += 1
            time.sleep(1 / 30)
            while (query := hung.try_recv()) is not None:
                held.append(query)
        terminated = time.monotonic()
        proc.terminate()
        proc.wait(timeout=20)
        took = time.monotonic() - terminated
        assert took < 3.0, f"{took:.1f} s to stop:\n" + log.read_text()
        assert "gave up waiting for a robot driver" in log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
        hung.undeclare()
        bus.close()
