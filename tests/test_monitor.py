"""The monitor and the Foxglove bridge on a real bus: rates, drops from seq gaps,
recording state, processes that stall, die, come back or are stopped."""

from __future__ import annotations

import re
import subprocess
import time

import numpy as np
import pytest

from teledemo.common.bus import Bus, PubMaster
from teledemo.common.rate import Ratekeeper
from teledemo.schemas import EpisodeStatus, RobotState, topics

from .conftest import LAUNCH, process_cmd, zenoh_override

pytestmark = pytest.mark.slow  # every test here starts processes


def test_monitor_shows_rates_drops_and_recording(zenoh_loopback, prefix):
    proc = subprocess.Popen(
        process_cmd(
            "monitor",
            "--set",
            f"rig.prefix={prefix}",
            "--set",
            "monitor.log_interval_s=1.0",
            "--set",
            zenoh_override(zenoh_loopback),
        ),
        stdout=subprocess.PIPE,
        text=True,
    )
    bus = Bus("robot", prefix, zenoh_loopback)
    pm = PubMaster(bus)
    state = RobotState(
        robot_type="arm",
        joint_names=["j"],
        joint_pos=np.zeros(1),
        joint_vel=np.zeros(1),
        ee_pos=np.zeros(3),
        ee_quat=np.array([1.0, 0, 0, 0]),
        gripper=0.0,
    )
    try:
        time.sleep(1.0)
        rk = Ratekeeper(30)
        for i in range(120):
            if i == 60:
                pm._seq[topics.ROBOT_STATE] += 3  # three messages lost on the way
            pm.send(topics.ROBOT_STATE, state)
            if i % 30 == 0:
                pm.send(topics.EPISODE_STATUS, EpisodeStatus(state="recording", episode_index=7))
            rk.keep_time()
        time.sleep(1.5)
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
        bus.close()
    rows = re.findall(r"^robot/state\s+([\d.]+)\s+(\d+)\s+(\d+)", out, re.MULTILINE)
    assert rows, out
    rates = [float(r[0]) for r in rows]
    assert any(22 <= r <= 38 for r in rates), (rates, out)
    assert 3 <= int(rows[-1][1]) <= 6, out  # dropped: the seq gap (and any real loss)
    assert "RECORDING episode 7" in out


