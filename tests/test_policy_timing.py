"""A policy in the rig under time pressure, for real: a slow one (an untrained ACT big
enough that a step takes over 200 ms here) never delays the driver, whose watchdog holds
between its actions; and with a camera that cannot keep up, the policy acts on the newest
frame rendered, not on a queue of old states, and the skipped states are counted."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from teledemo.common.episode_client import EpisodeClient
from teledemo.common.episode_file import EpisodeFile
from teledemo.schemas import CameraFrame, PolicyStep, RobotState, RobotStatus, topics

from .harness import RigUnderTest, cli, cli_argv, policy_rig_file, set_args

pytestmark = [pytest.mark.lerobot, pytest.mark.slow]

SLOW_ACT = {
    "policy.dim_model": 1024,
    "policy.dim_feedforward": 4096,
    "policy.n_heads": 8,
    "policy.n_encoder_layers": 1,
    "policy.n_vae_encoder_layers": 1,
    "policy.n_decoder_layers": 10,
    "batch_size": 2,
}
"""An ACT whose one inference (an 8 s chunk of actions through ten 1024-wide decoder layers)
takes over 200 ms on this machine's two cores even when the machine runs fast (a 3 s
chunk: 190 ms once); trained one step, it is untrained."""


@pytest.fixture(scope="module")
def slow_checkpoint(state_export, tmp_path_factory) -> Path:
    """SLOW_ACT, one lerobot-train step, an inference at every tick (n_action_steps 1)."""
    out = tmp_path_factory.mktemp("slow") / "train"
    sets = [a for k, v in SLOW_ACT.items() for a in ("--set", f"{k}={v}")]
    args = ["--steps", "1", "--chunk-s", "8", "--n-action-steps", "1", *sets]
    train = cli("train", str(state_export), "--out", str(out), *args)
    assert train.returncode == 0, train.stdout[-2000:] + train.stderr[-3000:]
    return out / "checkpoints" / "last" / "pretrained_model"


class TimedRig(RigUnderTest):
    """A policy rig; the test keeps every robot state, policy step and camera frame, with
    when it received each frame."""

    def __init__(self, tmp: Path, zenoh_section: dict, prefix: str, keep: list[str], **sets):
        self.data = tmp / "data"
        launch = policy_rig_file(tmp / "rig.yaml", keep)
        sets = set_args({"rig.prefix": prefix, "zenoh": zenoh_section, **sets})
        super().__init__(
            [cli_argv("launch", str(launch), "--data", str(self.data), *sets)],
            tmp / "rig.log",
            prefix,
            zenoh_section,
            watch=[topics.ROBOT_STATUS],
            queued=[topics.ROBOT_STATE, topics.POLICY_STEP, topics.camera_topic("front")],
            name="timing-test",
        )
        self.states: list[RobotState] = []
        self.steps: list[PolicyStep] = []
        self.frames: list[tuple[int, CameraFrame]] = []
        self.episodes = EpisodeClient(self.bus)

    def pump(self) -> None:
        super().pump()
        for _topic, recv_ns, msg in self.sm.drain():
            if isinstance(msg, RobotState):
                self.states.append(msg)
            elif isinstance(msg, PolicyStep):
                self.steps.append(msg)
            elif isinstance(msg, CameraFrame):
                self.frames.append((recv_ns, msg))

    def status(self) -> RobotStatus | None:
        msg = self.sm[topics.ROBOT_STATUS]
        return msg if isinstance(msg, RobotStatus) else None


def test_a_slow_policy_never_delays_the_driver_whose_watchdog_holds_between_steps(
    slow_checkpoint, tmp_path, zenoh_loopback, prefix
):
    # The mapper stops sending as soon as the policy's reading is old (50 ms), and the
    # driver's command is valid 100 ms: between two steps (200 ms or more apart) nobody
    # commands the arm, and the driver's watchdog is what holds it.
    rig = TimedRig(
        tmp_path,
        zenoh_loopback,
        prefix,
        ["sim_robot", "mapper", "policy"],
        **{
            "policy.policy.path": slow_checkpoint,
            "mapper.policy_timeout_s": 0.05,
            "sim_robot.command_timeout_s": 0.1,
        },
    )
    try:
        rig.wait_until("5 policy steps", lambda: len(rig.steps) >= 5, 240)
        first = rig.status()
        states_from, steps_from = len(rig.states), len(rig.steps)
        rig.wait_until("10 more policy steps", lambda: len(rig.steps) >= steps_from + 10, 120)
        last = rig.status()
    finally:
        log = rig.close()
    steps = rig.steps[steps_from:]
    inference = np.median([s.inference_ms for s in steps])
    assert inference >= 200, f"inference {inference:.0f} ms: not a slow policy here"
    # All the while, the driver published a state every tick: consecutive sequence
    # numbers, none more than two periods after the one before.
    states = rig.states[states_from:]
    seqs = np.array([s.seq for s in states])
    assert np.array_equal(seqs, np.arange(seqs[0], seqs[0] + len(seqs))), log[-2000:]
    gaps = np.diff([s.stamp_ns for s in states]) / 1e9
    assert gaps.max() < 2 / 30, f"a {gaps.max() * 1000:.0f} ms gap in robot/state"
    assert len(states) >= 0.9 * 30 * (states[-1].stamp_ns - states[0].stamp_ns) / 1e9
    # And its watchdog held the arm between the policy's actions, as robot/status counts.
    held = last.limit_hits.get("watchdog", 0) - first.limit_hits.get("watchdog", 0)
    assert held >= 5, f"the watchdog held {held} times in {len(steps)} steps"


@pytest.fixture(scope="module")
def image_checkpoint(scripted_episodes, tmp_path_factory) -> Path:
    """A tiny ACT on the front camera alone at 96x72, inferring at every tick (so each
    step's action comes from the observation it reports the ages of)."""
    root = tmp_path_factory.mktemp("images")
    dataset = root / "dataset"
    export = cli(
        "export", "lerobot", str(scripted_episodes.data), "--out", str(dataset),
        "--repo-id", "test/images", "--cameras", "front", "--image-size", "96x72",
    )  # fmt: skip
    assert export.returncode == 0, export.stderr[-3000:]
    out = root / "train"
    args = ["--steps", "3", "--n-action-steps", "1", "--set", "batch_size=4"]  # every tick
    train = cli("train", str(dataset), "--out", str(out), *args)
    assert train.returncode == 0, train.stdout[-2000:] + train.stderr[-3000:]
    return out / "checkpoints" / "last" / "pretrained_model"


def test_a_camera_that_falls_behind_gives_the_policy_its_newest_frame(
    image_checkpoint, tmp_path, zenoh_loopback, prefix
):
    # 1600x1200 at 30 Hz: more than this machine renders, so the camera falls behind.
    big = [{"name": "front", "width": 1600, "height": 1200, "rate_hz": 30, "jpeg_quality": 90}]
    rig = TimedRig(
        tmp_path,
        zenoh_loopback,
        prefix,
        ["logger", "sim_robot", "camera_front", "mapper", "policy"],
        **{"policy.policy.path": image_checkpoint, "camera_front.cameras": big},
    )
    try:
        rig.wait_until("policy steps", lambda: len(rig.steps) >= 3, 240)
        assert rig.episodes.request("start", task="pick", timeout_s=20).ok
        steps_from = len(rig.steps)
        # Each step infers, beside a renderer that takes a core: 0.1 to 1 s a step here.
        rig.wait_until("15 steps", lambda: len(rig.steps) >= steps_from + 15, 120)
        assert rig.episodes.request("stop", success=False, timeout_s=20).ok
        rig.wait_until("the saved episode", lambda: list(rig.data.glob("episode_*.mcap")), 30)
    finally:
        log = rig.close()
    steps = rig.steps[steps_from:]
    received = np.array([recv for recv, _ in rig.frames])
    stamps = np.array([f.stamp_ns for _, f in rig.frames])
    intervals = np.diff(received) / 1e9
    assert np.median(intervals) > 1.2 / 30, "the camera kept up: not the case under test"
    camera = topics.camera_topic("front")
    for step in steps:
        # The frame it used is one the camera rendered, and no older than the newest the
        # test had received 50 ms before the step began (a queue of old states would be).
        start_ns = step.stamp_ns - step.inference_ms * 1e6
        used = start_ns - step.observation_age_ms[camera] * 1e6
        assert np.abs(stamps - used).min() < 1e6, step
        newest = stamps[received < start_ns - 50e6]
        assert not newest.size or used >= newest.max() - 1e6, step
    ages = np.array([s.observation_age_ms[camera] for s in steps]) / 1000
    # At most a render behind a state at most a render old: never a queue of them.
    bound = 2 * np.percentile(intervals, 99) + 1 / 30
    assert np.percentile(ages, 99) <= bound, (np.percentile(ages, 99), bound)
    (path,) = sorted(rig.data.glob("episode_*.mcap"))
    with EpisodeFile(path) as episode:
        sync = json.loads(episode.episode["sync"])
        flags = json.loads(episode.episode["flag_reasons"])
    assert sync[camera]["skipped"] > 0, (sync[camera], log[-2000:])
    assert any("skipped" in reason for reason in flags), flags
    # Each step's observation ages are in the recording.
    with open(path, "rb") as f:
        recorded = [
            json.loads(m.data)
            for _s, _c, m in make_reader(f).iter_messages(topics=["/policy/step"])
        ]
    assert recorded and all(camera in r["observation_age_ms"] for r in recorded)
