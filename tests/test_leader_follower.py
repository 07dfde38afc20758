"""Leader-follower on real processes: `teledemo launch rigs/so101_leader.yaml` with two
emulated SO-101 arms (Feetech buses on ptys), LeRobot's own SOLeader and SOFollower driving
them, a video file as the OpenCV camera. The follower engages by the ramp with no step over
the bound, holds while the leader is unplugged and engages again after; it tracks a moving
leader, and an episode is recorded, exported with `teledemo export lerobot` and loaded by
LeRobot.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from teledemo.common.bus import Bus, SubMaster
from teledemo.common.episode_client import EpisodeClient
from teledemo.common.servo_emulator import SCRIPTS, ArmProcess
from teledemo.schemas import InputState, LogEntry, RobotCommand, RobotState, topics

from .conftest import REPO
from .harness import RigUnderTest, cli_argv, set_args
from .servo_rig import CALIBRATION, FOLLOWER_ID, LEADER_ID, LEADER_SCRIPT, ticks_to_lerobot

pytestmark = pytest.mark.slow  # every test here starts processes

RIG = REPO / "rigs" / "so101_leader.yaml"
ENGAGE_SPEED = 30.0  # deg/s (gripper: 0..100 units/s)
ENGAGE_DISTANCE = 5.0  # deg: rigs/so101_leader.yaml's mapper.engage_distance
DRIVER_HZ = 100.0
START_OFFSET_TICKS = {1: 700, 2: -600, 3: 500}
"""Where the follower starts, from the middle of each range: 40-60 degrees from anything
the leader's wave reaches there, so the engage has to ramp."""


def write_video(path: Path) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (320, 240))
    for i in range(30):
        writer.write(np.full((240, 320, 3), i * 8, np.uint8))
    writer.release()


def follower_start() -> dict[int, float]:
    """Encoder ticks the follower's servos start at."""
    return {
        i: (cal.range_min + cal.range_max) / 2 + cal.homing_offset + START_OFFSET_TICKS.get(i, 0)
        for i, cal in CALIBRATION.items()
    }


class Watch:
    """Everything the test listens to on the rig's bus, in arrival order."""

    def __init__(self, bus: Bus):
        self.sm = SubMaster(
            bus,
            [],
            queued=[
                topics.ROBOT_STATE,
                topics.ROBOT_COMMAND,
                topics.input_topic("leader"),
                "log/mapper",
            ],
        )
        self.states: list[RobotState] = []
        self.commands: list[RobotCommand] = []
        self.leader: list[InputState] = []
        self.notes: list[tuple[int, str]] = []
        """The mapper's joint-target log lines: (stamp_ns, message)."""

    def pump(self, seconds: float = 0.02) -> None:
        self.sm.update(timeout=seconds)
        for _topic, _recv, msg in self.sm.drain():
            if isinstance(msg, RobotState):
                self.states.append(msg)
            elif isinstance(msg, RobotCommand):
                self.commands.append(msg)
            elif isinstance(msg, InputState):
                self.leader.append(msg)
            elif isinstance(msg, LogEntry) and msg.message.startswith("joint-target"):
                self.notes.append((msg.stamp_ns, msg.message))

    def until(self, condition, timeout: float, what: str):
        deadline = time.monotonic() + timeout
        while not (found := condition()):
            assert time.monotonic() < deadline, f"timed out after {timeout} s: {what}"
            self.pump()
        return found

    def note(self, text: str, after: int = 0) -> int:
        """Index of the first mapper note from `after` on that contains `text`."""
        return (
            self.until(
                lambda: next(
                    (i + 1 for i, (_, n) in enumerate(self.notes) if i >= after and text in n), 0
                ),
                60.0,  # the rig's start-up (LeRobot and torch imports) on a loaded machine
                f"the mapper to log {text!r} (it logged {self.notes})",
            )
            - 1
        )


class Rig(RigUnderTest):
    """rigs/so101_leader.yaml launched on two emulated arms, and the test's view of its bus."""

    def __init__(
        self,
        tmp_path,
        zenoh_loopback,
        prefix,
        script,
        follower_positions=None,
        sets: tuple[str, ...] = (),
    ):
        self.follower = ArmProcess(
            tmp_path / "follower", calibration=CALIBRATION, positions=follower_positions
        ).start()
        self.leader = ArmProcess(tmp_path / "leader", script=script, calibration=CALIBRATION)
        self.leader.start()
        video = tmp_path / "front.avi"
        write_video(video)
        self.data = tmp_path / "data"
        camera = (
            f"{{name: front, source: '{video}', width: 320, height: 240, rate_hz: 30, loop: true}}"
        )
        overrides = {
            "rig.prefix": prefix,
            "zenoh": zenoh_loopback,
            "lerobot_robot.port": self.follower.path,
            "lerobot_robot.id": FOLLOWER_ID,
            "input.leader.port": self.leader.path,
            "input.leader.id": LEADER_ID,
            "mapper.engage_speed": ENGAGE_SPEED,
            "camera_front.cameras": f"[{camera}]",
        }
        more = [arg for s in sets for arg in ("--set", s)]
        launch = cli_argv("launch", str(RIG), "--data", str(self.data), *set_args(overrides), *more)
        super().__init__([launch], tmp_path / "launch.log", prefix, zenoh_loopback)
        self.watch = Watch(self.bus)
        self.output = ""

    def stop(self) -> int:
        """Stop the rig as Ctrl-C does, then the arms; its exit code (its log: .output)."""
        self.output = self.close(signal.SIGINT)
        self.follower.stop()
        self.leader.stop()
        return self.proc.returncode


