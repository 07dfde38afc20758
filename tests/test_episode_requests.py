"""Episode control as request and reply, on a real logger process over a real bus: one
reply per request with its id, reason codes, idempotent ids, and a clear "nobody
answered"."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from teledemo.common.episode_client import EpisodeClient, NoAnswer, new_request_id
from teledemo.schemas import EpisodeControl, topics

from .conftest import LAUNCH, zenoh_override
from .test_logger import every_reply, start_logger, stop_logger, wait_status


def recorded(path: Path, topic: str) -> list[dict]:
    with open(path, "rb") as f:
        return [
            json.loads(m.data)
            for _s, c, m in make_reader(f).iter_messages(log_time_order=False)
            if c.topic == topic
        ]


@pytest.mark.slow
def test_every_request_gets_one_reply_with_its_id_and_refusals_their_reason(
    tmp_path, zenoh_loopback, prefix
):
    proc, bus, _pm, sm = start_logger(
        tmp_path, zenoh_loopback, prefix, "--set", "logger.max_episodes=1"
    )
    try:
        steps = [  # (action, extra fields, result, reason, state after)
            ("stop", {}, "refused", "not_recording", "idle"),
            ("start", {"task": "pick"}, "ok", "", "recording"),
            ("start", {}, "refused", "already_recording", "recording"),
            ("label", {"success": True}, "ok", "", "recording"),
            ("jump", {}, "refused", "bad_request", "recording"),
            ("toggle", {}, "ok", "", "idle"),
            ("stop_if_recording", {}, "ok", "", "idle"),
            ("toggle", {}, "refused", "episode_limit", "idle"),
        ]
        ids = []
        for action, extra, result, reason, state in steps:
            request = EpisodeControl(action=action, request_id=new_request_id(), **extra)
            request.stamp_ns = time.time_ns()
            replies = every_reply(bus, request)
            assert len(replies) == 1, (action, replies)
            reply = replies[0]
            assert reply.request_id == request.request_id and reply.action == action
            assert (reply.result, reply.reason, reply.state) == (result, reason, state), reply
            assert reply.message  # says it for people too
            ids.append(request.request_id)
        _, saved = wait_status(sm, "saved")
    finally:
        stop_logger(proc, bus, tmp_path)
    # The requests from the start to the stop and their replies are in the episode.
    in_episode = ids[1:6]
    assert [r["request_id"] for r in recorded(Path(saved.path), "/episode/request")] == in_episode
    replies = recorded(Path(saved.path), "/episode/reply")
    assert [(r["request_id"], r["result"]) for r in replies] == [
        (ids[1], "ok"),
        (ids[2], "refused"),
        (ids[3], "ok"),
        (ids[4], "refused"),
        (ids[5], "ok"),
    ]
    assert all(r["episode_index"] == saved.episode_index for r in replies)


@pytest.mark.slow
def test_a_repeated_request_id_is_acted_on_once(tmp_path, zenoh_loopback, prefix):
    proc, bus, _pm, sm = start_logger(tmp_path, zenoh_loopback, prefix)
    client = EpisodeClient(bus)
    try:
        first = client.request("toggle", request_id="press-1")
        again = client.request("toggle", request_id="press-1")  # the same press, sent twice
        assert first.ok and first.state == "recording"
        assert again == first  # the same reply, envelope included: not acted on again
        # Non-blocking, as the mapper sends: two presses, each sent twice, in order.
        for press in ("press-2", "press-2", "press-3", "press-3"):
            client.send("toggle", request_id=press)
        answered = []
        deadline = time.monotonic() + 5
        while client.waiting:
            assert time.monotonic() < deadline, "no replies to the sent presses"
            answered += client.replies()
            time.sleep(0.01)
        got = [(req.request_id, reply.state, reply.episode_index) for req, reply in answered]
        index = first.episode_index
        assert got == [
            ("press-2", "idle", index),
            ("press-2", "idle", index),
            ("press-3", "recording", index + 1),
            ("press-3", "recording", index + 1),
        ]
        stop = client.request("stop")
        assert stop.ok and stop.episode_index == index + 1
        wait_status(sm, "saved", index=index + 1)
    finally:
        stop_logger(proc, bus, tmp_path)
    assert sorted(p.name for p in tmp_path.glob("episode_*")) == [
        f"episode_{index:06d}.mcap",
        f"episode_{index + 1:06d}.mcap",
    ]


@pytest.mark.slow
def test_episode_start_with_no_logger_says_what_it_waited_for(zenoh_loopback, prefix):
    t0 = time.monotonic()
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "teledemo.tools.cli",
            "episode",
            "start",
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
    elapsed = time.monotonic() - t0
    assert out.returncode == 1, out
    assert f"no logger answered on {prefix}/episode/request within 2 s" in out.stderr
    assert elapsed < 2.0 + 8.0  # its 2 s, plus starting Python and opening a session


def test_the_client_raises_no_answer_naming_the_key_and_the_wait(zenoh_loopback, prefix):
    from teledemo.common.bus import Bus

    bus = Bus("tester", prefix, zenoh_loopback)
    try:
        t0 = time.monotonic()
        try:
            EpisodeClient(bus).reset(timeout_s=0.5)
        except NoAnswer as exc:
            message = str(exc)
        else:
            raise AssertionError("a reset with no driver was answered")
        waited = time.monotonic() - t0
        assert message == f"no robot driver answered on {bus.key(topics.ROBOT_RESET)} within 0.5 s"
        assert 0.5 <= waited < 1.5  # it waited its timeout, and not much more
    finally:
        bus.close()
