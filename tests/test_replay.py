"""teledemo replay on real processes: a sim episode recorded by the scripted operator is
replayed on a fresh sim rig (launched by `teledemo launch`) through the real CLI, over a
loopback Zenoh; the report is checked against the recording read back from the MCAP."""

from __future__ import annotations

import json
import os
import pty
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from teledemo.common.bus import Bus, PubMaster, SubMaster
from teledemo.common.episode_file import EpisodeFile
from teledemo.schemas import EStop, RobotCommand, topics
from teledemo.tools import replay

from .conftest import LAUNCH, REPO, free_port, zenoh_loopback, zenoh_override  # noqa: F401

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "episode_schema3.mcap"
JOINTS = ["waist", "shoulder", "elbow", "forearm_roll", "wrist_pitch", "wrist_roll"]


def rig_file(path: Path, keep: list[str]) -> Path:
    """launch.yaml with only the processes `keep` and their sections."""
    data = yaml.safe_load(LAUNCH.read_text())
    names = {p["name"] for p in data["processes"]}
    data["processes"] = [p for p in data["processes"] if p["name"] in keep]
    for name in names - set(keep):
        data.pop(name, None)
    path.write_text(yaml.safe_dump(data))
    return path


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "teledemo.tools.cli", *args]


class SimRig:
    """`teledemo launch rigs/sim_replay.yaml` (the sim arm alone) on this test's prefix,
    and a bus to watch it."""

    def __init__(self, tmp: Path, zenoh_section: dict, prefix: str, *sets: str):
        self.launch = REPO / "rigs" / "sim_replay.yaml"
        self.sets = ["--set", f"rig.prefix={prefix}", "--set", zenoh_override(zenoh_section)]
        self.log = (tmp / "rig.log").open("w")
        self.proc = subprocess.Popen(
            cli("launch", str(self.launch), *self.sets, "--set", "bridge.port=0",
                *[arg for s in sets for arg in ("--set", s)]),
            stdout=self.log, stderr=self.log,
        )  # fmt: skip
        self.bus = Bus("replay-test", prefix, zenoh_section)
        self.pm = PubMaster(self.bus)
        self.sm = SubMaster(self.bus, [topics.ROBOT_STATE, topics.ROBOT_STATUS],
                            queued=[topics.ROBOT_COMMAND])  # fmt: skip
        deadline = time.monotonic() + 30
        while self.sm[topics.ROBOT_STATUS] is None:
            assert time.monotonic() < deadline, "the sim rig did not come up"
            self.sm.update(timeout=0.1)

    def replay(self, episode: Path, *args: str) -> list[str]:
        return cli("replay", str(episode), "--launch", str(self.launch), *self.sets, *args)

    def commands_from(self, src: str) -> list[RobotCommand]:
        self.sm.update()
        return [m for _, _, m in self.sm.drain() if isinstance(m, RobotCommand) and m.src == src]

    def wait_for_replay_commands(self, proc: subprocess.Popen, count: int) -> None:
        """Until the replay has sent `count` commands (it is past its start-up)."""
        seen = 0
        deadline = time.monotonic() + 30
        while seen < count:
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the replay sent no commands"
            seen += len(self.commands_from("replay"))
            self.sm.update(timeout=0.02)

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=30)
        self.bus.close()
        self.log.close()


@pytest.fixture(scope="module")
def episode(tmp_path_factory) -> Path:
    """One sim episode recorded by the scripted operator (cameras left out: replay reads
    the robot state and commands only)."""
    tmp = tmp_path_factory.mktemp("recorded")
    launch = rig_file(tmp / "record.yaml", ["logger", "sim_robot", "mapper", "input"])
    gen = zenoh_loopback.__wrapped__()
    section = next(gen)
    prefix = f"teledemo/test/replay_rec_{free_port()}"
    try:
        run = subprocess.run(
            cli("launch", str(launch), "--data", str(tmp / "data"), "--episodes", "1",
                "--set", "input.device=scripted", "--set", f"rig.prefix={prefix}",
                "--set", zenoh_override(section),
                "--set", "input.scripted.wait_for=[robot/state, episode/status]"),
            capture_output=True, text=True, timeout=240,
        )  # fmt: skip
    finally:
        next(gen, None)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    (path,) = sorted((tmp / "data").glob("episode_*.mcap"))
    with EpisodeFile(path) as ep:
        assert ep.episode["success"] == "true" and int(ep.episode["scene_seed"]) >= 0
    return path


@pytest.fixture
def rig(tmp_path, zenoh_loopback, prefix):
    sim = SimRig(tmp_path, zenoh_loopback, prefix)
    yield sim
    sim.close()


