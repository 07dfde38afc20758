"""teledemo replay on real processes: a sim episode recorded by the scripted operator is
replayed on a fresh sim rig (launched by `teledemo launch`) through the real CLI, over a
loopback Zenoh; the report is checked against the recording read back from the MCAP."""

from __future__ import annotations

import json
import os
import pty
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from teledemo.common.bus import Bus, PubMaster, SubMaster
from teledemo.common.episode_client import EpisodeClient
from teledemo.common.episode_file import EpisodeFile
from teledemo.schemas import EStop, RobotCommand, RobotState, topics
from teledemo.tools import replay

from .conftest import LAUNCH, REPO, zenoh_override
from .harness import RigUnderTest, cli_argv, set_args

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


class SimRig(RigUnderTest):
    """`teledemo launch rigs/sim_replay.yaml` (the sim arm alone) on this test's prefix,
    and a bus to watch it."""

    def __init__(self, tmp: Path, zenoh_section: dict, prefix: str, *sets: str):
        self.launch = REPO / "rigs" / "sim_replay.yaml"
        self.sets = set_args({"rig.prefix": prefix, "zenoh": zenoh_section})
        more = set_args({"bridge.port": 0}) + [a for s in sets for a in ("--set", s)]
        argv = cli_argv("launch", str(self.launch), *self.sets, *more)
        watch, queued = [topics.ROBOT_STATE, topics.ROBOT_STATUS], [topics.ROBOT_COMMAND]
        super().__init__(
            [argv], tmp / "rig.log", prefix, zenoh_section, watch, queued, name="replay-test"
        )
        self.wait_until("the sim rig's first status", lambda: self.sm[topics.ROBOT_STATUS], 30)
        self.replay_started_ns = 0

    def replay(self, episode: Path, *args: str) -> list[str]:
        """The argv of a replay about to start: commands stamped before now are not its."""
        self.replay_started_ns = time.time_ns()
        return cli_argv("replay", str(episode), "--launch", str(self.launch), *self.sets, *args)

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
            commands = self.commands_from("replay")  # a previous replay's, late, are not
            seen += sum(c.stamp_ns >= self.replay_started_ns for c in commands)
            self.sm.update(timeout=0.02)


@pytest.fixture(scope="module")
def episode(scripted_episodes) -> Path:
    """A sim episode recorded by the scripted operator: the session's first (replay reads
    its robot state and commands)."""
    path = scripted_episodes.files[0]
    with EpisodeFile(path) as ep:
        assert ep.episode["success"] == "true" and int(ep.episode["scene_seed"]) >= 0
    return path


@pytest.fixture
def rig(tmp_path, zenoh_loopback, prefix):
    sim = SimRig(tmp_path, zenoh_loopback, prefix)
    yield sim
    sim.close()


@pytest.mark.slow
def test_a_replay_on_a_fresh_rig_reproduces_the_success_and_follows_the_recording(
    episode, rig, tmp_path
):
    rec = replay.load_recording(episode)
    plot = tmp_path / "replay.png"
    out = subprocess.run(
        rig.replay(episode, "--json", "--plot", str(plot)),
        capture_output=True,
        text=True,
        timeout=120,
    )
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