def leader_degrees(script: str, t_s: float) -> np.ndarray:
    """The leader's joints in LeRobot's units t_s after its emulator started, by its script."""
    hands = SCRIPTS[script](CALIBRATION)
    out = []
    for i, cal in CALIBRATION.items():
        ticks = (hands[i](t_s) - cal.homing_offset) % 4096
        out.append(ticks_to_lerobot(i, ticks))
    return np.array(out)


@pytest.mark.lerobot
def test_engage_ramps_with_no_step_over_the_bound_and_a_lost_leader_holds(
    tmp_path, zenoh_loopback, prefix, calibration_dir
):
    """The leader is held still, 40-60 degrees from where the follower starts. A loaded
    machine can stall the rig's processes for a few hundred ms; the mapper then holds and
    engages again by the same rule, so the checks hold for every ramp, not only the first."""
    rig = Rig(tmp_path, zenoh_loopback, prefix, "still", follower_start())
    watch = rig.watch
    leader = leader_degrees("still", 0.0)
    try:
        ramp = watch.note("closing the gap at engage_speed")
        engaged = watch.note("engaged", after=ramp)
        ramp_from, ramp_to = watch.notes[ramp][0], watch.notes[engaged][0]
        assert (ramp_to - ramp_from) / 1e9 > 1.0  # 40-60 degrees at 30 deg/s: not a jump
        watch.until(
            lambda: np.abs(watch.states[-1].joint_pos - leader).max() <= 2.0,
            20.0,
            "the follower within 2 degrees of the leader",
        )
        goals = np.array([s.joint_target for s in watch.states])
        positions = np.array([s.joint_pos for s in watch.states])
        # Each ramp (from a "closing the gap" note to the mapper's next note): over any ten
        # of its commands, the target moves no faster than engage_speed, by the commands'
        # own stamps. Each command's step is capped at a period's worth, so a stalled
        # mapper ramps slower, never faster.
        sent = np.array([c.stamp_ns for c in watch.commands])
        targets = np.array([c.joint_target for c in watch.commands])
        stamps = [t for t, _ in watch.notes] + [np.iinfo(np.int64).max]
        checked = 0
        for k, (t_note, note) in enumerate(watch.notes):
            if "closing the gap" not in note:
                continue
            inside = (sent > t_note) & (sent < stamps[k + 1])
            t, x = sent[inside] / 1e9, targets[inside]
            moved = np.abs(x[10:] - x[:-10]).max(axis=1)
            allowed = ENGAGE_SPEED * (t[10:] - t[:-10] + 1.0 / DRIVER_HZ)
            assert np.all(moved <= allowed + 1e-6), (note, np.max(moved - allowed))
            checked += len(moved)
        assert checked > 100  # most of the way was a ramp
        # No jump of the follower, from its first state on: no step between two states over
        # engage_distance (a start-up jump would be the whole 40-60 degree gap). After a
        # stall long enough for the driver's watchdog to hold, the arm catches up with the
        # ramp at its own speed limit, so one step says nothing finer than that.
        for name, series in (("goal", goals), ("position", positions)):
            steps = np.abs(np.diff(series, axis=0)).max(axis=1)
            assert steps.max() <= ENGAGE_DISTANCE, (name, steps.max())
        # The leader goes: nothing more is sent, the follower holds where it is.
        unplugged = len(watch.notes)
        rig.leader.unplug()
        hold = watch.note("holding", after=unplugged)  # no leader reading, then not connected
        held_from = len(watch.states)
        watch.until(lambda: len(watch.states) - held_from > 50, 5.0, "follower states")
        held = np.array([s.joint_target for s in watch.states[held_from:]])
        assert np.abs(held - held[0]).max() < 0.1
        # It returns: the same rule again, and the follower is where the leader is now.
        rig.leader.replug()
        watch.note("engaged directly", after=hold)
    finally:
        returncode = rig.stop()
    assert returncode == 0, rig.output[-4000:]


