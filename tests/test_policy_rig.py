"""A trained policy in the rig, for real: the tiny checkpoint trained by lerobot-train in
this session drives the sim arm through the policy device and the mapper's joint-target
mode; an operator takes over and hands back, and the export marks the human ticks; a
checkpoint the rig cannot feed is refused, naming what is missing."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from teledemo.common.episode_client import EpisodeClient
from teledemo.common.episode_file import EpisodeFile
from teledemo.schemas import (
    ControlSource,
    InputState,
    PolicyStep,
    RobotCommand,
    RobotState,
    topics,
)

from .harness import RigUnderTest, cli, cli_argv, policy_rig_file, run_input_process, set_args

pytestmark = [pytest.mark.lerobot, pytest.mark.slow]


def test_a_checkpoint_the_rig_cannot_feed_is_refused_naming_what_is_missing(
    tiny_checkpoint, tmp_path, zenoh_loopback, prefix
):
    wanting = Path(shutil.copytree(tiny_checkpoint, tmp_path / "wanting"))
    features = json.loads((wanting / "teledemo_features.json").read_text())
    env = features["features"]["observation.environment_state"]
    env["names"] = [n.replace("bin.", "lid.") for n in env["names"]]
    features["features"]["observation.images.top"] = {
        "dtype": "video",
        "shape": [72, 96, 3],
        "names": ["height", "width", "channels"],
    }
    (wanting / "teledemo_features.json").write_text(json.dumps(features))
    config = json.loads((wanting / "config.json").read_text())
    config["input_features"]["observation.images.top"] = {"type": "VISUAL", "shape": [3, 72, 96]}
    (wanting / "config.json").write_text(json.dumps(config))
    launch = policy_rig_file(tmp_path / "rig.yaml", ["sim_robot"])
    with_policy = policy_rig_file(tmp_path / "policy.yaml", ["sim_robot", "policy"])  # run below
    on_rig = set_args({"rig.prefix": prefix, "zenoh": zenoh_loopback})
    sim = RigUnderTest(
        [cli_argv("launch", str(launch), *on_rig)], tmp_path / "sim.log", prefix, zenoh_loopback
    )
    sets = on_rig + set_args({"policy.policy.path": wanting, "policy.policy.wait_for_inputs_s": 5})
    try:
        policy = run_input_process(with_policy, sets)
    finally:
        sim.close()
    assert policy.returncode == 2, policy.stderr[-3000:]
    message = policy.stderr
    assert "the rig cannot supply: " in message
    assert "the scene has no lid (its bodies: table, workspace_center, bin, cube" in message
    assert "observation.images.top (no frames on camera/top)" in message
    assert "The rig offers: observation.state (waist, shoulder, elbow" in message
    assert "Traceback" not in message


class PolicyRig(RigUnderTest):
    """The policy rig with the logger, and this test as the operator's keyboard: it
    publishes input/keyboard as a keyboard device would (a scripted operator)."""

    def __init__(self, tmp: Path, zenoh_section: dict, prefix: str, policy: dict):
        self.data = tmp / "data"
        launch = policy_rig_file(tmp / "rig.yaml", ["logger", "sim_robot", "mapper", "policy"])
        sets = set_args({"rig.prefix": prefix, "zenoh": zenoh_section, **policy})
        super().__init__(
            [cli_argv("launch", str(launch), "--data", str(self.data), *sets)],
            tmp / "rig.log",
            prefix,
            zenoh_section,
            watch=[topics.ROBOT_STATE, topics.CONTROL_SOURCE],
            queued=[topics.ROBOT_COMMAND, topics.POLICY_STEP, topics.ROBOT_STATE],
            name="takeover-test",
        )
        self.commands: list[RobotCommand] = []
        self.steps: list[PolicyStep] = []
        self.states: list[RobotState] = []
        self.episodes = EpisodeClient(self.bus)

    def pump(self) -> None:
        super().pump()
        for topic, _recv, msg in self.sm.drain():
            if topic == topics.ROBOT_COMMAND and isinstance(msg, RobotCommand):
                self.commands.append(msg)
            elif topic == topics.POLICY_STEP and isinstance(msg, PolicyStep):
                self.steps.append(msg)
            elif topic == topics.ROBOT_STATE and isinstance(msg, RobotState):
                self.states.append(msg)

    def source(self) -> str | None:
        msg = self.sm[topics.CONTROL_SOURCE]
        return msg.source if isinstance(msg, ControlSource) else None

    def keyboard_for(self, seconds: float, **state) -> None:
        """input/keyboard at 30 Hz for `seconds`, as the keyboard device publishes it."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.pm.send("input/keyboard", InputState(device="keyboard", **state))
            self.pump_for(1 / 30)


