from __future__ import annotations

import dataclasses
import os
import time

import msgpack
import numpy as np
import pytest

from teledemo.common.bus import Bus, PubMaster, SubMaster
from teledemo.schemas import (
    AgentReply,
    CameraFrame,
    CameraHealth,
    ClockOffset,
    ClockReply,
    ClockRequest,
    ControlRequest,
    ControlSource,
    EpisodeControl,
    EpisodeReply,
    EpisodeStatus,
    EStop,
    Heartbeat,
    InputState,
    LogEntry,
    MapperParams,
    PhoneSample,
    PolicyStep,
    ProcessLaunch,
    ProcessOutput,
    ProcessStatus,
    ProcessStop,
    RobotCommand,
    RobotState,
    RobotStatus,
    SceneFrames,
    SimState,
    WebStatus,
)
from teledemo.schemas.codec import CodecError, decode, encode, registered_schemas

SAMPLES = [
    InputState(device="keyboard", axes={"x": 1.0, "y": -0.5}, buttons={"enable": True}),
    RobotCommand(
        mode="ee_velocity",
        ee_velocity=np.arange(6, dtype=np.float64) / 7,
        gripper=0.5,
        valid_for_s=0.1,
    ),
    RobotCommand(mode="joint_target", joint_target=np.array([0.1, -0.2], dtype=np.float32)),
    RobotState(
        robot_type="arm",
        joint_names=["a", "b"],
        joint_units=["deg", "0..100"],
        joint_pos=np.array([0.5, -1.25]),
        joint_vel=np.zeros(2),
        ee_pos=np.array([0.3, 0.0, 0.2]),
        ee_quat=np.array([1.0, 0, 0, 0]),
        gripper=0.25,
        base_pose=np.array([1.0, 2.0, 0.5]),
    ),
    SimState(model="arm_table", sim_time=1.5, qpos=np.linspace(0, 1, 15)),
    CameraFrame(
        camera="front",
        width=4,
        height=2,
        jpeg=os.urandom(100),
        intrinsics=np.array([500.0, 500.0, 2.0, 1.0]),
    ),
    EpisodeControl(action="stop", request_id="r1", success=True),
    EpisodeControl(action="start", request_id="r2", task="pick", success=None),
    EpisodeReply(
        request_id="r2",
        action="start",
        result="refused",
        reason="already_recording",
        state="recording",
        episode_index=3,
    ),
    EpisodeStatus(state="saved", episode_index=3, path="/x.mcap", finalize_ms=2.5),
    Heartbeat(
        process="p",
        pid=1,
        loop_hz=30.0,
        missed_deadlines=0,
        jitter_ms=0.1,
        cpu_percent=1.0,
        rss_bytes=9,
    ),
    MapperParams(pos_scale=0.1, rot_scale=None),
    RobotStatus(
        robot_type="arm",
        limit_hits={"workspace": 2},
        scene_seed=7,
        task_success=None,
        objects={"cube": [0.4, 0.0, 0.02]},
    ),
    EStop(engaged=True, reason="test"),
    SceneFrames(names=["base", "cube"], poses=np.arange(14, dtype=np.float64).reshape(2, 7)),
    LogEntry(level=30, name="sim_robot", message="no command: holding", file="x.py", line=3),
    CameraHealth(
        camera="front", source="sim", state="streaming", rate_hz=30.0, frames=9, dropped=0
    ),
    ProcessLaunch(process="camera_front", module="cameras", config_yaml="rig: {}", launcher="x"),
    ProcessLaunch(process="tool", command=["python3", "-c", "print(1)"], restart="never"),
    ProcessStop(process="camera_front", timeout_s=5.0),
    AgentReply(ok=False, message="not in the allow-list"),
    ProcessStatus(machine="b", process="camera_front", state="restarting", returncode=-9),
    ProcessStatus(machine="b", process="camera_front", state="running", pid=7),
    ProcessOutput(machine="b", process="camera_front", lines=["INFO one", "INFO two"]),
    RobotCommand(
        mode="joint_velocity",
        joint_velocity=np.array([5.0, -2.5]),
        joint_names=["shoulder_pan.pos", "gripper.pos"],
    ),
    InputState(device="leader", joints={"shoulder_pan.pos": 12.5, "gripper.pos": 40.0}),
    ClockRequest(machine="b", sent_ns=1_700_000_000_000_000_000),
    ClockReply(machine="a", request_sent_ns=1, received_ns=2, replied_ns=3),
    ClockOffset(
        machine="b",
        reference="a",
        offset_ns=40_000_000,
        uncertainty_ns=150_000,
        rtt_ns=300_000,
        sample_time_ns=1_700_000_000_000_000_000,
        samples=8,
    ),
    PhoneSample(
        client="3d37daa7",
        page_seq=12,
        page_stamp_ns=1_700_000_000_000_000_000,
        clock_offset_ns=-1_281_188,
        clock_rtt_ns=900_000,
        held=True,
        stick=[0.0, 0.5],
        lift=-0.25,
        orientation=[10.0, 20.0, -5.0],
        gripper=0.75,
    ),
    ControlSource(source="human", device="keyboard", reason="keyboard moved", interventions=2),
    ControlRequest(action="takeover", device="web page 3d37daa7"),
    PolicyStep(
        step=7,
        inference_ms=4.5,
        observation_age_ms={"robot/state": 3.2, "camera/front": 41.0},
        action=np.array([0.1, -0.2, 0.3, 0.0, 0.0, 0.0, 1.0]),
        checkpoint="/runs/act/checkpoints/last/pretrained_model",
        weights_sha256="ab" * 32,
    ),
    WebStatus(
        url="https://127.0.0.1:8443/",
        phone_url="https://127.0.0.1:8443/phone",
        token_file="/rig/web-tls/token",
        listening="127.0.0.1:8443",
        cert_file="/rig/web-tls/cert.pem",
        cert_expires_ns=1_800_000_000_000_000_000,
        clients=2,
        refused=3,
        rate_limited=1,
        invalid=4,
        phone_lost=5,
    ),
]


