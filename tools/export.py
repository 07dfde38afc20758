"""teledemo export lerobot: turn recorded MCAP episodes into a LeRobot dataset.

Each episode is resampled onto the dataset's fps grid (tools/lib/resample.py): at each tick the
frame each camera really captured nearest to it, the robot state interpolated at it, and
the command in force at it. The dataset is built in a staging folder next to --out and
swapped in atomically when it is complete, so an interrupted export (Ctrl-C, SIGKILL)
leaves the previous dataset as it was. Exporting into an existing dataset appends only
the episodes it does not have yet (matched by episode index and start time), after
checking that fps and features match.

Features:
- observation.images.<camera>: video of the source frames (decoded from the MCAP JPEGs);
- observation.state: joint positions and gripper (mobile bases: base x, y, yaw, v, w),
  named after the robot's joints;
- observation.ee_pose: end-effector [x, y, z, qw, qx, qy, qz] (arms);
- action: the command in the robot's action space, named. Cartesian rigs: the joint target
  the driver servoed to (`--action joint-target`, the default), the end-effector move per
  dataset frame and gripper (`--action delta`), or the end-effector velocity and gripper
  (`--action ee-velocity`).
A robot LeRobot knows (the episode's robot_type is a LeRobot type, e.g. so101_follower)
gets the features lerobot-record would write for it instead: observation.state and action
exactly as LeRobot declares them (`hw_to_dataset_features` of the robot's
observation_features and action_features: for the SO-101, float32 (6,) named
shoulder_pan.pos ... gripper.pos), the state being the joint positions the driver read and
the action the goal it wrote (RobotState.joint_target), so a policy sees the same columns
in either dataset; no ee_pose.
Recordings of both command forms are read: velocities (RobotCommand v3, message set 4 and
later) and per-control-tick deltas (ee_delta, joint_delta: message set 3 and before), which
are turned into velocities with the recording's control rate (one robot state per tick), so
an action means the same whichever rig recorded it. `--action delta` is velocity x 1 / fps.
The task comes from each episode's metadata; the success label, the source MCAP file and
the resampling figures of every episode are in meta/teledemo_episodes.jsonl.

Stamps taken on another machine are put on the launcher's clock with the offsets its
agent measured and the logger recorded (clock/offset/<machine>; each channel's metadata
names its machine), when the episode has any (`--clock-correct`, the default then;
`--no-clock-correct` keeps the stamps as recorded). What was corrected, by how much, is
printed and kept in the sidecar.

A recovered episode exports like any other: each camera's size is read from its frames. An
episode that cannot be exported (unreadable, no metadata, truncated, no state, commands
or frames) is skipped, and the summary names it and why; with --strict it fails the
export instead, leaving --out as it was.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import copy
import ctypes
import dataclasses
import functools
import gc
import json
import os
import re
import shutil
import signal
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from teledemo.common import episode_file, lerobot_adapter
from teledemo.common.clock import ClockTrack, tracks_from_recorded
from teledemo.common.config import ConfigError
from teledemo.common.episode_file import EpisodeFile, EpisodeFileError, Frame, camera_name
from teledemo.common.sync import nearest
from teledemo.schemas import topics
from teledemo.schemas.recorded import mcap_topic
from teledemo.tools.lib import resample

SIDECAR = Path("meta") / "teledemo_episodes.jsonl"
STATE_TOPIC = mcap_topic(topics.ROBOT_STATE)
COMMAND_TOPIC = mcap_topic(topics.ROBOT_COMMAND)
ARM_ACTION_KINDS = ("joint-target", "delta", "ee-velocity")
CARTESIAN_MODES = ("ee_velocity", "ee_delta")  # ee_delta: per-tick, message set 3 and before


def robot_features(robot_type: str) -> dict | None:
    """What LeRobot declares as `observation.state` and `action` for `robot_type`, the
    features lerobot-record writes (`hw_to_dataset_features` of the robot's
    observation_features and action_features, cameras left out: ours are teledemo's), or
    None if LeRobot has no robot of that name. The robot is built without a port being
    opened, with a calibration folder of its own so nothing is written elsewhere."""
    from teledemo.processes.drivers import lerobot_devices

    where = f"robot_type {robot_type}"
    try:
        cls = lerobot_devices.config_class("robot", robot_type, where)
    except ConfigError:
        return None  # not a LeRobot robot: teledemo's own features
    fields = {f.name for f in dataclasses.fields(cls)}
    with tempfile.TemporaryDirectory(prefix="teledemo-export-") as calibration_dir:
        options = {"id": "teledemo_export", "calibration_dir": calibration_dir}
        if "port" in fields:
            options["port"] = ""  # building the robot opens nothing
        try:
            config = lerobot_devices.lerobot_config("robot", robot_type, options, where)
            robot = lerobot_devices.make_device("robot", robot_type, config, where)
        except ConfigError as exc:
            raise ValueError(
                f"LeRobot's {robot_type} cannot be built to read its features: {exc}"
            ) from exc
        cameras = set(getattr(robot.config, "cameras", {}) or {})
        observation = {k: v for k, v in robot.observation_features.items() if k not in cameras}
        to_features = lerobot_adapter.hw_to_dataset_features()
        return {
            **to_features(observation, "observation"),
            **to_features(robot.action_features, "action"),
        }


class ExportError(Exception):
    pass


class BadEpisode(ExportError):
    """One episode cannot be exported (unreadable, no metadata, truncated, no data): it is
    skipped with this reason, unless --strict."""


@dataclasses.dataclass
class Source:
    """One recorded episode and what its metadata says."""

    path: Path
    meta: dict[str, str]

    @property
    def key(self) -> str:
        """Identity across relabels and re-exports: index plus start time."""
        return f"{self.meta.get('index', '?')}@{self.meta.get('start_time_ns', '?')}"

    @property
    def success(self) -> bool | None:
        return {"true": True, "false": False}.get(self.meta.get("success", ""))

    @property
    def flag_reasons(self) -> list[str]:
        if self.meta.get("flagged") != "true":
            return []
        try:
            return list(json.loads(self.meta.get("flag_reasons", "[]")))
        except json.JSONDecodeError:
            return ["flagged"]


def parse_selection(text: str) -> set[int]:
    """'0-3,7' -> {0, 1, 2, 3, 7}."""
    out: set[int] = set()
    for part in filter(None, (p.strip() for p in text.split(","))):
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m:
            raise ExportError(f"--episodes: {part!r} is not N or N-M")
        lo, hi = int(m.group(1)), int(m.group(2) or m.group(1))
        out.update(range(lo, hi + 1))
    return out


def read_metadata(path: Path) -> dict[str, str]:
    try:
        with EpisodeFile(path) as ep:
            return ep.require_episode()
    except EpisodeFileError as exc:
        raise BadEpisode(str(exc)) from exc


@dataclasses.dataclass
class Camera:
    name: str
    topic: str
    width: int
    height: int
    stamps: np.ndarray  # capture stamps as recorded, sorted
    times: np.ndarray
    """The same on the launcher's clock (the stamps, uncorrected)."""


@dataclasses.dataclass
class Streams:
    """Everything but the pixels of one episode, in capture-stamp order."""

    joint_names: list[str]
    joint_units: list[str]
    state_t: np.ndarray
    state: dict[str, np.ndarray]
    command_t: np.ndarray
    command: dict[str, np.ndarray]
    mode: str
    cameras: list[Camera]
    corrections: dict[str, dict] = dataclasses.field(default_factory=dict)
    """Machine -> the offset its stamps were corrected by (median, ms), its uncertainty
    and the topics."""
    recorded_offsets: dict[str, float] = dataclasses.field(default_factory=dict)
    """Machine -> its median recorded offset (ms), corrected or not."""


class Clocks:
    """Puts each topic's stamps on the launcher's clock, by its machine's recorded offsets;
    `enabled` False leaves them as they are. Notes what it corrected."""

    def __init__(self, machines: dict[str, str], tracks: dict[str, ClockTrack], enabled: bool):
        self.machines = machines
        self.tracks = tracks
        self.enabled = enabled
        self.corrections: dict[str, dict] = {}

    def times(self, topic: str, stamps: np.ndarray) -> np.ndarray:
        machine = self.machines.get(topic, "")
        track = self.tracks.get(machine)
        if not self.enabled or track is None or not len(stamps):
            return stamps
        offsets = track.offsets_at(stamps)
        note = self.corrections.setdefault(machine, {
            "offset_ms": round(float(np.median(offsets)) / 1e6, 3),
            "uncertainty_ms": round(float(np.median(track.uncertainties_ns)) / 1e6, 3),
            "reference": track.reference, "topics": [],
        })  # fmt: skip
        note["topics"].append(topic)
        return stamps - offsets

    def recorded(self) -> dict[str, float]:
        return {m: round(float(np.median(t.offsets_ns)) / 1e6, 3) for m, t in self.tracks.items()}


def read_streams(path: Path, clock_correct: bool | None = None) -> Streams:
    """One pass over the file for state, commands, frame stamps and clock offsets; each
    camera's size comes from its frames. clock_correct None: correct if offsets were
    recorded."""
    states: list[tuple[int, dict]] = []
    commands: list[tuple[int, dict]] = []
    cams: dict[str, list[int]] = {}
    offsets: list[dict] = []
    try:
        with EpisodeFile(path) as ep:
            sizes = ep.camera_sizes()
            clock_topics = ep.clock_topics
            wanted = [STATE_TOPIC, COMMAND_TOPIC, *ep.camera_topics, *clock_topics]
            for _schema, channel, message in ep.messages(wanted):
                if channel.topic == STATE_TOPIC:
                    states.append((message.publish_time, json.loads(message.data)))
                elif channel.topic == COMMAND_TOPIC:
                    commands.append((message.publish_time, json.loads(message.data)))
                elif channel.topic in clock_topics:
                    offsets.append(json.loads(message.data))
                else:
                    cams.setdefault(channel.topic, []).append(message.publish_time)
            machines = ep.machines()
    except (EpisodeFileError, ValueError) as exc:
        raise BadEpisode(str(exc)) from exc
    if not states:
        raise BadEpisode(f"{path}: no {STATE_TOPIC} messages")
    if not commands:
        raise BadEpisode(f"{path}: no {COMMAND_TOPIC} messages")
    if not cams:
        raise BadEpisode(f"{path}: no camera frames")
    try:
        tracks = tracks_from_recorded(offsets)
    except KeyError as exc:
        raise BadEpisode(f"{path}: a clock offset without {exc}") from exc
    clocks = Clocks(machines, tracks, clock_correct is not False)
    states.sort(key=lambda r: r[0])
    commands.sort(key=lambda r: r[0])
    cameras = []
    for topic in sorted(cams):
        name = camera_name(topic)
        width, height = sizes[name]
        stamps = np.sort(np.array(cams[topic], dtype=np.int64))
        cameras.append(Camera(name, topic, width, height, stamps, clocks.times(topic, stamps)))

    def column(rows: list[tuple[int, dict]], key: str, default: list | float) -> np.ndarray:
        values = [r[1].get(key, default) for r in rows]
        values = [default if v is None else v for v in values]
        return np.array(values, dtype=float)

    modes = [r[1].get("mode", "") for r in commands]
    joint_names = list(states[0][1].get("joint_names") or [])
    n = len(joint_names)
    state = {
        "joint_pos": column(states, "joint_pos", [0.0] * n).reshape(len(states), n),
        "gripper": column(states, "gripper", 0.0),
        "ee_pos": column(states, "ee_pos", [0.0] * 3),
        "ee_quat": column(states, "ee_quat", [1.0, 0, 0, 0]),
    }
    targets = [r[1].get("joint_target") or [] for r in states]
    if n and all(len(t) == n for t in targets):
        state["joint_target"] = np.array(targets, dtype=float)
    poses = [r[1].get("base_pose") or [] for r in states]
    if all(len(p) == 3 for p in poses):
        state["base_pose"] = np.array(poses, dtype=float)
        vels = [r[1].get("base_velocity") or [0.0, 0.0] for r in states]
        state["base_velocity"] = np.array(vels, dtype=float)
    command = {
        "gripper": column(commands, "gripper", 0.0),
        "base_velocity": column(commands, "base_velocity", [0.0, 0.0]),
    }
    for key in CARTESIAN_MODES:  # a file holds one form or the other
        if any(key in r[1] for r in commands):
            command[key] = column(commands, key, [0.0] * 6)
    for key in ("joint_velocity", "joint_delta", "joint_target"):
        rows = [r[1].get(key) or [] for r in commands]
        if n and all(len(v) == n for v in rows):
            command[key] = np.array(rows, dtype=float)
    state_t = clocks.times(STATE_TOPIC, np.array([r[0] for r in states], dtype=np.int64))
    command_t = clocks.times(COMMAND_TOPIC, np.array([r[0] for r in commands], dtype=np.int64))
    mode = max(set(modes), key=modes.count)
    if mode in OLD_DELTA_MODES:
        mode = as_velocities(command, mode, state_t)
    return Streams(
        joint_names=joint_names,
        joint_units=list(states[0][1].get("joint_units") or []),
        state_t=state_t,
        state=state,
        command_t=command_t,
        command=command,
        mode=mode,
        cameras=cameras,
        corrections=clocks.corrections,
        recorded_offsets=clocks.recorded(),
    )


OLD_DELTA_MODES = {"ee_delta": "ee_velocity", "joint_delta": "joint_velocity"}
"""Message set 3 and before commanded a move per control tick; read as velocities."""


def as_velocities(command: dict[str, np.ndarray], mode: str, state_t: np.ndarray) -> str:
    """Turn an old recording's per-control-tick deltas into velocities, in place, and
    return the velocity mode. The driver applied one delta per control tick and published
    one robot state per tick, so the control rate is the state stream's median rate."""
    if len(state_t) < 2:
        raise BadEpisode(f"{mode} commands: too few robot states to tell the control rate")
    rate_hz = 1e9 / float(np.median(np.diff(state_t)))
    velocity = OLD_DELTA_MODES[mode]
    if mode in command:
        command[velocity] = command.pop(mode) * rate_hz
    return velocity


@dataclasses.dataclass
class Layout:
    """The dataset's features, and how to fill them from one episode's streams."""

    features: dict
    action_kind: str
    mobile: bool
    lerobot_declared: bool = False
    """observation.state and action are LeRobot's declaration for the robot: the joints
    alone (the gripper is one of them), no ee_pose."""
    joint_units: tuple[str, ...] = ()


def lerobot_layout(streams: Streams, action_kind: str, robot_type: str, declared: dict) -> Layout:
    """The layout of a robot LeRobot declares: its own observation.state and action, then
    the cameras."""
    state, action = declared["observation.state"], declared["action"]
    if action_kind not in ("auto", "joint-target"):
        raise ExportError(
            f"--action {action_kind}: LeRobot's {robot_type} has joint-position actions "
            f"({', '.join(action['names'])}); export it with --action joint-target"
        )
    for key, ft in (("observation.state", state), ("action", action)):
        if list(ft["names"]) != streams.joint_names:
            raise BadEpisode(
                f"robot_type {robot_type}: LeRobot's {key} is {list(ft['names'])}, the recorded "
                f"joint_names are {streams.joint_names}"
            )
        if ft["dtype"] != "float32":
            raise ExportError(
                f"LeRobot declares {key} of {robot_type} as {ft['dtype']}, not float32"
            )
    if "joint_target" not in streams.state:
        raise BadEpisode(
            "/robot/state has no joint_target (the goal the driver wrote): there is no action "
            f"to export for LeRobot's {robot_type}"
        )
    features = {key: copy.deepcopy(ft) for key, ft in declared.items()}
    for cam in streams.cameras:
        features[f"observation.images.{cam.name}"] = camera_feature(cam)
    return Layout(
        features, "joint-target", mobile=False, lerobot_declared=True,
        joint_units=tuple(streams.joint_units),
    )  # fmt: skip


def camera_feature(cam: Camera) -> dict:
    return {
        "dtype": "video",
        "shape": (cam.height, cam.width, 3),
        "names": ["height", "width", "channels"],
    }


def layout_for(
    streams: Streams, action_kind: str, robot_type: str = "", declared: dict | None = None
) -> Layout:
    """The dataset's layout for one episode. `declared`: LeRobot's own features for
    `robot_type` (robot_features), where LeRobot knows that robot."""
    if declared is not None:
        return lerobot_layout(streams, action_kind, robot_type, declared)
    mobile = "base_pose" in streams.state
    names = list(streams.joint_names)
    state_names = [*names, "gripper"] if names else []
    if mobile:
        state_names += ["base_x", "base_y", "base_yaw", "base_v", "base_w"]
    if not state_names:
        raise BadEpisode("the robot state has no joints and no base pose: nothing to export")
    mode = streams.mode
    if mode in CARTESIAN_MODES:
        kind = action_kind if action_kind != "auto" else "joint-target"
        if kind == "joint-target" and "joint_target" not in streams.state:
            if action_kind == "joint-target":
                raise BadEpisode(
                    "--action joint-target: this recording has no joint targets in "
                    "/robot/state (recorded before schema 3); use --action delta"
                )
            kind = "delta"
        if kind == "joint-target":
            action_names = [*names, "gripper"]
        elif kind == "ee-velocity":
            action_names = ["vx", "vy", "vz", "wx", "wy", "wz", "gripper"]
        else:
            action_names = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
    elif mode == "base_velocity":
        kind, action_names = "base-velocity", ["v", "w"]
    elif mode in ("joint_velocity", "joint_target"):
        kind = mode.replace("_", "-")
        if mode not in streams.command:
            raise BadEpisode(f"the {mode} commands do not have one value per joint")
        action_names = [*names, "gripper"]
    else:
        raise BadEpisode(f"commands of mode {mode!r} cannot be exported")
    features: dict = {
        "observation.state": {
            "dtype": "float32",
            "shape": (len(state_names),),
            "names": state_names,
        },
        "action": {"dtype": "float32", "shape": (len(action_names),), "names": action_names},
    }
    if names:
        features["observation.ee_pose"] = {
            "dtype": "float32", "shape": (7,), "names": ["x", "y", "z", "qw", "qx", "qy", "qz"],
        }  # fmt: skip
    for cam in streams.cameras:
        features[f"observation.images.{cam.name}"] = camera_feature(cam)
    return Layout(features, kind, mobile, joint_units=tuple(streams.joint_units))


@dataclasses.dataclass
class Plan:
    """One episode on the fps grid: the ticks kept and, for each, its values and frames."""

    ticks: np.ndarray
    state: np.ndarray
    action: np.ndarray
    ee_pose: np.ndarray | None
    frame_stamps: dict[str, np.ndarray]  # per camera, the chosen frame's stamp per kept tick
    first_tick_ns: int
    """The tick of dataset timestamp 0, on the launcher's clock."""
    gap_ticks: int
    total_ticks: int
    max_frame_offset_ms: float


def plan_episode(
    streams: Streams, layout: Layout, fps: float, tolerance_s: float, on_gap: str
) -> Plan:
    firsts = [int(streams.state_t[0]), int(streams.command_t[0])]
    lasts = [int(streams.state_t[-1]), int(streams.command_t[-1])]
    firsts += [int(c.times[0]) for c in streams.cameras]
    lasts += [int(c.times[-1]) for c in streams.cameras]
    ticks = resample.grid(firsts, lasts, fps)
    if not len(ticks):
        raise BadEpisode("the streams never all have data at the same time")
    tol_ns = tolerance_s * 1e9
    gap = np.zeros(len(ticks), dtype=bool)
    chosen: dict[str, np.ndarray] = {}
    offsets = []
    for cam in streams.cameras:
        idx, dist = nearest(cam.times, ticks)
        far = dist > tol_ns
        gap |= far
        if on_gap == "hold":  # the last frame really captured at or before the tick
            idx = np.where(far, resample.latest(cam.times, ticks), idx)
        chosen[cam.name] = cam.stamps[idx]  # as recorded: how frames() finds it
        offsets.append(np.abs(cam.times[idx] - ticks))
    keep = ~gap if on_gap == "drop" else np.ones(len(ticks), dtype=bool)
    t = ticks
    st, s = streams.state_t, streams.state
    parts = []
    if streams.joint_names:
        parts.append(resample.linear(st, s["joint_pos"], t))
        if not layout.lerobot_declared:
            parts.append(s["gripper"][resample.latest(st, t)][:, None])
    if layout.mobile:
        pose = s["base_pose"]
        parts += [
            resample.linear(st, pose[:, :2], t),
            resample.angles(st, pose[:, 2:3], t),
            resample.linear(st, s["base_velocity"], t),
        ]
    state = np.hstack(parts)
    ct, c = streams.command_t, streams.command
    now = resample.latest(ct, t)
    if layout.action_kind == "joint-target":
        action = s["joint_target"][resample.latest(st, t)]
        if not layout.lerobot_declared:
            action = np.hstack([action, c["gripper"][now][:, None]])
    elif layout.action_kind == "delta":  # the move over one dataset frame
        move = c["ee_velocity"][now] / fps
        action = np.hstack([move, c["gripper"][now][:, None]])
    elif layout.action_kind == "ee-velocity":
        action = np.hstack([c["ee_velocity"][now], c["gripper"][now][:, None]])
    elif layout.action_kind == "base-velocity":
        action = c["base_velocity"][now]
    else:
        key = layout.action_kind.replace("-", "_")
        action = np.hstack([c[key][now], c["gripper"][now][:, None]])
    ee = None
    if streams.joint_names and not layout.lerobot_declared:
        ee = np.hstack([resample.linear(st, s["ee_pos"], t), resample.slerp(st, s["ee_quat"], t)])
    kept_offsets = np.max(np.vstack(offsets), axis=0)[keep] if offsets else np.zeros(0)
    return Plan(
        ticks=t[keep],
        state=state[keep].astype(np.float32),
        action=action[keep].astype(np.float32),
        ee_pose=ee[keep].astype(np.float32) if ee is not None else None,
        frame_stamps={k: v[keep] for k, v in chosen.items()},
        first_tick_ns=int(t[keep][0]) if keep.any() else int(t[0]),
        gap_ticks=int(gap.sum()),
        total_ticks=len(ticks),
        max_frame_offset_ms=float(kept_offsets.max() / 1e6) if len(kept_offsets) else 0.0,
    )


def clock_notes(streams: Streams, asked: bool | None = None) -> list[str]:
    """What the clock correction did to one episode, that it was not asked for, or (asked
    for with --clock-correct) that the episode recorded no offsets to correct by."""
    notes = [
        f"clock correction: {', '.join(c['topics'])} from machine {machine} moved by "
        f"{-c['offset_ms']:+.3f} ms onto {c['reference'] or 'the launcher'}'s clock "
        f"(±{c['uncertainty_ms']:.3f} ms)"
        for machine, c in sorted(streams.corrections.items())
    ]
    if not streams.corrections and streams.recorded_offsets:
        offsets = ", ".join(f"{m} {o:+.3f} ms" for m, o in sorted(streams.recorded_offsets.items()))
        notes.append(f"clock offsets recorded ({offsets}), stamps kept as recorded")
    if asked and not streams.recorded_offsets:
        notes.append("clock correction: no clock offsets recorded, stamps kept as recorded")
    return notes


def decode_jpeg(frame: Frame, camera: Camera) -> np.ndarray:
    """The frame as a contiguous HxWx3 uint8 RGB array, the layout LeRobot's encoder takes
    as it is. OpenCV 4.11 and later decode straight to RGB (IMREAD_COLOR_RGB); older ones
    decode to BGR, then swap the channels: the same pixels either way."""
    import cv2

    rgb_flag = getattr(cv2, "IMREAD_COLOR_RGB", None)
    data = np.frombuffer(frame.jpeg, np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_COLOR if rgb_flag is None else rgb_flag)
    if image is None:
        raise BadEpisode(f"{frame.topic}: the frame at {frame.stamp_ns} is not a readable JPEG")
    if image.shape[:2] != (camera.height, camera.width):
        raise BadEpisode(
            f"{frame.topic}: a {image.shape[1]}x{image.shape[0]} frame among "
            f"{camera.width}x{camera.height} ones (the camera changed size)"
        )
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB) if rgb_flag is None else image