def test_a_replay_on_a_fresh_rig_reproduces_the_success_and_follows_the_recording(
    episode, rig, tmp_path
):
    rec = replay.load_recording(episode)
    plot = tmp_path / "replay.png"
    out = subprocess.run(rig.replay(episode, "--json", "--plot", str(plot)),
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    report = json.loads(out.stdout)
    assert report["stopped_by"] == "end"
    assert report["scene"]["reset"]["seed"] == rec.scene_seed
    assert report["success"] == {"recorded": True, "replayed": True, "reproduced": True}
    assert report["actions"]["sent"] >= 0.95 * report["actions"]["recorded"]
    error = report["joint_error"]
    assert error["states"] >= 0.9 * len(rec.times_s)
    assert list(error["per_joint"]) == rec.joint_names and report["units"] == ["rad"] * 6
    # The replayed arm runs behind the recording by the time a command takes to be
    # applied: the driver's next tick, plus up to one more for the phase between our
    # clock and its ticks. So no joint may be farther off than two control periods of
    # the recording's fastest motion (measured: p99 0.019 rad, 0.6 of one period's).
    fastest_step = float(np.abs(np.diff(rec.joint_pos, axis=0)).max())
    assert 0.005 < fastest_step  # the arm really moved
    assert error["overall"]["rad"]["p99"] <= 2 * fastest_step, (error, fastest_step)
    assert plot.stat().st_size > 20_000


def test_the_e_stop_stops_a_replay(episode, rig):
    proc = subprocess.Popen(rig.replay(episode, "--json"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        rig.wait_for_replay_commands(proc, 30)  # a second into the playback
        rig.pm.send(topics.ROBOT_ESTOP, EStop(engaged=True, reason="test"))
        engaged = time.monotonic()
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, out + err
    report = json.loads(out)
    assert report["stopped_by"] == "e-stop"
    assert report["actions"]["sent"] < 0.8 * report["actions"]["recorded"]
    assert report["success"]["reproduced"] is False
    assert time.monotonic() - engaged < 5.0  # the report waits for one status at most
    rig.commands_from("replay")
    time.sleep(0.5)  # a replay still sending would have sent 10 by now
    assert not rig.commands_from("replay")


def test_ctrl_c_and_q_stop_a_replay(episode, rig):
    proc = subprocess.Popen(rig.replay(episode, "--json"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    rig.wait_for_replay_commands(proc, 20)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 1, out + err
    assert json.loads(out)["stopped_by"] == "SIGINT"
    # q on the terminal the replay runs in (a pty: stdin is a tty there).
    main, terminal = pty.openpty()
    proc = subprocess.Popen(rig.replay(episode, "--json"), stdin=terminal,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    os.close(terminal)
    try:
        rig.wait_for_replay_commands(proc, 20)
        os.write(main, b"q")
        out, err = proc.communicate(timeout=30)
    finally:
        os.close(main)
    assert proc.returncode == 1, out + err
    assert json.loads(out)["stopped_by"] == "key"


def test_a_robot_whose_joint_names_differ_is_refused(episode, tmp_path, zenoh_loopback, prefix):
    """The same arm, its joints listed in another order: a recording's targets would go
    to the wrong joints."""
    order = ["shoulder", "waist", "elbow", "forearm_roll", "wrist_pitch", "wrist_roll"]
    sim = SimRig(tmp_path, zenoh_loopback, prefix,
                 f"sim_robot.arm_joints={order}", f"sim_robot.arm_actuators={order}")  # fmt: skip
    try:
        out = subprocess.run(sim.replay(episode), capture_output=True, text=True, timeout=60)
        assert out.returncode == 2, out.stdout + out.stderr
        assert "differ from the recording's" in out.stderr and str(order) in out.stderr
        assert not sim.commands_from("replay")
    finally:
        sim.close()


def test_a_rig_whose_mapper_commands_the_robot_is_refused(episode, rig):
    proc = subprocess.Popen(rig.replay(episode), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    while proc.poll() is None:  # idle commands, as a mapper sends them
        rig.pm.send(topics.ROBOT_COMMAND, RobotCommand(mode="ee_velocity"))
        time.sleep(1 / 30)
    out, err = proc.communicate()
    assert proc.returncode == 2, out + err
    assert f"{rig.bus.process} already sends on {rig.bus.key(topics.ROBOT_COMMAND)}" in err
    assert not rig.commands_from("replay")


def test_no_rig_answering_is_a_clear_error(episode, tmp_path, zenoh_loopback, prefix):
    out = subprocess.run(
        cli("replay", str(episode), "--launch", str(REPO / "rigs" / "sim_replay.yaml"), "--set", f"rig.prefix={prefix}",
            "--set", zenoh_override(zenoh_loopback), "--timeout", "1"),
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 1
    assert f"no robot answered on {prefix}/robot/state within 1 s" in out.stderr


def test_an_episode_with_no_joint_targets_is_refused(tmp_path):
    """The same recording with RobotState.joint_target left out, as drivers before
    message set 3 recorded it."""
    from mcap.writer import Writer

    bare = tmp_path / "episode_000000.mcap"
    with EpisodeFile(FIXTURE) as ep, open(bare, "wb") as out:
        writer = Writer(out)
        writer.start()
        schemas = {sid: writer.register_schema(s.name, s.encoding, s.data)
                   for sid, s in ep.schemas.items()}  # fmt: skip
        channels = {cid: writer.register_channel(c.topic, c.message_encoding,
                                                 schemas.get(c.schema_id, 0), dict(c.metadata))
                    for cid, c in ep.channels.items()}  # fmt: skip
        for _schema, channel, message in ep.messages():
            data = message.data
            if channel.topic == "/robot/state":
                body = json.loads(data)
                body.pop("joint_target")
                data = json.dumps(body).encode()
            writer.add_message(channels[channel.id], message.log_time, data,
                               message.publish_time, message.sequence)  # fmt: skip
        for name, values in ep.metadata.items():
            writer.add_metadata(name, values)
        writer.finish()
    out = subprocess.run(cli("replay", str(bare), "--launch", str(LAUNCH)),
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert out.returncode == 2
    assert f"{bare}: no joint targets in /robot/state" in out.stderr


def test_an_old_recording_reads_as_a_replay():
    """Message set 3's recording: its joint targets, the gripper command in force at
    each state, its seed and success, read back through the one episode reader."""
    rec = replay.load_recording(FIXTURE)
    with EpisodeFile(FIXTURE) as ep:
        states = ep.robot_state()
        commands = ep.json_rows(["/robot/command"])["/robot/command"]
        meta = ep.episode
    assert rec.joint_names == states[0][1]["joint_names"] and rec.joint_units == []
    assert np.array_equal(rec.targets, [s["joint_target"] for _, s in states])
    assert rec.times_s[0] == 0 and rec.times_s[-1] == (states[-1][0] - states[0][0]) / 1e9
    assert rec.scene_seed == int(meta["scene_seed"])
    for (stamp, _), gripper in zip(states, rec.gripper, strict=True):
        before = [c["gripper"] for t, c in commands if t <= stamp] or [commands[0][1]["gripper"]]
        assert gripper == before[-1]
    assert rec.gripper.max() > 0.5  # the gripper was closed in it


def test_ease_in_is_bounded_and_arrives():
    """Each joint within its own speed (its unit's), all arriving together."""
    start, goal = np.array([0.0, 1.0, -1.0]), np.array([1.0, 0.5, -1.0])
    speed = np.array([0.5, 0.1, 0.5])  # the second joint's 0.5 takes longest: 5 s
    assert replay.ease_in_duration(start, goal, speed) == 5.0
    times = np.linspace(0, 6, 601)
    path = np.array([replay.ease_in(start, goal, speed, t) for t in times])
    steps = np.abs(np.diff(path, axis=0)) / np.diff(times)[:, None]
    assert np.all(steps.max(axis=0) <= speed + 1e-9)
    assert np.array_equal(path[0], start) and np.array_equal(path[-1], goal)
    assert np.allclose(replay.ease_in(start, goal, speed, 2.5), [0.5, 0.75, -1.0])


def test_the_joint_error_is_taken_at_the_same_episode_time():
    rec = replay.load_recording(FIXTURE)
    lag = 0.05
    times = rec.times_s[1:-1]
    late = np.column_stack(
        [np.interp(times - lag, rec.times_s, rec.joint_pos[:, j]) for j in range(6)]
    )
    units = ["rad"] * 5 + ["deg"]  # two units: each has its own overall figures
    report = replay.follow_report(rec, times, late, units)
    speed = np.abs(np.diff(rec.joint_pos, axis=0) / np.diff(rec.times_s)[:, None]).max(axis=0)
    assert 0 < report["overall"]["rad"]["max"] <= speed[:5].max() * lag * 1.01
    assert report["overall"]["deg"] == {k: v for k, v in report["per_joint"][JOINTS[5]].items()
                                        if k != "unit"}  # fmt: skip
    assert [report["per_joint"][j]["unit"] for j in JOINTS] == units
    exact = replay.follow_report(rec, rec.times_s, rec.joint_pos, units)
    assert exact["overall"]["rad"]["max"] == 0 and exact["states"] == len(rec.times_s)
    assert replay.follow_report(rec, rec.times_s + 1e3, rec.joint_pos, units) == {"states": 0}
    assert replay.due_index(rec, 0.0, 1.0) == 0
    assert replay.due_index(rec, rec.times_s[5] / 2, 2.0) == 5
