"""The logger under failure: SIGKILL mid-episode, a full disk, and the sync report."""

from __future__ import annotations

import hashlib
import json
import os
import random
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from teledemo.schemas import topics
from teledemo.schemas.codec import encode

from .test_logger import ask, frame, start_logger, state, stop_logger, wait_status

pytestmark = pytest.mark.slow  # every test here starts processes


def read(path: Path) -> tuple[dict, list]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        msgs = [(c.topic, m.publish_time) for _s, c, m in reader.iter_messages()]
    return meta, msgs


def record_episode(pm, sm, seconds: float, big: bytes = b"") -> tuple[int, list[int]]:
    """Start, send frames and states at 30 Hz, stop; returns (index, frame stamps)."""
    ask(pm, "start")
    _, rec = wait_status(sm, "recording")
    stamps = []
    for i in range(int(seconds * 30)):
        now = time.time_ns()
        pm.send(topics.ROBOT_STATE, state(now))
        f = frame(now, i)
        f.jpeg = big or f.jpeg
        pm.send(topics.camera_topic("front"), f)
        stamps.append(now)
        time.sleep(1 / 30)
    ask(pm, "stop")
    wait_status(sm, "saved", index=rec.episode_index)
    return rec.episode_index, stamps


def recover_cmd(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "teledemo.tools.cli", "recover", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )


def kill_time_rng() -> random.Random:
    """The random source of the kill moment, seeded and said, so a failure can be re-run
    with the same moment: TELEDEMO_CRASH_SEED=<seed> pytest ..."""
    seed = int(os.environ.get("TELEDEMO_CRASH_SEED") or random.SystemRandom().randrange(2**32))
    print(f"kill moment seed: TELEDEMO_CRASH_SEED={seed}")
    return random.Random(seed)


def test_sigkill_mid_episode_is_recovered(tmp_path, zenoh_loopback, prefix):
    rng = kill_time_rng()
    proc, bus, pm, sm = start_logger(tmp_path, zenoh_loopback, prefix)
    earlier = [record_episode(pm, sm, 1.0)[0] for _ in range(2)]
    digests = {
        i: hashlib.sha256((tmp_path / f"episode_{i:06d}.mcap").read_bytes()).digest()
        for i in earlier
    }
    ask(pm, "start")
    _, rec = wait_status(sm, "recording")
    kill_after = rng.uniform(2.0, 4.0)
    print(f"killing the logger {kill_after:.3f} s into the episode")
    sent: list[int] = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < kill_after:
        now = time.time_ns()
        pm.send(topics.ROBOT_STATE, state(now))
        pm.send(topics.camera_topic("front"), frame(now, len(sent)))
        sent.append(now)
        time.sleep(1 / 30)
    killed_ns = time.time_ns()
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    part = tmp_path / f"episode_{rec.episode_index:06d}.mcap.part"
    assert part.exists()

    out = recover_cmd(str(tmp_path))
    assert out.returncode == 0, out.stderr
    assert f"from {part.name}" in out.stdout and "recovered" in out.stdout
    recovered = tmp_path / f"episode_{rec.episode_index:06d}.mcap"
    meta, msgs = read(recovered)
    frames = {stamp for topic, stamp in msgs if topic == "/camera/front"}
    old_enough = [s for s in sent if s < killed_ns - 1_000_000_000]
    assert old_enough and set(old_enough) <= frames, (
        f"lost {len(set(old_enough) - frames)} frames sent more than 1 s before the kill"
    )
    assert f"recovered {len(msgs)} messages" in out.stdout
    episode = meta["episode"]
    assert episode["recovered"] == "true" and episode["ended_by"] == "crash"
    assert episode["task"] and episode["start_time_ns"]  # kept from the episode's start
    assert not part.exists()
    for i, digest in digests.items():  # earlier episodes untouched, byte for byte
        assert hashlib.sha256((tmp_path / f"episode_{i:06d}.mcap").read_bytes()).digest() == digest

    bus.close()
    proc, bus, pm, sm = start_logger(tmp_path, zenoh_loopback, prefix)
    ask(pm, "start")
    _, nxt = wait_status(sm, "recording")
    assert nxt.episode_index == rec.episode_index + 1
    stop_logger(proc, bus, tmp_path)


def test_logger_start_names_unfinished_episodes_and_recover_refuses_an_open_one(
    tmp_path, zenoh_loopback, prefix
):
    (tmp_path / "episode_000002.mcap.part").write_bytes(b"\x89MCAP0\r\n")  # a crashed run's
    proc, bus, pm, sm = start_logger(tmp_path, zenoh_loopback, prefix)
    ask(pm, "start")
    _, rec = wait_status(sm, "recording")
    assert rec.episode_index == 3
    out = recover_cmd(str(tmp_path / "episode_000003.mcap.part"))
    assert out.returncode == 1 and "a running logger is recording it" in out.stderr
    out = recover_cmd(str(tmp_path / "episode_000002.mcap.part"))
    assert out.returncode == 1 and "no complete chunk to recover" in out.stderr
    log = stop_logger(proc, bus, tmp_path)
    assert "episode_000002.mcap.part" in log and f"teledemo recover {tmp_path}" in log
    assert (tmp_path / "episode_000003.mcap").exists()  # the open one was finished at stop