def frames(
    path: Path, streams: Streams, plan: Plan, pool: concurrent.futures.Executor
) -> Iterator[dict[str, np.ndarray]]:
    """The RGB images of every kept tick, in order, streamed from the file: frames are
    decoded on the pool as they are read, and let go once their last tick is out."""
    uses: dict[tuple[str, int], list[int]] = {}
    for name, stamps in plan.frame_stamps.items():
        for k, stamp in enumerate(stamps):
            uses.setdefault((name, int(stamp)), []).append(k)
    cameras = {c.topic: c for c in streams.cameras}
    slots: dict[int, dict[str, concurrent.futures.Future]] = {}
    n_cams = len(streams.cameras)
    next_tick = 0
    try:
        with EpisodeFile(path) as ep:
            for frame in ep.frames(list(cameras)):
                camera = cameras[frame.topic]
                ticks = uses.pop((camera.name, frame.stamp_ns), None)
                if not ticks:
                    continue
                future = pool.submit(decode_jpeg, frame, camera)
                for k in ticks:
                    slots.setdefault(k, {})[camera.name] = future
                while next_tick in slots and len(slots[next_tick]) == n_cams:
                    yield {n: fut.result() for n, fut in slots.pop(next_tick).items()}
                    next_tick += 1
    except EpisodeFileError as exc:
        raise BadEpisode(str(exc)) from exc
    if next_tick != len(plan.ticks):
        raise BadEpisode(f"{path}: {len(plan.ticks) - next_tick} ticks lost their frames")


