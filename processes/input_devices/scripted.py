"""The scripted operator: deterministic reach, grasp and lift, for demos and CI.

It watches robot/state like a person watching the arm, takes the cube's and the bin's
positions from robot/status after each reset (the sim randomizes the cube), steers the
end effector above the cube, down, closed, up, over the bin and lets go, takes the
scene's success verdict (cube in the bin), and asks for the reset (robot driver), the
start and the stop (logger) itself: one request each, one reply. In trial mode
(`teledemo eval --scripted`) another process resets the scene and starts and stops the
episodes: the operator makes one attempt at each episode start, then holds still.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from teledemo.common.bus import SubMaster
from teledemo.common.episode_client import EpisodeClient, NoAnswer
from teledemo.common.node import Node
from teledemo.common.rate import Ratekeeper
from teledemo.schemas import EpisodeStatus, InputState, RobotState, RobotStatus, topics

AXES = ("x", "y", "z", "roll", "pitch", "yaw")


@dataclasses.dataclass
class ScriptedConfig:
    """The scripted operator: where the cube is, how it moves, how many episodes."""

    episodes: int = 0
    """0 records until the rig is stopped."""
    cube_pos: list[float] = dataclasses.field(default_factory=list)
    """Where the cube is; empty: where robot/status says it is after the reset."""
    place: bool = True
    """Also carry the cube to the bin and let go (the scene then judges success)."""
    hover_height: float = 0.10
    lift_height: float = 0.15
    tolerance_m: float = 0.01
    slow_radius_m: float = 0.04
    phase_timeout_s: float = 4.0
    grasp_dwell_s: float = 0.6
    hold_s: float = 0.3
    """Time spent holding the cube up before stopping: sets the episode's length."""
    pause_s: float = 0.5
    wait_for: list[str] = dataclasses.field(
        default_factory=lambda: [topics.ROBOT_STATE, topics.EPISODE_STATUS]
    )
    wait_timeout_s: float = 60.0
    max_lag_s: float = 0.1
    """Start once every wait_for camera is this close to the robot state's stamp: a
    pipeline still catching up after start-up would miss the episode's first frames."""
    catch_up_timeout_s: float = 20.0
    """A camera still behind this long after every stream is there is on a machine that
    renders slower than its rate: start anyway, with a warning (the episodes' sync reports
    flag a camera below its rate)."""
    trials: bool = False
    """Trial mode, for `teledemo eval --scripted`: one attempt at each episode another
    process starts (after its seeded reset); it never resets, starts or stops one itself."""
    task: str = ""
    """Empty uses rig.task."""
    request_timeout_s: float = 10.0
    """How long a reset, start or stop waits for its reply: a logger or driver that the
    supervisor is restarting answers once it is back (the same request, acted on once)."""