def _proto_class(schema_name: str, schema_b64: str):
    """A protobuf message class from a Foxglove advertise entry's FileDescriptorSet."""
    import base64

    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64)).file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def test_foxglove_live_server_bridges_cameras_and_joint_states(zenoh_loopback, prefix):
    import json
    import struct

    from websockets.sync.client import connect

    from teledemo.schemas import CameraFrame

    from .conftest import free_port

    port = free_port()
    proc = subprocess.Popen(
        process_cmd(
            "bridge",
            "--set",
            f"rig.prefix={prefix}",
            "--set",
            f"bridge.port={port}",
            "--set",
            zenoh_override(zenoh_loopback),
        ),
        stdout=subprocess.DEVNULL,
    )
    bus = Bus("robot", prefix, zenoh_loopback)
    pm = PubMaster(bus)
    state = RobotState(
        robot_type="arm",
        joint_names=["shoulder", "elbow"],
        joint_pos=np.array([0.25, -0.5]),
        joint_vel=np.zeros(2),
        ee_pos=np.zeros(3),
        ee_quat=np.array([1.0, 0, 0, 0]),
        gripper=0.0,
    )
    ok, jpeg = __import__("cv2").imencode(".jpg", np.full((48, 64, 3), 200, np.uint8))
    frame = CameraFrame(
        camera="front",
        width=64,
        height=48,
        jpeg=jpeg.tobytes(),
        intrinsics=np.array([50.0, 50.0, 32.0, 24.0]),
    )
    got: dict[str, object] = {}
    try:
        deadline = time.monotonic() + 30
        ws = None
        while ws is None:
            try:
                ws = connect(
                    f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=2
                )
            except OSError:
                assert time.monotonic() < deadline and proc.poll() is None, "no Foxglove server"
                time.sleep(0.2)
        with ws:
            channels: dict[int, dict] = {}
            subscribed: dict[int, dict] = {}
            ops: list[str] = []
            next_sub = 0
            while len(got) < 2:
                assert time.monotonic() < deadline, f"got only {sorted(got)}; ops {ops}"
                pm.send(topics.ROBOT_STATE, state)
                pm.send(topics.camera_topic("front"), frame)
                try:
                    raw = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                if isinstance(raw, str):
                    msg = json.loads(raw)
                    ops.append(msg.get("op", "?"))
                    if msg.get("op") == "unadvertise":  # then advertised again, new id
                        gone = set(msg["channelIds"])
                        subscribed = {k: v for k, v in subscribed.items() if v["id"] not in gone}
                    if msg.get("op") == "advertise":
                        for ch in msg["channels"]:
                            channels[ch["id"]] = ch
                            if ch["topic"] in ("/camera/front", "/robot/joint_states"):
                                sub_id = next_sub = next_sub + 1
                                subscribed[sub_id] = ch
                                ws.send(
                                    json.dumps(
                                        {
                                            "op": "subscribe",
                                            "subscriptions": [
                                                {"id": sub_id, "channelId": ch["id"]}
                                            ],
                                        }
                                    )
                                )
                    continue
                opcode, sub_id, _log_time = struct.unpack_from("<BIQ", raw)
                if opcode != 1 or sub_id not in subscribed:
                    continue
                ch = subscribed[sub_id]
                cls = _proto_class(ch["schemaName"], ch["schema"])
                got[ch["topic"]] = cls.FromString(raw[13:])
    finally:
        proc.terminate()
        proc.wait(timeout=20)
        bus.close()
    image = got["/camera/front"]
    assert image.format == "jpeg" and bytes(image.data) == jpeg.tobytes()  # the bytes as sent
    joints = got["/robot/joint_states"]
    assert [j.name for j in joints.joints] == ["shoulder", "elbow"]
    assert [j.position for j in joints.joints] == [0.25, -0.5]


def test_monitor_sees_a_process_stall_die_and_come_back(zenoh_loopback, prefix):
    import signal
    import socket
    import threading

    common = ["--set", f"rig.prefix={prefix}", "--set", zenoh_override(zenoh_loopback)]
    monitor = subprocess.Popen(
        process_cmd("monitor", *common, "--set", "monitor.log_interval_s=0.5"),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(monitor.stdout), daemon=True).start()
    host = socket.gethostname()

    def wait_for(pattern: str, since: int, timeout: float = 20.0) -> int:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for i in range(since, len(lines)):
                if re.search(pattern, lines[i]):
                    return i
            time.sleep(0.1)
        raise AssertionError(f"monitor never showed {pattern!r}; last lines: {lines[-12:]}")

    mapper = subprocess.Popen(process_cmd("mapper", *common))
    try:
        at = wait_for(rf"^mapper\s+{re.escape(host)}\s+alive", 0)
        mapper.send_signal(signal.SIGSTOP)  # alive (token held) but silent
        at = wait_for(r"^mapper\s+\S+\s+STALLED", at)
        mapper.send_signal(signal.SIGCONT)
        at = wait_for(r"^mapper\s+\S+\s+alive", at)
        mapper.kill()
        mapper.wait()
        at = wait_for(r"^mapper\s+\S+\s+DIED", at)
        wait_for(rf"process mapper on {re.escape(host)} died", 0)
        mapper = subprocess.Popen(process_cmd("mapper", *common))
        at = wait_for(r"^mapper\s+\S+\s+alive", at)
        wait_for(rf"process mapper on {re.escape(host)} is back", 0)
    finally:
        mapper.kill()
        mapper.wait()
        monitor.terminate()
        monitor.wait(timeout=20)