def _limit_file_size(limit: int):
    return lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))


def test_full_disk_stops_the_episode_keeps_it_and_the_logger_stays_up(
    tmp_path, zenoh_loopback, prefix
):
    limit = 3 << 20  # RLIMIT_FSIZE: no file of the logger can grow past 3 MiB
    proc, bus, pm, sm = start_logger(
        tmp_path, zenoh_loopback, prefix, preexec_fn=_limit_file_size(limit)
    )
    first, _ = record_episode(pm, sm, 1.0)
    first_path = tmp_path / f"episode_{first:06d}.mcap"
    digest = hashlib.sha256(first_path.read_bytes()).digest()

    ask(pm, "start")
    _, rec = wait_status(sm, "recording")
    big = random.randbytes(100_000)  # 3 MB/s that LZ4 cannot shrink: the limit is hit in 1 s
    error = None
    deadline = time.monotonic() + 20
    while error is None and time.monotonic() < deadline:
        now = time.time_ns()
        f = frame(now, 0)
        f.jpeg = big
        pm.send(topics.camera_topic("front"), f)
        sm.update()
        for _t, _r, msg in sm.drain():
            if msg.state == "error":
                error = msg
        time.sleep(1 / 30)
    assert error is not None, "no error status on a full disk"
    assert "write error" in error.message and "disk-full" in error.message, error.message
    marked = tmp_path / f"episode_{rec.episode_index:06d}.mcap.disk-full.part"
    assert error.path == str(marked) and marked.exists()
    assert proc.poll() is None  # still up
    assert hashlib.sha256(first_path.read_bytes()).digest() == digest
    stop = ask(pm, "stop")  # the operator's stop learns why there is nothing to stop
    assert (stop.result, stop.reason, stop.path) == ("error", "disk_full", str(marked)), stop
    assert stop.episode_index == rec.episode_index and "disk-full" in stop.message

    ask(pm, "start")  # still answers
    _, again = wait_status(sm, "recording")
    ask(pm, "stop")
    wait_status(sm, "saved", index=again.episode_index)
    log = stop_logger(proc, bus, tmp_path)
    assert "File too large" in log

    out = recover_cmd(str(marked))
    assert out.returncode == 0, out.stderr
    meta, msgs = read(tmp_path / f"episode_{rec.episode_index:06d}.mcap")
    assert meta["episode"]["ended_by"] == "disk-full"
    assert len([1 for topic, _ in msgs if topic == "/camera/front"]) >= 10


def test_sync_report_shows_a_known_drop_pattern_and_delay(tmp_path, zenoh_loopback, prefix):
    proc, bus, pm, sm = start_logger(tmp_path, zenoh_loopback, prefix)
    camera = bus.session.declare_publisher(bus.key(topics.camera_topic("front")))
    time.sleep(0.3)
    ask(pm, "start")
    _, rec = wait_status(sm, "recording")
    delay_ns = 5_000_000
    sent_frames = 0
    # Capture stamps on an exact 30 Hz grid (never ahead of the clock), so the figures do
    # not depend on how this loop is scheduled.
    base = time.time_ns()
    for i in range(90):
        now = base + i * 1_000_000_000 // 30
        pm.send(topics.ROBOT_STATE, state(now))
        if i % 10 != 5:  # every tenth frame is lost: its seq number is never sent
            f = frame(now + delay_ns, i)
            f.seq, f.src = i + 1, "camera_front"
            camera.put(encode(f))
            sent_frames += 1
        time.sleep(1 / 30)
    ask(pm, "stop")
    _, saved = wait_status(sm, "saved", index=rec.episode_index)
    stop_logger(proc, bus, tmp_path)
    meta = read(Path(saved.path))[0]["episode"]
    report = json.loads(meta["sync"])["camera/front"]
    assert report["frames"] == sent_frames == 81
    assert report["dropped"] == 9
    assert report["skew_mean_ms"] == pytest.approx(5.0, abs=0.01)
    assert report["skew_max_ms"] == pytest.approx(5.0, abs=0.01)
    assert report["max_interval_s"] == pytest.approx(2 / 30, abs=1e-6)
    assert report["rate_hz"] == pytest.approx(80 / (89 / 30), rel=1e-3)
    assert json.loads(meta["sync"])["robot/state"]["dropped"] == 0
    assert meta["flagged"] == "true"
    assert "camera/front: 9 dropped of 81 received" in json.loads(meta["flag_reasons"])