class ScriptedOperator:
    """Closed-loop waypoint follower that moves like a careful human operator."""

    def __init__(self, node: Node, cfg: ScriptedConfig, rate_hz: float):
        self.node = node
        self.cfg = cfg
        self.rk = Ratekeeper(rate_hz)
        self.task = self.cfg.task or node.launch.rig.task
        self.sm = SubMaster(
            node.bus,
            list(dict.fromkeys([*self.cfg.wait_for, topics.ROBOT_STATE, topics.ROBOT_STATUS])),
            queued=[topics.EPISODE_STATUS],
        )
        self.topic = topics.input_topic("scripted")
        self.episodes = EpisodeClient(node.bus)
        self.saved: set[int] = set()
        self.recording: int | None = None
        """The episode the logger is recording, from episode/status; None when idle."""
        self.trial: int | None = None
        """Trial mode: the episode of the attempt under way."""

    def tick(self, axes: dict[str, float]) -> None:
        full = {a: 0.0 for a in AXES} | axes
        self.node.pm.send(self.topic, InputState(device="scripted", axes=full, buttons={}))
        self.node.heartbeat(self.rk, self.sm.invalid_total)
        self.rk.keep_time()
        self.sm.update()
        for _, _, m in self.sm.drain():
            if isinstance(m, EpisodeStatus):
                self.recording = m.episode_index if m.state == "recording" else None
                if m.state == "saved":
                    self.saved.add(m.episode_index)

    def wait_ready(self) -> bool:
        started = time.monotonic()
        deadline = started + self.cfg.wait_timeout_s
        next_report = started + 5.0
        present_since = None  # the catch-up time counts from when every stream is there
        while self.node.running and time.monotonic() < deadline:
            # 1.5 s: the slowest of them, episode/status, comes once a second.
            missing = [t for t in self.cfg.wait_for if not self.sm.fresh(t, 1.5)]
            state = self.sm[topics.ROBOT_STATE]
            if missing or state is None:
                present_since = None
            else:
                present_since = present_since or time.monotonic()
                lags = (
                    (t, (state.stamp_ns - self.sm[t].stamp_ns) / 1e9)
                    for t in self.cfg.wait_for
                    if t.startswith("camera/")
                )
                behind = {t: lag for t, lag in lags if lag > self.cfg.max_lag_s}
                if behind and time.monotonic() - present_since > self.cfg.catch_up_timeout_s:
                    self.node.log.warning(
                        "starting with %s: this machine renders slower than the cameras' "
                        "rate; the episodes' sync reports flag a camera below it",
                        ", ".join(f"{t} {lag * 1000:.0f} ms behind" for t, lag in behind.items()),
                    )
                    return True
                missing = [f"{t} (behind)" for t in behind]
            if not missing:
                return True
            if time.monotonic() > next_report:
                self.node.log.info("waiting for %s", ", ".join(missing))
                next_report += 5.0
            self.tick({"gripper": 0.0})
        if self.node.running:
            self.node.log.error("gave up waiting for %s", ", ".join(missing))
        return False

    def hold(self, seconds: float, gripper: float) -> None:
        end = time.monotonic() + seconds
        while self.going() and time.monotonic() < end:
            self.tick({"gripper": gripper})

    def move_to(self, target: np.ndarray, gripper: float) -> bool:
        end = time.monotonic() + self.cfg.phase_timeout_s
        while self.going() and time.monotonic() < end:
            state = self.sm[topics.ROBOT_STATE]
            if not isinstance(state, RobotState):
                self.tick({"gripper": gripper})
                continue
            error = target - state.ee_pos
            if np.linalg.norm(error) < self.cfg.tolerance_m:
                return True
            axes = np.clip(error / self.cfg.slow_radius_m, -1.0, 1.0)
            self.tick({"x": axes[0], "y": axes[1], "z": axes[2], "gripper": gripper})
        return False

    def wait(self, done, timeout: float) -> bool:
        """Keep the input stream going (the mapper holds the arm still) until done()."""
        end = time.monotonic() + timeout
        while self.node.running and not done():
            if time.monotonic() > end:
                return False
            self.tick({"gripper": 0.0})
        return self.node.running

    def scene(self) -> RobotStatus | None:
        status = self.sm[topics.ROBOT_STATUS]
        return status if isinstance(status, RobotStatus) else None

    def object_pos(self, name: str, fallback: list[float]) -> np.ndarray | None:
        if fallback:
            return np.array(fallback, dtype=float)
        status = self.scene()
        if status is None or name not in status.objects:
            return None
        return np.array(status.objects[name], dtype=float)

    def going(self) -> bool:
        """Whether a motion goes on: not asked to stop, and in trial mode, its episode is
        still being recorded (one stopped at its timeout ends the attempt there)."""
        return self.node.running and (self.trial is None or self.recording == self.trial)

    def stopping(self) -> bool:
        """Asked to stop (SIGTERM): a request still waiting for its reply gives up."""
        return not self.node.running

    def episode(self) -> bool:
        """One reset, start, reach-grasp-lift(-place), stop. False when the start was
        refused or nobody answered it (logged): no more episodes then."""
        timeout = self.cfg.request_timeout_s
        try:
            reset = self.episodes.reset(timeout_s=timeout, give_up=self.stopping)
        except NoAnswer as exc:
            reset = None
            self.node.log.warning("no reset, the scene stays as it is: %s", exc)
        if reset is not None and not reset.ok:
            self.node.log.warning("reset refused (%s): %s", reset.reason, reset.message)
        self.hold(self.cfg.pause_s, 0.0)
        if reset is not None and reset.ok:
            # The cube's new place comes in robot/status, with the seed the reply carries.
            seed = reset.scene_seed
            self.wait(lambda: getattr(self.scene(), "scene_seed", None) == seed, 3.0)
        cube = self.object_pos("cube", self.cfg.cube_pos)
        if cube is None:
            self.node.log.error("no cube position: set input.scripted.cube_pos")
            return False
        try:
            started = self.episodes.request(
                "start", task=self.task, timeout_s=timeout, give_up=self.stopping
            )
        except NoAnswer as exc:
            self.node.log.warning("episode not started: %s", exc)
            return False
        if not started.ok:
            self.node.log.warning("episode not started (%s): %s", started.reason, started.message)
            return False
        success = self.attempt(cube)
        if success is None:
            return False  # stopped mid-episode: the logger closes it as a shutdown
        try:  # refused or not, this demonstration is over: on to the next
            stopped = self.episodes.request(
                "stop", success=success, timeout_s=timeout, give_up=self.stopping
            )
        except NoAnswer as exc:
            self.node.log.warning("episode not stopped: %s", exc)
            return True
        if not stopped.ok:  # a logger restarted mid-episode has lost it (recover keeps it)
            self.node.log.warning("episode not stopped (%s): %s", stopped.reason, stopped.message)
            return True
        self.wait(lambda: stopped.episode_index in self.saved, 5.0)
        self.node.log.info("episode done: success=%s", success)
        return True

    def attempt(self, cube: np.ndarray) -> bool | None:
        """Reach, grasp, lift (and place): whether it succeeded, by the scene's verdict
        when placing; None when it was stopped part-way (or its trial ended)."""
        ok = self.move_to(cube + [0, 0, self.cfg.hover_height], 0.0)
        ok &= self.move_to(cube, 0.0)
        self.hold(self.cfg.grasp_dwell_s, 1.0)
        ok &= self.move_to(cube + [0, 0, self.cfg.lift_height], 1.0)
        self.hold(self.cfg.hold_s, 1.0)
        if not self.going():
            return None
        state = self.sm[topics.ROBOT_STATE]
        # Fingers stopped part-way closed: something (the cube) is between them.
        holding = isinstance(state, RobotState) and 0.2 < state.gripper < 0.9
        success = bool(ok and holding)
        goal = self.object_pos("bin", []) if self.cfg.place else None
        if goal is not None:
            above = goal + [0, 0, self.cfg.lift_height]
            ok &= self.move_to(above, 1.0)
            ok &= self.move_to(goal + [0, 0, 0.07], 1.0)
            self.hold(self.cfg.grasp_dwell_s, 0.0)  # let go
            self.move_to(above, 0.0)
            status = self.scene()
            success = bool(status and status.task_success)  # the scene's verdict
        if not self.going():
            return None
        self.node.log.info("attempt: reached=%s holding=%s success=%s", ok, holding, success)
        return success

    def trial_mode(self) -> None:
        """One attempt per episode that another process starts, from where robot/status
        puts the cube after that process's reset; the arm is held still between them."""
        attempted: set[int] = set()
        while self.node.running:
            index = self.recording
            if index is None or index in attempted:
                self.tick({"gripper": 0.0})
                continue
            attempted.add(index)
            self.trial = index
            self.hold(self.cfg.pause_s, 0.0)
            cube = self.object_pos("cube", self.cfg.cube_pos)
            if cube is None:
                self.node.log.error("no cube position: set input.scripted.cube_pos")
            else:
                self.attempt(cube)
            self.wait(lambda index=index: self.recording != index, math.inf)
            self.trial = None

    def run(self) -> None:
        if self.cfg.trials:
            self.trial_mode()
            return
        if not self.wait_ready():
            return
        done = 0
        while self.node.running and (self.cfg.episodes == 0 or done < self.cfg.episodes):
            if not self.episode():
                break
            done += 1
        while self.node.running:  # keep publishing so the mapper holds the arm still
            self.tick({"gripper": 0.0})