def test_monitor_tells_a_stop_from_a_death_under_the_launcher(tmp_path, zenoh_loopback, prefix):
    """A supervised process that is SIGKILLed died; the same processes stopped by the
    launcher's own shutdown (SIGTERM, in reverse order) stopped, and none of them died."""
    import os
    import signal
    import socket
    import sys
    import threading

    import yaml

    from .conftest import free_port

    rig = {
        "rig": {"prefix": prefix},
        "zenoh": zenoh_loopback,
        "data_dir": str(tmp_path / "data"),
        # Stopped in reverse: the mapper, then the bridge (while the monitor still
        # watches), then the monitor.
        "processes": [{"name": "monitor"}, {"name": "bridge"}, {"name": "mapper"}],
        "monitor": {"log_interval_s": 0.5},
        "bridge": {"port": free_port()},
    }
    config = tmp_path / "rig.yaml"
    config.write_text(yaml.safe_dump(rig))
    launch = subprocess.Popen(
        [sys.executable, "-m", "teledemo.tools.cli", "launch", str(config)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(launch.stdout), daemon=True)
    reader.start()
    host = re.escape(socket.gethostname())

    def wait_for(pattern: str, since: int = 0, timeout: float = 30.0) -> tuple[int, re.Match]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for i in range(since, len(lines)):
                if m := re.search(pattern, lines[i]):
                    return i, m
            assert launch.poll() is None, "".join(lines[-20:])
            time.sleep(0.1)
        raise AssertionError(f"never saw {pattern!r}; last lines:\n{''.join(lines[-20:])}")

    try:
        at, _ = wait_for(rf"/monitor +\| mapper +{host} +alive")
        wait_for(rf"/monitor +\| bridge +{host} +alive", at)
        _, m = wait_for(r"^launch +\| mapper (?:starting|running) pid (\d+)")
        os.kill(int(m.group(1)), signal.SIGKILL)
        at, _ = wait_for(rf"WARNING process mapper on {host} died", at)
        at, _ = wait_for(rf"INFO process mapper on {host} is back", at)
        at, _ = wait_for(rf"/monitor +\| mapper +{host} +alive", at)
        stop_at = len(lines)
        os.killpg(launch.pid, signal.SIGINT)
        assert launch.wait(timeout=60) == 0, "".join(lines[-30:])
    finally:
        if launch.poll() is None:
            os.killpg(launch.pid, signal.SIGKILL)
            launch.wait()
    reader.join(timeout=10)  # the last lines
    after = "".join(lines[stop_at:])
    assert re.search(rf"INFO process mapper on {host} stopped", after), after
    assert "died" not in after and "DIED" not in after, after


def test_monitor_tells_a_stopped_agent_from_a_killed_one(zenoh_loopback, prefix):
    import signal
    import sys
    import threading

    common = ["--set", f"rig.prefix={prefix}", "--set", zenoh_override(zenoh_loopback)]
    monitor = subprocess.Popen(
        process_cmd("monitor", *common, "--set", "monitor.log_interval_s=0.5"),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(monitor.stdout), daemon=True).start()

    def wait_for(pattern: str, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while not any(re.search(pattern, line) for line in lines):
            assert time.monotonic() < deadline, f"never saw {pattern!r}:\n{''.join(lines[-12:])}"
            time.sleep(0.1)

    def agent(machine: str) -> subprocess.Popen:
        return subprocess.Popen(
            [
                sys.executable,
                "-m",
                "teledemo.tools.cli",
                "agent",
                "--machine",
                machine,
                "--config",
                str(LAUNCH),
                *common,
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )

    stopped, killed = agent("mon_stopped"), agent("mon_killed")
    try:
        wait_for(r"^agent\s+mon_stopped\s+alive")
        wait_for(r"^agent\s+mon_killed\s+alive")
        stopped.send_signal(signal.SIGTERM)
        assert stopped.wait(timeout=30) == 0
        killed.kill()
        killed.wait()
        wait_for(r"process agent on mon_killed died")
        wait_for(r"process agent on mon_stopped stopped")
        wait_for(r"^agent\s+mon_stopped\s+stopped")
        assert not any("agent on mon_stopped died" in line for line in lines), lines
    finally:
        for proc in (stopped, killed, monitor):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