def _exchange(a: Path, b: Path) -> None:
    """Swap two directories atomically (Linux renameat2 RENAME_EXCHANGE)."""
    libc = ctypes.CDLL(None, use_errno=True)
    at_fdcwd, rename_exchange = -100, 2
    if libc.renameat2(at_fdcwd, bytes(a), at_fdcwd, bytes(b), rename_exchange) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"cannot swap {a} and {b}: {os.strerror(err)}")


def read_sidecar(root: Path) -> list[dict]:
    path = root / SIDECAR
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def check_compatible(existing: dict, features: dict, fps: int, ds_fps: int, out: Path) -> None:
    if ds_fps != fps:
        raise ExportError(f"{out}: the dataset is at {ds_fps} fps, this export at {fps} (--fps)")
    for key, ft in features.items():
        have = existing.get(key)
        if have is None:
            raise ExportError(f"{out}: the dataset has no feature {key!r}")
        for field in ("dtype", "shape", "names"):
            a, b = have.get(field), ft.get(field)
            if (list(a) if isinstance(a, (list, tuple)) else a) != (
                list(b) if isinstance(b, (list, tuple)) else b
            ):
                raise ExportError(f"{out}: feature {key!r} has {field} {a}, this export {b}")
    extra = {k for k in existing if k.startswith(("observation.", "action"))} - set(features)
    if extra:
        raise ExportError(f"{out}: the dataset has features this export lacks: {sorted(extra)}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="format", required=True, metavar="FORMAT")
    p = sub.add_parser(
        "lerobot", help="a LeRobot dataset (videos, parquet), checked by LeRobot's loader"
    )
    p.add_argument("data_dir", help="folder of recorded episode_*.mcap files")
    p.add_argument("--out", required=True, help="dataset folder (created, or appended to)")
    p.add_argument("--repo-id", required=True, help="dataset name, e.g. me/pick_cube")
    p.add_argument("--fps", type=int, help="grid rate (default: the cameras' rate)")
    which = p.add_mutually_exclusive_group()
    which.add_argument(
        "--success-only", action="store_true", help="only successes (default: skip failures)"
    )
    which.add_argument(
        "--include-failed", action="store_true", help="keep failed episodes, with the label"
    )
    p.add_argument(
        "--skip-flagged", action="store_true", help="skip episodes the sync report flagged"
    )
    p.add_argument("--task", help="task string for every episode (default: each episode's own)")
    p.add_argument("--episodes", metavar="SEL", help="episode indices, e.g. 0-9,12 (default: all)")
    p.add_argument(
        "--codec",
        choices=["libsvtav1", "h264"],
        default="libsvtav1",
        help="video codec (default libsvtav1)",
    )
    p.add_argument(
        "--action", choices=["auto", *ARM_ACTION_KINDS], default="auto",
        help="Cartesian rigs: joint-target (default), delta (dx..dyaw per frame, gripper) "
        "or ee-velocity (vx..wz, gripper)",
    )  # fmt: skip
    p.add_argument(
        "--on-gap", choices=["drop", "hold", "fail"], default="drop",
        help="a tick whose nearest frame of some camera is further than --tolerance: leave it "
        "out (default), repeat the last frame, or stop",
    )  # fmt: skip
    p.add_argument("--tolerance", type=float, help="seconds (default: half a frame period)")
    p.add_argument(
        "--clock-correct", action=argparse.BooleanOptionalAction, default=None,
        help="put stamps taken on other machines on the launcher's clock with the offsets "
        "their agents measured (default: on when the episode recorded any)",
    )  # fmt: skip
    p.add_argument("--workers", type=int, default=os.cpu_count() or 2, help="JPEG decode threads")
    p.add_argument(
        "--strict", action="store_true",
        help="fail on the first episode that cannot be exported (default: skip it, say why)",
    )  # fmt: skip


class Skips:
    """The episodes left out because they cannot be exported, and why. With --strict the
    first one ends the export instead."""

    def __init__(self, strict: bool):
        self.strict = strict
        self.items: list[tuple[Path, str]] = []

    def add(self, path: Path, exc: BadEpisode) -> None:
        reason = str(exc).removeprefix(f"{path}: ")
        if self.strict:
            raise ExportError(f"{path}: {reason} (--strict)") from exc
        self.items.append((path, reason))
        print(f"skipped {path.name}: {reason}", file=sys.stderr)

    def summary(self) -> str:
        lines = [f"skipped {len(self.items)} episode(s) that cannot be exported:"]
        lines += [f"  {path.name}: {reason}" for path, reason in self.items]
        return "\n".join(lines)


def select(
    args: argparse.Namespace, data_dir: Path, skips: Skips
) -> tuple[list[Source], list[str]]:
    files = episode_file.finished(data_dir)
    if not files:
        raise ExportError(f"{data_dir}: no episode_*.mcap files")
    chosen = parse_selection(args.episodes) if args.episodes else None
    sources, notes = [], []
    for path in files:
        name = episode_file.parse(path.name)
        if chosen is not None and name.index not in chosen:
            continue
        try:
            src = Source(path, read_metadata(path))
        except BadEpisode as exc:
            skips.add(path, exc)
            continue
        if src.success is not True and not args.include_failed:
            notes.append(f"skipped {path.name}: success={src.meta.get('success', 'unknown')}")
            continue
        if src.flag_reasons:
            if args.skip_flagged:
                notes.append(f"skipped {path.name}: flagged ({'; '.join(src.flag_reasons)})")
                continue
            notes.append(f"warning: {path.name} is flagged: {'; '.join(src.flag_reasons)}")
        sources.append(src)
    for part in episode_file.unfinished(data_dir):
        notes.append(f"not exported: {part.name} is unfinished (`teledemo recover {part}`)")
    return sources, notes


def camera_fps(meta: dict[str, str]) -> int:
    try:
        sync = json.loads(meta.get("sync", "{}") or "{}")
    except json.JSONDecodeError:
        sync = {}
    rates = [
        v.get("expected_hz") or v.get("rate_hz") for k, v in sync.items() if k.startswith("camera/")
    ]
    rates = [r for r in rates if r]
    return int(round(min(rates))) if rates else 30


def run(args: argparse.Namespace) -> int:
    try:
        return export(args)
    except (ExportError, lerobot_adapter.LeRobotMissing) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted: the dataset in --out is as it was before", file=sys.stderr)
        return 130


@dataclasses.dataclass
class Prepared:
    """An episode read and planned, ready to be added."""

    src: Source
    streams: Streams
    layout: Layout
    plan: Plan


@functools.cache
def declared_features(robot_type: str) -> dict | None:
    """LeRobot's observation.state and action for `robot_type`, or None if LeRobot has
    no robot of that name."""
    try:
        return robot_features(robot_type)
    except ValueError as exc:
        raise ExportError(str(exc)) from exc


def prepare(src: Source, args: argparse.Namespace, fps: int, tolerance: float) -> Prepared:
    """Everything but the pixels; a BadEpisode if the episode cannot be exported."""
    streams = read_streams(src.path, args.clock_correct)
    robot_type = src.meta.get("robot_type", "")
    declared = declared_features(robot_type) if robot_type else None
    layout = layout_for(streams, args.action, robot_type, declared)
    plan = plan_episode(streams, layout, fps, tolerance, args.on_gap)
    if plan.gap_ticks and args.on_gap == "fail":
        raise ExportError(
            f"{src.path}: {plan.gap_ticks} ticks have no frame within {tolerance:.3f} s "
            "(--on-gap fail)"
        )
    return Prepared(src, streams, layout, plan)


def read_ahead(
    todo: list[Source],
    reader: concurrent.futures.Executor,
    args: argparse.Namespace,
    fps: int,
    tolerance: float,
) -> Iterator[tuple[Source, concurrent.futures.Future]]:
    """Each episode with its prepare() running on `reader`: the first is submitted at once,
    each next one before this one is handed out, so the next episode is read while this one
    is encoded and the encoders do not wait for it between episodes."""
    first = reader.submit(prepare, todo[0], args, fps, tolerance) if todo else None

    def items() -> Iterator[tuple[Source, concurrent.futures.Future]]:
        pending = first
        for i, src in enumerate(todo):
            current = pending
            if i + 1 < len(todo):
                pending = reader.submit(prepare, todo[i + 1], args, fps, tolerance)
            yield src, current

    return items()


def export(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    data_dir, out = Path(args.data_dir), Path(args.out).resolve()
    if not data_dir.is_dir():
        raise ExportError(f"{data_dir}: no such folder")
    lerobot_adapter.dataset_class()  # a clear message now if lerobot is missing
    skips = Skips(args.strict)
    sources, notes = select(args, data_dir, skips)
    for note in notes:
        print(note, file=sys.stderr)
    if not sources:
        raise ExportError(
            f"{data_dir}: no episode selected ({len(notes) + len(skips.items)} skipped; "
            "unlabelled and failed episodes need --include-failed)"
        )
    fps = args.fps or camera_fps(sources[0].meta)
    tolerance = args.tolerance if args.tolerance is not None else 0.5 / fps
    existing = out.exists() and (out / "meta" / "info.json").exists()
    if out.exists() and not existing:
        raise ExportError(f"{out}: exists and is not a LeRobot dataset")
    done = {e["source_key"] for e in read_sidecar(out)} if existing else set()
    todo = [s for s in sources if s.key not in done]
    if not todo:
        print(f"nothing to export: {len(sources)} selected, all already in {out}")
        return 0
    for stale in out.parent.glob(f".{out.name}.staging-*"):
        shutil.rmtree(stale, ignore_errors=True)  # left by an export that was killed
    staging = out.parent / f".{out.name}.staging-{os.getpid()}"
    out.parent.mkdir(parents=True, exist_ok=True)
    previous_sigterm = signal.signal(signal.SIGTERM, signal.default_int_handler)
    records: list[dict] = []
    ds = layout = first = None
    start_index = 0
    try:
        with (
            concurrent.futures.ThreadPoolExecutor(max(1, args.workers)) as pool,
            concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="prepare") as reader,
        ):
            for robot_type in sorted({s.meta.get("robot_type", "") for s in todo} - {""}):
                declared_features(robot_type)  # LeRobot's robot imports, here and not on reader
            gc.freeze()  # what the imports made lives to the end: no collection walks it again
            ahead = read_ahead(todo, reader, args, fps, tolerance)
            for src, pending in tqdm(
                ahead, total=len(todo), desc="episodes", unit="ep", disable=None
            ):
                try:
                    ready = pending.result()
                    if layout is not None and ready.layout.features != layout.features:
                        raise BadEpisode(f"its features differ from {first.name}'s")
                    if layout is not None and ready.layout.joint_units != layout.joint_units:
                        raise BadEpisode(
                            f"its joint units {list(ready.layout.joint_units)} differ from "
                            f"{first.name}'s {list(layout.joint_units)}"
                        )
                except BadEpisode as exc:
                    skips.add(src.path, exc)
                    continue
                if ds is None:  # the first episode that can be exported sets the features
                    layout, first = ready.layout, src.path
                    ds, start_index = open_dataset(args, out, staging, existing, layout, fps, src)
                try:
                    add_episode(ds, ready, args, pool)
                except BadEpisode as exc:
                    ds.clear_episode_buffer()
                    skips.add(src.path, exc)
                    continue
                ds.save_episode()
                plan = ready.plan
                record = {
                    "episode_index": start_index + len(records),
                    "source": str(src.path.resolve()),
                    "source_key": src.key,
                    "success": src.success,
                    "task": args.task or src.meta.get("task") or "unknown task",
                    "frames": len(plan.ticks),
                    "grid_ticks": plan.total_ticks,
                    "gap_ticks": plan.gap_ticks,
                    "on_gap": args.on_gap,
                    "max_frame_offset_ms": round(plan.max_frame_offset_ms, 3),
                    "first_tick_ns": plan.first_tick_ns,
                    "clock_correction": ready.streams.corrections,
                    "flag_reasons": src.flag_reasons,
                    "action": layout.action_kind,
                    "joint_units": list(layout.joint_units),
                    "recovered": src.meta.get("recovered") == "true",
                }
                records.append(record)
                for line in clock_notes(ready.streams, args.clock_correct):
                    tqdm.write(f"{src.path.name}: {line}", file=sys.stderr)
                tqdm.write(
                    f"{src.path.name} -> episode {record['episode_index']}: {record['frames']} frames, "
                    f"{plan.gap_ticks} of {plan.total_ticks} ticks with a camera gap ({args.on_gap})",
                    file=sys.stderr,
                )
        if ds is None:
            raise ExportError(f"{data_dir}: no episode could be exported\n{skips.summary()}")
        ds.finalize()
        short = lerobot_adapter.short_videos(args.repo_id, staging, fps, start_index)
        if short:
            raise ExportError(
                "LeRobot's video encoder dropped frames, the dataset in --out is as it was "
                "before; export again on a less busy machine:\n  " + "\n  ".join(short)
            )
        with open(staging / SIDECAR, "a") as f:
            for record in records:
                f.write(json.dumps(record) + "\n")
        if existing:
            _exchange(staging, out)
            shutil.rmtree(staging)  # now the previous dataset
        else:
            os.rename(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    finally:
        signal.signal(signal.SIGTERM, previous_sigterm)
    print(
        f"exported {len(records)} episode(s), {sum(r['frames'] for r in records)} frames at {fps} fps "
        f"into {out} (lerobot {lerobot_adapter.version()}, action: {layout.action_kind})"
    )
    if skips.items:
        print(skips.summary())
    return 0


def open_dataset(
    args: argparse.Namespace,
    out: Path,
    staging: Path,
    existing: bool,
    layout: Layout,
    fps: int,
    first: Source,
) -> tuple[object, int]:
    """The dataset in staging, new or a copy of the one in `out`; and its next episode
    index."""
    if existing:
        shutil.copytree(out, staging, symlinks=True)
        ds = lerobot_adapter.open_for_append(args.repo_id, staging, args.codec)
        check_compatible(ds.meta.features, layout.features, fps, int(ds.meta.fps), out)
        kinds = {e.get("action") for e in read_sidecar(out)} - {None, layout.action_kind}
        if kinds:  # same names, other units (joint targets against joint velocities)
            raise ExportError(
                f"{out}: the dataset's action is {', '.join(sorted(kinds))}, this export's "
                f"{layout.action_kind} (--action)"
            )
        units = {tuple(e["joint_units"]) for e in read_sidecar(out) if "joint_units" in e}
        if units - {layout.joint_units}:  # same names, other units (degrees against -100..100)
            raise ExportError(
                f"{out}: the dataset's joint units are {list(units.pop())}, this export's "
                f"{list(layout.joint_units)}"
            )
        return ds, ds.meta.total_episodes
    features = copy.deepcopy(layout.features)  # LeRobot adds to the dict it is given
    robot_type = first.meta.get("robot_type", "unknown")
    return lerobot_adapter.create(args.repo_id, staging, fps, features, robot_type, args.codec), 0


def add_episode(
    ds: object, ready: Prepared, args: argparse.Namespace, pool: concurrent.futures.Executor
) -> None:
    """Add every kept tick of one episode to the dataset's episode buffer."""
    from tqdm import tqdm

    src, plan = ready.src, ready.plan
    task = args.task or src.meta.get("task") or "unknown task"
    bar = tqdm(total=len(plan.ticks), desc=src.path.name, unit="frame", leave=False, disable=None)
    try:
        for k, images in enumerate(frames(src.path, ready.streams, plan, pool)):
            frame = {"observation.state": plan.state[k], "action": plan.action[k], "task": task}
            if plan.ee_pose is not None:
                frame["observation.ee_pose"] = plan.ee_pose[k]
            for name, image in images.items():
                frame[f"observation.images.{name}"] = image
            ds.add_frame(frame)
            bar.update()
    finally:
        bar.close()