def _equal(a, b) -> bool:
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            if not (isinstance(y, np.ndarray) and x.dtype == y.dtype and x.shape == y.shape):
                return False
            if not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True


def test_every_schema_has_a_sample():
    assert {type(s) for s in SAMPLES} == set(registered_schemas().values())


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: m.SCHEMA)
def test_round_trip(msg):
    msg.seq, msg.stamp_ns, msg.src = 42, 1_700_000_000_123_456_789, "tester"
    out = decode(encode(msg))
    assert type(out) is type(msg)
    assert _equal(out, msg)
    assert (out.seq, out.stamp_ns, out.src) == (42, 1_700_000_000_123_456_789, "tester")


def test_numpy_dtype_and_shape_survive():
    arr = np.arange(24, dtype=np.int16)
    out = decode(encode(SimState(model="m", sim_time=0.0, qpos=arr)))
    assert out.qpos.dtype == np.int16 and out.qpos.shape == (24,)
    assert np.array_equal(out.qpos, arr)
    with pytest.raises(CodecError, match="qpos must be a 1-D array of numbers"):
        decode(encode(SimState(model="m", sim_time=0.0, qpos=arr.reshape(2, 3, 4))))
    with pytest.raises(CodecError, match="ee_velocity must be a 1-D array of numbers"):
        decode(encode(RobotCommand(mode="ee_velocity", ee_velocity=np.array(list("abcdef")))))
    with pytest.raises(CodecError, match="valid_for_s must not be negative"):
        decode(encode(RobotCommand(mode="ee_velocity", valid_for_s=-1.0)))