def recorded_sources(path: Path) -> tuple[np.ndarray, list[str]]:
    """The recorded control source of each /control/source message, read here."""
    rows = []
    with open(path, "rb") as f:
        for _s, _c, message in make_reader(f).iter_messages(topics=["/control/source"]):
            rows.append((message.publish_time, json.loads(message.data)["source"]))
    rows.sort()
    return np.array([t for t, _ in rows]), [s for _, s in rows]


def test_a_policy_drives_the_arm_the_operator_takes_over_and_the_export_marks_it(
    tiny_checkpoint, tmp_path, zenoh_loopback, prefix
):
    rig = PolicyRig(tmp_path, zenoh_loopback, prefix, {"policy.policy.path": tiny_checkpoint})
    try:
        rig.wait_until("the policy in control", lambda: rig.source() == "policy", 120)
        assert rig.episodes.request("start", task="pick", timeout_s=20).ok
        rig.wait_until("30 joint-target commands", lambda: len(rig.commands) >= 30, 30)
        first = rig.states[0].joint_pos.copy()
        rig.pump_for(1.0)
        driven = list(rig.commands)
        moved = np.abs(rig.states[-1].joint_pos - first).max()
        rig.keyboard_for(1.0, axes={"z": 1.0})  # R held: the hand goes up, the human has it
        assert rig.source() == "human"
        rig.keyboard_for(0.3, axes={})  # let go: no handback_s, so still the human's
        assert rig.source() == "human"
        handback_at = len(rig.commands)
        rig.keyboard_for(0.1, axes={}, buttons={"control_handback": True})
        rig.keyboard_for(1.0, axes={})
        assert rig.source() == "policy"
        assert rig.episodes.request("stop", success=True, timeout_s=20).ok
        rig.wait_until("the saved episode", lambda: list(rig.data.glob("episode_*.mcap")), 30)
    finally:
        log = rig.close()
    # The policy drives the arm: its targets change and the arm moves.
    targets = np.array([c.joint_target for c in driven])
    assert {c.mode for c in driven} == {"joint_target"} and {c.src for c in driven} == {"mapper"}
    assert np.ptp(targets, axis=0).max() > 1e-4
    assert moved > 0.005, f"the arm moved {moved:.4f} rad\n{log[-2000:]}"
    assert len(rig.steps) >= 30 and all(s.inference_ms > 0 for s in rig.steps)
    for step in rig.steps:  # each step says how old its inputs were
        assert set(step.observation_age_ms) == {topics.ROBOT_STATE, topics.SCENE_FRAMES}
        assert all(0 <= age < 1000 for age in step.observation_age_ms.values()), step
        assert step.action.shape == (7,)
    (path,) = sorted(rig.data.glob("episode_*.mcap"))
    stamps, sources = recorded_sources(path)
    switches = [sources[0]] + [b for a, b in zip(sources, sources[1:], strict=False) if a != b]
    assert switches == ["policy", "human", "policy"], log[-2000:]
    human_at = stamps[np.array(sources) == "human"]
    corrected = [s for s in rig.steps if human_at[0] + 1e8 < s.stamp_ns < human_at[-1] - 1e8]
    assert not corrected, "the policy stepped while the operator was in control"
    # At the handback the target starts where the arm is, and its gap to the policy's
    # action (the step of that command) closes at engage_speed: no jump.
    after = [c for c in rig.commands[handback_at:] if c.mode == "joint_target"][:45]
    before = [s for s in rig.states if s.stamp_ns <= after[0].stamp_ns][-1]
    assert np.abs(after[0].joint_target - before.joint_pos).max() < 0.05
    actions = {step.stamp_ns: step.action[:6] for step in rig.steps}
    gaps = np.array([c.joint_target - actions[c.input_stamp_ns] for c in after])
    assert np.abs(np.diff(gaps, axis=0)).max() <= 0.5 / 30 + 1e-6
    out = tmp_path / "dataset"
    run = cli(
        "export",
        "lerobot",
        str(rig.data),
        "--out",
        str(out),
        "--repo-id",
        "test/dagger",
        "--environment-state",
        "--no-images",
    )
    assert run.returncode == 0, run.stderr[-3000:]
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("test/dagger", root=out)
    assert ds.meta.features["intervention"]["dtype"] == "bool"
    (record,) = [json.loads(line) for line in (out / "meta/teledemo_episodes.jsonl").open()]
    flags = np.array([bool(ds[i]["intervention"]) for i in range(len(ds))])
    ticks = record["first_tick_ns"] + np.arange(len(ds)) * 1e9 / ds.meta.fps
    human = np.array(sources)[np.clip(np.searchsorted(stamps, ticks, "right") - 1, 0, None)]
    assert np.array_equal(flags, human == "human")  # True on exactly the human ticks
    assert 20 < flags.sum() < len(flags) - 20  # about 1.3 s of 3.4 s
    assert record["interventions"] == 1 and 0 < record["human_share"] < 1
    assert record["policy"]["checkpoint"] == str(tiny_checkpoint.resolve())
    assert len(record["policy"]["weights_sha256"]) == 64


