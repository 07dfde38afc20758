"""A trained LeRobot policy as an input device (`input.device: policy`).

It loads a checkpoint with LeRobot's own API (common/lerobot_policy.py) and, at the
dataset's fps, builds the observation from the newest robot state, scene poses and camera
frames on the bus, exactly as the export built the dataset (common/policy_features.py: the
same names, order and resize, images uint8 HWC), and runs one policy step. Its action (the
dataset's action names: joint targets and the gripper) goes out as the device's `joints`,
which the mapper's joint-target mode follows with its safe engage, like a leader arm's.

A checkpoint whose features the rig cannot supply is refused before the first step, naming
the missing features and what the rig offers. Inference runs in this process only: while
a step is slow the mapper holds the last action for its `policy_timeout_s`, then stops
sending, and the driver's watchdog holds. Each step's observation ages and inference
time go out on `policy/step`. The policy is reset (its queued actions dropped) at each
episode start, and when control comes back to it (control/source); it takes no step
while paused or while the operator is in control.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from teledemo.common import lerobot_policy, policy_features, policy_server
from teledemo.common.bus import Bus, SubMaster
from teledemo.schemas import (
    CameraFrame,
    ControlSource,
    EpisodeStatus,
    InputState,
    PolicyStep,
    RobotState,
    SceneFrames,
    topics,
)

DEVICE = "policy"
log = logging.getLogger(__name__)

BASE_FIELDS = ("base_x", "base_y", "base_yaw", "base_v", "base_w")
EE_POSE = "observation.ee_pose"


@dataclasses.dataclass
class PolicyConfig:
    """A trained policy: its checkpoint and how it runs."""

    path: str = ""
    """A LeRobot checkpoint folder (`.../checkpoints/last/pretrained_model`), trained on a
    teledemo export under this LeRobot version."""
    server: str = ""
    """Instead of `path`: a deployment on a LeRobot policy server (`teledemo serve`,
    LeRobot 0.7 and newer), which runs the policy; the rig sends it observations."""
    endpoint: str = "tcp/127.0.0.1:7450"
    """The policy server's Zenoh endpoint, with `server`."""
    torch_device: str = "cpu"
    """Where inference runs (cpu, cuda, mps)."""
    task: str = ""
    """The task text given to language-conditioned policies ("": the rig's task)."""
    wait_for_inputs_s: float = 20.0
    """How long to wait at start for every stream the policy takes before giving up; with
    `server`, also for each answer from the server (its session is held past the server's
    idle timeout, 10 s by default, for a client that left)."""
    max_input_age_s: float = 0.5
    """A stream older than this is not acted on: no step, the mapper and driver hold."""

    def __post_init__(self) -> None:
        if self.path and self.server:
            raise ValueError("path and server: name one, the checkpoint or its policy server")
        for key in ("wait_for_inputs_s", "max_input_age_s"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{key} must be a positive number, got {value}")


class RigMismatch(Exception):
    """The checkpoint takes features this rig cannot supply."""


class ObservationBuilder:
    """Builds a checkpoint's observation from the rig's newest messages, without the bus.
    `check()` says which features the rig cannot supply; `build()` makes one."""

    def __init__(self, checkpoint: lerobot_policy.Checkpoint):
        self.ckpt = checkpoint
        self.cameras = {
            key.removeprefix(policy_features.IMAGES): key
            for key in checkpoint.inputs
            if key.startswith(policy_features.IMAGES)
        }
        self._env_rows: list[int] = []
        self._env_names: list[str] = []

    @property
    def topics(self) -> list[str]:
        """The bus topics the observation is made of."""
        wanted = [topics.ROBOT_STATE]
        if policy_features.ENVIRONMENT_STATE in self.ckpt.inputs:
            wanted.append(topics.SCENE_FRAMES)
        return wanted + [topics.camera_topic(c) for c in self.cameras]

    def offers(self, robot: RobotState, scene: SceneFrames | None, frames: dict) -> list[str]:
        """What the rig can supply, as a person reads it."""
        state = [*robot.joint_names]
        if "gripper" not in state:
            state.append("gripper")
        if len(robot.base_pose):
            state += BASE_FIELDS
        out = [f"observation.state ({', '.join(state)})"]
        if len(robot.ee_pos):
            out.append(f"{EE_POSE} (x y z qw qx qy qz)")
        if scene is not None:
            out.append(f"observation.environment_state (poses of {', '.join(scene.names)})")
        out += [f"observation.images.{c} ({f.width}x{f.height})" for c, f in sorted(frames.items())]
        return out

    def check(
        self, robot: RobotState, scene: SceneFrames | None, frames: dict[str, CameraFrame]
    ) -> None:
        """RigMismatch naming every feature the checkpoint takes that the rig lacks."""
        missing = []
        for key in self.ckpt.inputs:
            names = self.ckpt.names(key)
            if key == policy_features.STATE:
                absent = [n for n in names if self._state_value(robot, n) is None]
                if absent:
                    missing.append(f"{key} names {', '.join(absent)}")
            elif key == EE_POSE:
                if not len(robot.ee_pos):
                    missing.append(key)
            elif key == policy_features.ENVIRONMENT_STATE:
                if scene is None:
                    missing.append(f"{key} (no scene poses on {topics.SCENE_FRAMES})")
                    continue
                try:
                    bodies = policy_features.bodies_of(names)
                    self._env_rows = policy_features.body_rows(scene.names, bodies, key)
                    self._env_names = list(scene.names)
                except ValueError as exc:
                    missing.append(str(exc))
            elif key.startswith(policy_features.IMAGES):
                camera = key.removeprefix(policy_features.IMAGES)
                if camera not in frames:
                    missing.append(f"{key} (no frames on {topics.camera_topic(camera)})")
            else:
                missing.append(f"{key} (teledemo does not build it)")
        action = self.ckpt.names(policy_features.ACTION)
        if not action:
            missing.append("the action's names (the dataset names none)")
        elif absent := [j for j in robot.joint_names if j not in action]:
            missing.append(
                f"joint targets for {', '.join(absent)} (its action is {', '.join(action)}: "
                "train on an export with --action joint-target)"
            )
        if missing:
            raise RigMismatch(
                f"{self.ckpt.path}: the rig cannot supply: {'; '.join(missing)}. "
                f"The rig offers: {'; '.join(self.offers(robot, scene, frames))}"
            )

    @staticmethod
    def _state_value(robot: RobotState, name: str) -> float | None:
        if name in robot.joint_names:
            return float(robot.joint_pos[robot.joint_names.index(name)])
        if name == "gripper":
            return float(robot.gripper)
        if name in BASE_FIELDS and len(robot.base_pose) == 3:
            values = [*robot.base_pose, *(list(robot.base_velocity) or [0.0, 0.0])]
            return float(values[BASE_FIELDS.index(name)])
        return None

    def build(
        self, robot: RobotState, scene: SceneFrames | None, frames: dict[str, CameraFrame]
    ) -> dict[str, np.ndarray]:
        """The observation, keyed and shaped as the checkpoint's features."""
        obs: dict[str, np.ndarray] = {}
        for key in self.ckpt.inputs:
            if key == policy_features.STATE:
                values = [self._state_value(robot, n) for n in self.ckpt.names(key)]
                if None in values:
                    raise ValueError(f"the robot state no longer has {key}'s names")
                obs[key] = np.array(values, dtype=np.float32)
            elif key == EE_POSE:
                obs[key] = np.hstack([robot.ee_pos, robot.ee_quat]).astype(np.float32)
            elif key == policy_features.ENVIRONMENT_STATE:
                if scene is None:
                    raise ValueError(f"no scene poses on {topics.SCENE_FRAMES}")
                if scene.names != self._env_names:  # the scene changed its bodies
                    bodies = policy_features.bodies_of(self.ckpt.names(key))
                    self._env_rows = policy_features.body_rows(scene.names, bodies, key)
                    self._env_names = list(scene.names)
                obs[key] = policy_features.environment_state(scene.poses, self._env_rows)
            else:
                height, width = self.ckpt.features[key]["shape"][:2]
                camera = key.removeprefix(policy_features.IMAGES)
                obs[key] = policy_features.resize_rgb(decode_rgb(frames[camera]), (width, height))
        return obs

    def action_joints(self, action: np.ndarray) -> dict[str, float]:
        """The action vector as {name: value}, the dataset's action names."""
        names = self.ckpt.names(policy_features.ACTION)
        return {n: float(v) for n, v in zip(names, action, strict=True)}


def decode_rgb(frame: CameraFrame) -> np.ndarray:
    """A camera frame's JPEG as HxWx3 uint8 RGB, decoded as the export decodes it."""
    image = policy_features.jpeg_to_rgb(frame.jpeg)
    if image is None:
        raise ValueError(f"camera {frame.camera}: frame {frame.frame_index} is not a JPEG")
    return image


class PolicyDevice:
    """The input process's `policy` device: one policy step per tick at the checkpoint's
    fps, in wait(); read() returns the last action as joints."""

    def __init__(
        self,
        cfg: PolicyConfig,
        bus: Bus,
        task: str,
        publish_step: Callable[[PolicyStep], object],
    ) -> None:
        if not cfg.path and not cfg.server:
            raise lerobot_policy.PolicyError(
                "policy.path is empty: name a LeRobot checkpoint folder "
                "(--set <process>.policy.path=.../checkpoints/last/pretrained_model), "
                "or a policy server's deployment (policy.server)"
            )
        self.cfg = cfg
        self.quit = False
        self.task = cfg.task or task
        self.publish_step = publish_step
        remote: policy_server.RemotePolicy | None = None
        if cfg.server:  # its contract (the features' names) comes from the server
            remote = policy_server.RemotePolicy(cfg.server, cfg.endpoint, cfg.wait_for_inputs_s)
            self.ckpt = remote.checkpoint
        else:
            self.ckpt = lerobot_policy.read_checkpoint(Path(cfg.path))
        self.builder = ObservationBuilder(self.ckpt)
        self.sm = SubMaster(
            bus, self.builder.topics, queued=[topics.EPISODE_STATUS, topics.CONTROL_SOURCE]
        )
        self._source = "policy"
        self.period = 1.0 / self.ckpt.fps
        self.next_tick = time.monotonic()
        self.state = InputState(device=DEVICE, connected=False)
        self.steps = 0
        self.resets = 0
        self.dropped = 0
        """Steps not taken: an input it could not use (logged once per reason)."""
        self.last_error = ""
        self._recording: int | None = None
        try:
            self.wait_for_inputs()  # a rig that cannot feed the policy: refused before loading
        except RigMismatch:
            if remote is not None:
                remote.close()  # the server's one session, free for the next client
            raise
        self.policy = remote or lerobot_policy.Policy(self.ckpt, cfg.torch_device)
        self.reset()

    def inputs(self) -> tuple[RobotState | None, SceneFrames | None, dict[str, CameraFrame]]:
        robot = self.sm[topics.ROBOT_STATE]
        scene = self.sm[topics.SCENE_FRAMES]
        frames = {c: self.sm[topics.camera_topic(c)] for c in self.builder.cameras}
        return (
            robot if isinstance(robot, RobotState) else None,
            scene if isinstance(scene, SceneFrames) else None,
            {c: f for c, f in frames.items() if isinstance(f, CameraFrame)},
        )

    def wait_for_inputs(self) -> None:
        """Wait for a first message on every topic, then check the checkpoint's features
        against them: RigMismatch if the rig cannot supply one."""
        deadline = time.monotonic() + self.cfg.wait_for_inputs_s
        while True:
            self.sm.update(timeout=0.1)
            robot, scene, frames = self.inputs()
            waiting = [t for t in self.builder.topics if self.sm[t] is None]
            if robot is not None and (not waiting or time.monotonic() > deadline):
                self.builder.check(robot, scene, frames)
                return
            if time.monotonic() > deadline:
                raise RigMismatch(
                    f"{self.ckpt.path}: no message in {self.cfg.wait_for_inputs_s:g} s on "
                    f"{', '.join(waiting)}, which the policy takes"
                )

    def reset(self) -> None:
        """A new episode, or a handback: the queued actions are dropped."""
        self.policy.reset()
        self.resets += 1

    def _resets(self) -> None:
        """Reset at each episode start, and when control comes back to the policy (its
        queued chunk was planned from before the operator's correction)."""
        for _topic, _recv, msg in self.sm.drain():
            if isinstance(msg, ControlSource):
                if msg.source == "policy" and self._source != "policy":
                    self.reset()
                self._source = msg.source
            elif isinstance(msg, EpisodeStatus) and msg.state == "recording":
                if msg.episode_index != self._recording:
                    self._recording = msg.episode_index
                    self.reset()
            elif isinstance(msg, EpisodeStatus):
                self._recording = None

    def wait(self, timeout: float) -> bool:
        """Sleep to the next tick (or `timeout`), then run one step: True at each tick (its
        state is new: an action, or not connected), False if the timeout came first."""
        now = time.monotonic()
        if now < self.next_tick:
            self.sm.update(timeout=min(timeout, self.next_tick - now))
            if time.monotonic() < self.next_tick:
                return False
        self.next_tick = max(self.next_tick + self.period, time.monotonic())
        self.sm.update()
        self._resets()
        return self.step()

    def step(self) -> bool:
        if self._source != "policy":  # paused or corrected: its output would not be applied
            self.state = InputState(device=DEVICE, connected=False)  # nothing stale to engage on
            return True
        robot, scene, frames = self.inputs()
        stale = [t for t in self.builder.topics if not self.sm.fresh(t, self.cfg.max_input_age_s)]
        if robot is None or stale:
            self.state = InputState(device=DEVICE, connected=False)
            return True
        start_ns = time.time_ns()
        try:
            obs = self.builder.build(robot, scene, frames)
            action = self.policy.act(obs, self.task)
            joints = self.builder.action_joints(action)
        except (ValueError, IndexError, KeyError) as exc:  # an unreadable frame, a changed rig
            self.dropped += 1
            if str(exc) != self.last_error:
                log.warning("policy step dropped (%d so far): %s", self.dropped, exc)
                self.last_error = str(exc)
            self.state = InputState(device=DEVICE, connected=False)  # the mapper holds
            return True
        done_ns = time.time_ns()
        self.state = InputState(device=DEVICE, joints=joints, stamp_ns=done_ns)
        used = {topics.ROBOT_STATE: robot.stamp_ns}
        if scene is not None:
            used[topics.SCENE_FRAMES] = scene.stamp_ns
        used.update({topics.camera_topic(c): f.stamp_ns for c, f in frames.items()})
        self.publish_step(PolicyStep(
            stamp_ns=done_ns,
            step=self.steps,
            inference_ms=(done_ns - start_ns) / 1e6,
            observation_age_ms={t: (start_ns - s) / 1e6 for t, s in used.items()},
            action=np.asarray(action, dtype=np.float64),
            checkpoint=self.policy.where,
            weights_sha256=self.policy.identity,
        ))  # fmt: skip
        self.steps += 1
        return True

    def read(self) -> InputState:
        return self.state

    def close(self) -> None:
        self.sm.close()
        self.policy.close()  # a policy server's one session, free for the next client