def test_truncated_payloads_raise_codec_error():
    payload = encode(SAMPLES[3])
    for cut in (1, 10, len(payload) // 2, len(payload) - 1):
        with pytest.raises(CodecError):
            decode(payload[:cut])


def test_random_bytes_raise_codec_error():
    rng = np.random.default_rng(0)
    for _ in range(200):
        with pytest.raises(CodecError):
            decode(rng.bytes(int(rng.integers(0, 300))))


def test_wrong_schema_and_version():
    payload = encode(SAMPLES[0])
    with pytest.raises(CodecError, match="expected schema 'robot_state'"):
        decode(payload, expect=RobotState)
    env = msgpack.unpackb(payload)
    env["version"] = 99
    with pytest.raises(CodecError, match="version 99"):
        decode(msgpack.packb(env))
    env["version"] = 1
    env["schema"] = "no_such_schema"
    with pytest.raises(CodecError, match="unknown schema"):
        decode(msgpack.packb(env))


def test_values_that_would_crash_a_consumer_are_refused():
    def bad(msg, key, value, where="body"):
        env = msgpack.unpackb(encode(msg))
        (env[where] if where == "body" else env)[key] = value
        return msgpack.packb(env, default=lambda a: a)

    with pytest.raises(CodecError, match="stamp_ns=-1 is out of range"):
        decode(bad(SAMPLES[0], "stamp_ns", -1, where="env"))
    with pytest.raises(CodecError, match="axes must be numbers"):
        decode(bad(SAMPLES[0], "axes", {"x": "a"}))
    with pytest.raises(CodecError, match="joints must be numbers"):
        decode(bad(SAMPLES[0], "joints", {"shoulder_pan.pos": "a"}))
    with pytest.raises(CodecError, match="one unit per joint name"):
        decode(bad(SAMPLES[3], "joint_units", ["deg"]))
    with pytest.raises(CodecError, match="joint_names must be strings"):
        decode(bad(SAMPLES[1], "joint_names", [1, 2]))
    frame = encode(SAMPLES[5])
    env = msgpack.unpackb(frame, ext_hook=lambda c, d: msgpack.ExtType(c, d))
    env["body"]["intrinsics"] = msgpack.unpackb(
        encode(SimState(model="m", sim_time=0.0, qpos=np.zeros(3))),
        ext_hook=lambda c, d: msgpack.ExtType(c, d),
    )["body"]["qpos"]
    with pytest.raises(CodecError, match="intrinsics must be"):
        decode(msgpack.packb(env))
    with pytest.raises(CodecError, match="mode 'fly'"):
        decode(encode(RobotCommand(mode="fly")))


def test_missing_extra_and_mistyped_fields():
    env = msgpack.unpackb(encode(SAMPLES[0]))
    del env["body"]["axes"]
    with pytest.raises(CodecError, match="missing fields"):
        decode(msgpack.packb(env))
    env = msgpack.unpackb(encode(SAMPLES[0]))
    env["body"]["device"] = 5
    with pytest.raises(CodecError, match="device"):
        decode(msgpack.packb(env))


def test_subscriber_survives_garbage_burst(zenoh_loopback, prefix):
    pub_bus = Bus("garbage", prefix, zenoh_loopback)
    sub_bus = Bus("listener", prefix, zenoh_loopback)
    sm = SubMaster(sub_bus, ["robot/state"])
    pm = PubMaster(pub_bus)
    raw = pub_bus.session.declare_publisher(pub_bus.key("robot/state"))
    time.sleep(0.5)  # let the subscription reach the publisher
    rng = np.random.default_rng(1)
    for i in range(100):
        raw.put(rng.bytes(64) if i % 2 else b"")
        time.sleep(0.001)
    pm.send("robot/state", SAMPLES[3])
    deadline = time.monotonic() + 5
    while sm["robot/state"] is None and time.monotonic() < deadline:
        sm.update(timeout=0.1)
    assert isinstance(sm["robot/state"], RobotState)
    assert sm.stats["robot/state"].invalid == 100
    assert sm.stats["robot/state"].received == 1
    assert sm.fresh("robot/state", 2.0)
    sm.close()
    pub_bus.close()
    sub_bus.close()


def test_seq_gaps_are_counted_as_drops(zenoh_loopback, prefix):
    bus = Bus("p", prefix, zenoh_loopback)
    sm = SubMaster(bus, ["t"], queued=["t"])
    pm = PubMaster(bus)
    time.sleep(0.3)
    msg = EpisodeControl(action="reset", request_id="r")
    for i in range(10):
        pm._seq["t"] = pm._seq.get("t", 0) + (2 if i == 5 else 0)  # skip one seq number
        pm.send("t", msg)
        time.sleep(0.005)
    deadline = time.monotonic() + 5
    got = []
    while len(got) < 10 and time.monotonic() < deadline:
        sm.update(timeout=0.1)
        got += sm.drain()
    assert len(got) == 10
    assert sm.stats["t"].dropped == 2
    sm.close()
    bus.close()


def test_drain_keeps_arrival_order_across_topics(zenoh_loopback, prefix):
    # Subscribed in the opposite order to the sends: a per-subscription order would fail.
    bus = Bus("p", prefix, zenoh_loopback)
    sm = SubMaster(bus, [], queued=["b", "a"])
    pm = PubMaster(bus, ["a", "b"])
    time.sleep(0.3)
    for i in range(6):
        pm.send("a" if i % 2 == 0 else "b", EpisodeControl(action="reset", request_id="r"))
        time.sleep(0.01)
    time.sleep(0.3)
    sm.update()
    assert [topic for topic, _recv, _msg in sm.drain()] == ["a", "b"] * 3
    sm.close()
    bus.close()


@pytest.mark.slow
def test_publisher_does_not_block_on_a_hung_subscriber(zenoh_loopback, prefix):
    """A SIGSTOPped subscriber must not stall a real-time publisher (DROP, not BLOCK)."""
    import signal
    import subprocess

    from .conftest import process_cmd, zenoh_override

    sub = subprocess.Popen(
        process_cmd(
            "monitor", "--set", f"rig.prefix={prefix}", "--set", zenoh_override(zenoh_loopback)
        ),
        stdout=subprocess.DEVNULL,
    )
    bus = Bus("camera", prefix, zenoh_loopback)
    pm = PubMaster(bus)
    big = CameraFrame(
        camera="front", width=640, height=480, jpeg=os.urandom(900_000), intrinsics=np.ones(4)
    )
    try:
        # A put with no matching subscriber has nothing to block on: first see the monitor
        # subscribed to what we send (Zenoh's own matching status for this publisher).
        pub = pm.declare("camera/front")
        deadline = time.monotonic() + 30
        while not pub.matching_status.matching:
            assert time.monotonic() < deadline and sub.poll() is None, (
                "the monitor never subscribed"
            )
            time.sleep(0.05)
        sub.send_signal(signal.SIGSTOP)
        t0 = time.monotonic()
        worst = 0.0
        for _ in range(300):  # 270 MB at a peer that reads nothing
            t = time.monotonic()
            pm.send("camera/front", big)
            worst = max(worst, time.monotonic() - t)
        total = time.monotonic() - t0
    finally:
        sub.send_signal(signal.SIGCONT)
        sub.terminate()
        sub.wait(timeout=20)
        bus.close()
    assert worst < 1.0, f"a put blocked for {worst:.2f} s"
    assert total < 10.0