def recorded_verdict(path: Path) -> bool | None:
    """The scene's success as the episode's last recorded robot/status has it."""
    last = None
    with open(path, "rb") as f:
        for _s, _c, message in make_reader(f).iter_messages(topics=["/robot/status"]):
            last = json.loads(message.data)
    return None if last is None else last.get("task_success")


def test_eval_runs_seeded_trials_of_the_policy_and_the_scripted_operator(
    tiny_checkpoint, tmp_path, zenoh_loopback, prefix
):
    out = tmp_path / "eval"
    sets = set_args({"rig.prefix": prefix, "zenoh": zenoh_loopback})
    trials = ["--trials", "2", "--seed", "1000", "--timeout", "12", "--scripted", "--record"]
    run = cli("eval", str(tiny_checkpoint), *trials, "--json", "--out", str(out), *sets)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    report = json.loads(run.stdout.strip().splitlines()[-1])
    rows = {row["operator"]: row for row in report["rows"]}
    assert set(rows) == {"policy", "scripted"}
    for name, row in rows.items():
        trials = row["per_trial"]
        assert [t["seed"] for t in trials] == [1000, 1001] and row["error"] == ""
        assert row["ticks"] > 0.7 * 30 * sum(t["duration_s"] for t in trials)
        sheet = cv2.imread(row["contact_sheet"])
        assert sheet is not None and sheet.shape[1] == 2 * 256, row["contact_sheet"]
        for trial in trials:  # each trial is its episode: the seed's scene, the verdict
            with EpisodeFile(trial["episode"]) as episode:
                meta = episode.episode
            assert meta["scene_seed"] == str(trial["seed"]), name
            assert meta["success"] == ("true" if trial["success"] else "false"), name
            # The verdict is the scene's: its last recorded robot/status says so.
            assert recorded_verdict(Path(trial["episode"])) == trial["success"], name
            if trial["success"]:
                assert 0 < trial["time_to_success_s"] < trial["duration_s"] <= 12.5
            else:
                assert trial["duration_s"] >= 12
    # The policy's observation ages were recorded by its device at each step.
    ages = rows["policy"]["observation_age_ms"]
    assert set(ages) == {topics.ROBOT_STATE, topics.SCENE_FRAMES}
    assert all(0 <= a["p50"] <= a["p99"] < 1000 for a in ages.values())
    assert rows["scripted"]["observation_age_ms"] == {}
    # The scripted operator is the ceiling: with 12 s a trial, it places the cube.
    assert rows["scripted"]["successes"] >= 1, run.stderr[-3000:]
    assert "policy / scripted success rate:" in run.stderr
    assert json.loads((out / "report.json").read_text()) == report