@pytest.mark.lerobot
def test_the_follower_tracks_a_moving_leader_and_the_episode_exports(
    tmp_path, zenoh_loopback, prefix, calibration_dir
):
    rig = Rig(tmp_path, zenoh_loopback, prefix, LEADER_SCRIPT)
    watch = rig.watch
    # The monotonic clock the emulator stamps with, against the wall clock messages carry.
    wall_minus_mono_ns = time.time_ns() - time.monotonic_ns()
    try:
        watch.note("engaged")
        watch.pump(1.0)  # settled
        client = EpisodeClient(rig.bus)
        assert client.request("start", timeout_s=10).ok
        first = len(watch.states)
        watch.until(lambda: len(watch.states) - first > 400, 20.0, "4 s of follower states")
        assert client.request("stop", success=True, timeout_s=10).ok
        recorded = watch.states[first:]
        since_start = -wall_minus_mono_ns - rig.leader.started_ns
        state_t = np.array([s.stamp_ns + since_start for s in recorded]) / 1e9
        reading_t = np.array([s.command_input_stamp_ns + since_start for s in recorded]) / 1e9
        goals = np.array([s.joint_target for s in recorded])
        positions = np.array([s.joint_pos for s in recorded])
        # Tracking, with the delays taken out (the bench measures those: a loaded machine
        # stalls the rig's processes for tens of ms, and the leader moves at up to 95 deg/s):
        # the goal written is the leader's pose at the reading it came from, and the arm
        # reaches its goal after its own steady servo delay, each within 2 degrees (the
        # gripper in its 0..100) at p99.
        leader_at_reading = np.array([leader_degrees(LEADER_SCRIPT, t) for t in reading_t])
        # Settled: the goal in force came from a reading under 30 ms old and the driver's
        # last state was under 30 ms before, with no stall of either in the last 0.3 s
        # (after a stall the arm catches up at its speed limit). A loaded machine stalls
        # the rig's processes now and then; the bench measures how often and how long.
        age_s = state_t - reading_t
        gap_s = np.diff(state_t, prepend=state_t[0])
        stalled = (age_s > 0.03) | (gap_s > 0.03)
        last_stall = np.maximum.accumulate(np.where(stalled, state_t, -np.inf))
        settled = state_t - last_stall > 0.3
        assert settled.mean() >= 0.25, f"settled for only {settled.mean():.0%} of the episode"
        goal_p99 = np.percentile(np.abs(goals - leader_at_reading)[settled], 99, axis=0)

        def p99_behind_goal(lag_s: float) -> float:
            """p99 over joints and states of |position - the goal in force lag_s earlier|."""
            k = np.searchsorted(state_t, state_t - lag_s, side="right") - 1
            ok = (k >= 0) & settled
            return float(np.percentile(np.abs(positions[ok] - goals[k[ok]]), 99, axis=0).max())

        lags = np.arange(0.0, 0.1, 0.005)
        by_lag = [p99_behind_goal(lag) for lag in lags]
        best = int(np.argmin(by_lag))
        print(
            f"settled {settled.mean():.0%} of the time: goal vs leader at its reading p99 "
            f"{np.round(goal_p99, 2)}; position vs goal "
            f"p99 {by_lag[best]:.2f} max over joints {lags[best] * 1e3:.0f} ms later"
        )
        assert np.all(goal_p99 <= 2.0), goal_p99
        assert by_lag[best] <= 2.0 and lags[best] <= 0.06, (by_lag[best], lags[best])
        # The leader is read as fast as its bus allows, capped at its rate_hz of 100.
        readings = {m.stamp_ns for m in watch.leader if recorded[0].stamp_ns <= m.stamp_ns}
        span_s = (recorded[-1].stamp_ns - recorded[0].stamp_ns) / 1e9
        ages_ms = [(s.stamp_ns - s.command_input_stamp_ns) / 1e6 for s in recorded]
        print(
            f"leader {len(readings) / span_s:.1f} readings/s; leader reading to the goal "
            f"written from it p50 {np.median(ages_ms):.1f} ms p99 "
            f"{np.percentile(ages_ms, 99):.1f} ms"
        )
        assert len(readings) / span_s >= 60
    finally:
        returncode = rig.stop()
    assert returncode == 0, rig.output[-4000:]
    (episode,) = sorted(rig.data.glob("episode_*.mcap"))
    dataset = tmp_path / "dataset"
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "teledemo.tools.cli",
            "export",
            "lerobot",
            str(rig.data),
            "--out",
            str(dataset),
            "--repo-id",
            "test/so101_leader",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("test/so101_leader", root=dataset)
    assert ds.num_episodes == 1 and ds.meta.robot_type == "so101_follower"
    # 4 s recorded; the export drops the ticks where the camera had a gap (its log says how
    # many), so a loaded machine's slow video decode costs frames, never the episode.
    assert f"{ds.num_frames} frames" in run.stdout and ds.num_frames >= ds.fps
    assert "observation.images.front" in ds.features
    assert ds[ds.num_frames // 2]["observation.state"].shape[-1] >= 6