@pytest.mark.slow
def test_the_e_stop_stops_a_replay(episode, rig):
    proc = subprocess.Popen(
        rig.replay(episode, "--json"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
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


@pytest.mark.slow
def test_ctrl_c_and_q_stop_a_replay(episode, rig):
    proc = subprocess.Popen(
        rig.replay(episode, "--json"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    rig.wait_for_replay_commands(proc, 20)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 1, out + err
    assert json.loads(out)["stopped_by"] == "SIGINT"
    # q on the terminal the replay runs in (a pty: stdin is a tty there).
    main, terminal = pty.openpty()
    proc = subprocess.Popen(
        rig.replay(episode, "--json"),
        stdin=terminal,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    os.close(terminal)
    try:
        rig.wait_for_replay_commands(proc, 20)
        os.write(main, b"q")
        out, err = proc.communicate(timeout=30)
    finally:
        os.close(main)
    assert proc.returncode == 1, out + err
    assert json.loads(out)["stopped_by"] == "key"


@pytest.mark.slow
def test_a_robot_whose_joint_names_differ_is_refused(episode, tmp_path, zenoh_loopback, prefix):
    """The same arm, its joints listed in another order: a recording's targets would go
    to the wrong joints."""
    order = ["shoulder", "waist", "elbow", "forearm_roll", "wrist_pitch", "wrist_roll"]
    sim = SimRig(
        tmp_path,
        zenoh_loopback,
        prefix,
        f"sim_robot.arm_joints={order}",
        f"sim_robot.arm_actuators={order}",
    )
    try:
        out = subprocess.run(sim.replay(episode), capture_output=True, text=True, timeout=60)
        assert out.returncode == 2, out.stdout + out.stderr
        assert "differ from the recording's" in out.stderr and str(order) in out.stderr
        assert not sim.commands_from("replay")
    finally:
        sim.close()


@pytest.mark.slow
def test_a_rig_whose_mapper_commands_the_robot_is_refused(episode, rig):
    proc = subprocess.Popen(
        rig.replay(episode), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    while proc.poll() is None:  # idle commands, as a mapper sends them
        rig.pm.send(topics.ROBOT_COMMAND, RobotCommand(mode="ee_velocity"))
        time.sleep(1 / 30)
    out, err = proc.communicate()
    assert proc.returncode == 2, out + err
    assert f"{rig.bus.process} already sends on {rig.bus.key(topics.ROBOT_COMMAND)}" in err
    assert not rig.commands_from("replay")


@pytest.mark.slow
def test_no_rig_answering_is_a_clear_error(episode, tmp_path, zenoh_loopback, prefix):
    out = subprocess.run(
        cli_argv(
            "replay",
            str(episode),
            "--launch",
            str(REPO / "rigs" / "sim_replay.yaml"),
            "--set",
            f"rig.prefix={prefix}",
            "--set",
            zenoh_override(zenoh_loopback),
            "--timeout",
            "1",
        ),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 1
    assert f"no robot answered on {prefix}/robot/state within 1 s" in out.stderr


@pytest.mark.slow
def test_an_episode_with_no_joint_targets_is_refused(tmp_path):
    """The same recording with RobotState.joint_target left out, as drivers before
    message set 3 recorded it."""
    from mcap.writer import Writer

    bare = tmp_path / "episode_000000.mcap"
    with EpisodeFile(FIXTURE) as ep, open(bare, "wb") as out:
        writer = Writer(out)
        writer.start()
        schemas = {
            sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in ep.schemas.items()
        }
        channels = {
            cid: writer.register_channel(
                c.topic, c.message_encoding, schemas.get(c.schema_id, 0), dict(c.metadata)
            )
            for cid, c in ep.channels.items()
        }
        for _schema, channel, message in ep.messages():
            data = message.data
            if channel.topic == "/robot/state":
                body = json.loads(data)
                body.pop("joint_target")
                data = json.dumps(body).encode()
            writer.add_message(
                channels[channel.id], message.log_time, data, message.publish_time, message.sequence
            )
        for name, values in ep.metadata.items():
            writer.add_metadata(name, values)
        writer.finish()
    out = subprocess.run(
        cli_argv("replay", str(bare), "--launch", str(LAUNCH)),
        capture_output=True,
        text=True,
        timeout=60,
    )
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
    assert report["overall"]["deg"] == {
        k: v for k, v in report["per_joint"][JOINTS[5]].items() if k != "unit"
    }
    assert [report["per_joint"][j]["unit"] for j in JOINTS] == units
    exact = replay.follow_report(rec, rec.times_s, rec.joint_pos, units)
    assert exact["overall"]["rad"]["max"] == 0 and exact["states"] == len(rec.times_s)
    assert replay.follow_report(rec, rec.times_s + 1e3, rec.joint_pos, units) == {"states": 0}
    assert replay.due_index(rec, 0.0, 1.0) == 0
    assert replay.due_index(rec, rec.times_s[5] / 2, 2.0) == 5


def follower_rig(path: Path, port: Path, calibration, *processes: str) -> Path:
    """An emulated SO-101 follower driven through LeRobot's SOFollower, in degrees, its
    driver niced as rigs/so101_replay.yaml has it (its bus reads must not wait behind
    other work)."""
    data = {
        "rig": {"name": "so101_replay", "robot_type": "so101_follower", "task": "wave"},
        "processes": [
            {"name": p, **({"realtime": {"nice": -15}} if p == "lerobot_robot" else {})}
            for p in processes
        ],
        "lerobot_robot": {
            "type": "so101_follower",
            "port": str(port),
            "id": calibration.follower_id,
            "calibration_dir": str(calibration.follower_dir),
            "use_degrees": True,
        },
    }
    path.write_text(yaml.safe_dump(data))
    return path


def wave(t: float, start: np.ndarray) -> np.ndarray:
    """A slow wave of every joint about where it started: 15 deg (the gripper 15 of its
    0..100) at 0.4 Hz, each joint a little out of phase."""
    phases = np.arange(len(start)) * 0.5
    return start + 15.0 * np.sin(2 * np.pi * 0.4 * t + phases) * np.minimum(1.0, t)


@pytest.mark.slow
@pytest.mark.lerobot
def test_an_emulated_so101_follower_follows_a_recorded_episode(
    tmp_path, zenoh_loopback, prefix, calibration_dir
):
    """An episode recorded by the real logger from the real LeRobot driver (the test sends
    the joint targets a mapper would) is replayed on a fresh emulated follower: every joint
    within 2 degrees at p99 (the gripper within 2 of its 0..100)."""
    from teledemo.common.servo_emulator import ArmProcess

    from .servo_rig import CALIBRATION

    sets = ["--set", f"rig.prefix={prefix}", "--set", zenoh_override(zenoh_loopback)]
    bus = Bus("replay-test", prefix, zenoh_loopback)
    pm = PubMaster(bus)
    sm = SubMaster(bus, [topics.ROBOT_STATE, topics.EPISODE_STATUS], queued=[topics.EPISODE_STATUS])
    arm = ArmProcess(tmp_path / "follower", calibration=CALIBRATION).start()
    record = follower_rig(
        tmp_path / "record.yaml", arm.path, calibration_dir, "logger", "lerobot_robot"
    )
    log = (tmp_path / "record.log").open("w")
    rig = subprocess.Popen(
        cli_argv("launch", str(record), "--data", str(tmp_path / "data"), *sets),
        stdout=log,
        stderr=log,
    )
    try:
        deadline = time.monotonic() + 60
        while (
            not isinstance(sm[topics.ROBOT_STATE], RobotState) or sm[topics.EPISODE_STATUS] is None
        ):
            assert time.monotonic() < deadline, (tmp_path / "record.log").read_text()
            sm.update(timeout=0.1)
        state = sm[topics.ROBOT_STATE]
        names, start = list(state.joint_names), state.joint_pos.copy()
        assert state.joint_units == ["deg"] * 5 + ["0..100"]
        client = EpisodeClient(bus)
        assert client.request("start", timeout_s=5).ok
        began = time.monotonic()
        while (t := time.monotonic() - began) < 5.0:
            pm.send(
                topics.ROBOT_COMMAND,
                RobotCommand(mode="joint_target", joint_names=names, joint_target=wave(t, start)),
            )
            sm.update(timeout=0.01)
        assert client.request("stop", success=True, timeout_s=5).ok
        deadline = time.monotonic() + 20
        while not list((tmp_path / "data").glob("episode_*.mcap")):
            assert time.monotonic() < deadline, "the episode was never saved"
            sm.update(timeout=0.1)
    finally:
        rig.terminate()
        rig.wait(timeout=30)
        arm.stop()
        log.close()
    (episode,) = sorted((tmp_path / "data").glob("episode_*.mcap"))
    rec = replay.load_recording(episode)
    assert rec.joint_names == names and rec.joint_units == ["deg"] * 5 + ["0..100"]
    assert np.ptp(rec.joint_pos, axis=0).min() > 20  # every joint really moved

    fresh = ArmProcess(tmp_path / "fresh_follower", calibration=CALIBRATION).start()
    launch = follower_rig(tmp_path / "replay.yaml", fresh.path, calibration_dir, "lerobot_robot")
    log = (tmp_path / "replay_rig.log").open("w")
    rig = subprocess.Popen(cli_argv("launch", str(launch), *sets), stdout=log, stderr=log)
    states = SubMaster(bus, [], queued=[topics.ROBOT_STATE, topics.ROBOT_COMMAND])
    try:
        # The arm left 20 away from where the episode starts: the replay eases in first.
        away = start + 20.0
        deadline = time.monotonic() + 60
        while (state := states[topics.ROBOT_STATE]) is None or (
            np.abs(state.joint_pos - away).max() > 1.0
        ):
            assert time.monotonic() < deadline, (tmp_path / "replay_rig.log").read_text()
            pm.send(
                topics.ROBOT_COMMAND,
                RobotCommand(mode="joint_target", joint_names=names, joint_target=away),
            )
            states.update(timeout=0.02)
        time.sleep(0.5)  # our commands have expired: the driver holds there
        states.update()
        states.drain()
        proc = subprocess.Popen(
            cli_argv(
                "replay", str(episode), "--launch", str(launch), *sets, "--json", "--timeout", "30"
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        sent: list[RobotCommand] = []
        while proc.poll() is None:
            states.update(timeout=0.05)
            sent += [
                m for _, _, m in states.drain() if isinstance(m, RobotCommand) and m.src == "replay"
            ]
        out, err = proc.communicate()
    finally:
        rig.terminate()
        rig.wait(timeout=30)
        fresh.stop()
        log.close()
        bus.close()
    assert proc.returncode == 0, out + err + (tmp_path / "replay_rig.log").read_text()
    report = json.loads(out)
    assert report["stopped_by"] == "end" and "success" not in report
    assert "reset" not in report["scene"]  # a real arm has no scene to reset
    ease = report["ease_in"]
    assert ease["speed"] == [30.0] * 5 + [15.0]  # deg/s and 0..100/s: the defaults
    assert np.allclose(ease["distance"], 20.0, atol=1.5) and ease["seconds"] > 1.2
    # The replay's targets on the way, over every 0.1 s or more: no joint faster than its
    # ease-in speed, give or take 20 ms between making a target and stamping it.
    easing = [c for c in sent if c.stamp_ns <= sent[0].stamp_ns + ease["seconds"] * 1e9]
    assert len(easing) > 10
    t = np.array([c.stamp_ns for c in easing]) / 1e9
    targets = np.array([c.joint_target for c in easing])
    later = np.searchsorted(t, t + 0.1)
    pairs = np.flatnonzero(later < len(t))
    moved = np.abs(targets[later[pairs]] - targets[pairs])
    allowed = np.outer(t[later[pairs]] - t[pairs] + 0.02, ease["speed"])
    assert np.all(moved <= allowed), (moved / allowed).max(axis=0)
    assert np.abs(targets[0] - away).max() < 1.5  # from where the arm was
    error = report["joint_error"]
    assert error["states"] >= 0.9 * len(rec.times_s)
    assert {name: s["unit"] for name, s in error["per_joint"].items()} == dict(
        zip(names, rec.joint_units, strict=True)
    )
    # Measured: p99 0.34 deg, max 0.44 (about one 100 Hz tick of the wave's 38 deg/s).
    for name, stats in error["per_joint"].items():
        assert stats["p99"] <= 2.0, (name, error)
