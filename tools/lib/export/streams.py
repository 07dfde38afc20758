"""Reading one episode for the export: its metadata, and one pass over the file for state,
commands, frame stamps and clock offsets, put on the launcher's clock; old recordings'
deltas turned into velocities."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
from mcap_protobuf.decoder import DecoderFactory

from teledemo.common.clock import ClockTrack, tracks_from_recorded
from teledemo.common.episode_file import EpisodeFile, EpisodeFileError, camera_name
from teledemo.schemas import topics
from teledemo.schemas.recorded import TF_TOPIC, mcap_topic

STATE_TOPIC = mcap_topic(topics.ROBOT_STATE)
COMMAND_TOPIC = mcap_topic(topics.ROBOT_COMMAND)
CONTROL_TOPIC = mcap_topic(topics.CONTROL_SOURCE)
POLICY_TOPIC = mcap_topic(topics.POLICY_STEP)


CARTESIAN_MODES = ("ee_velocity", "ee_delta")  # ee_delta: per-tick, message set 3 and before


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
    recorded_control: bool = False
    """It recorded control/source: a rig with a policy."""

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


def read_source(path: Path) -> Source:
    """The episode's metadata, and whether it recorded control/source, from its summary."""
    try:
        with EpisodeFile(path) as ep:
            return Source(path, ep.require_episode(), CONTROL_TOPIC in ep.topics)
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
class Scene:
    """The recorded scene poses (/tf): every body's pose at each stamp."""

    names: list[str]
    times: np.ndarray
    """Stamps on the launcher's clock."""
    poses: np.ndarray
    """len(times) x len(names) x 7: x y z qw qx qy qz."""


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
    scene: Scene | None = None
    """The scene poses, when asked for (the environment state)."""
    control_t: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    control_human: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, bool))
    """Who was in control (control/source, a rig with a policy): stamps, and whether a
    human was; empty when the episode recorded none (a human drove it all)."""
    policy: dict = dataclasses.field(default_factory=dict)
    """The policy that ran, from its first policy/step: checkpoint and weights_sha256."""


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


def chosen_camera_topics(recorded: dict[str, str], cameras: list[str] | None) -> list[str]:
    """The MCAP topics of the cameras asked for (None: every recorded one); a BadEpisode
    naming a camera the episode did not record."""
    if cameras is None:
        return sorted(recorded.values())
    missing = [c for c in cameras if c not in recorded]
    if missing:
        raise BadEpisode(
            f"no camera {', '.join(missing)} recorded (it has: {', '.join(sorted(recorded)) or 'none'})"
        )
    return sorted(recorded[c] for c in cameras)


def read_streams(
    path: Path,
    clock_correct: bool | None = None,
    cameras: list[str] | None = None,
    scene: bool = False,
) -> Streams:
    """One pass over the file for state, commands, frame stamps and clock offsets, and the
    scene poses if `scene`; each camera's size comes from its frames. `cameras`: the names
    to read, None for all, [] for none. clock_correct None: correct if offsets were
    recorded."""
    states: list[tuple[int, dict]] = []
    commands: list[tuple[int, dict]] = []
    cams: dict[str, list[int]] = {}
    offsets: list[dict] = []
    tf: list[tuple[int, list]] = []
    control: list[tuple[int, str]] = []
    policy: dict = {}
    decoders = DecoderFactory()
    try:
        with EpisodeFile(path) as ep:
            camera_topics = chosen_camera_topics(ep.cameras(), cameras)
            sizes = ep.camera_sizes()
            clock_topics = ep.clock_topics
            wanted = [STATE_TOPIC, COMMAND_TOPIC, *camera_topics, *clock_topics, CONTROL_TOPIC]
            wanted.append(POLICY_TOPIC)
            if scene:
                wanted.append(TF_TOPIC)
            for schema, channel, message in ep.messages(wanted):
                if channel.topic == STATE_TOPIC:
                    states.append((message.publish_time, json.loads(message.data)))
                elif channel.topic == COMMAND_TOPIC:
                    commands.append((message.publish_time, json.loads(message.data)))
                elif channel.topic in clock_topics:
                    offsets.append(json.loads(message.data))
                elif channel.topic == CONTROL_TOPIC:
                    control.append((message.publish_time, json.loads(message.data)["source"]))
                elif channel.topic == POLICY_TOPIC:
                    if not policy:
                        step = json.loads(message.data)
                        policy = {k: step.get(k, "") for k in ("checkpoint", "weights_sha256")}
                elif channel.topic == TF_TOPIC:
                    decode = decoders.decoder_for(channel.message_encoding, schema)
                    tf.append((message.publish_time, decode(message.data).transforms))
                else:
                    cams.setdefault(channel.topic, []).append(message.publish_time)
            machines = ep.machines()
    except (EpisodeFileError, ValueError) as exc:
        raise BadEpisode(str(exc)) from exc
    if not states:
        raise BadEpisode(f"{path}: no {STATE_TOPIC} messages")
    if not commands:
        raise BadEpisode(f"{path}: no {COMMAND_TOPIC} messages")
    if camera_topics and not cams:
        raise BadEpisode(f"{path}: no camera frames")
    if scene and not tf:
        raise BadEpisode(
            f"{path}: no {TF_TOPIC} scene poses (--environment-state needs a sim episode)"
        )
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
        scene=read_scene(path, tf, clocks) if scene else None,
        control_t=clocks.times(
            CONTROL_TOPIC, np.array([t for t, _ in sorted(control)], dtype=np.int64)
        ),
        control_human=np.array([s == "human" for _, s in sorted(control)], dtype=bool),
        policy=policy,
    )


def read_scene(path: Path, tf: list[tuple[int, list]], clocks: Clocks) -> Scene:
    """The /tf transforms as one array of poses; every message must name the same bodies."""
    tf.sort(key=lambda r: r[0])
    names: list[str] | None = None
    poses = np.zeros((len(tf), 0, 7))
    for k, (_stamp, transforms) in enumerate(tf):
        here = [t.child_frame_id for t in transforms]
        if names is None:
            names = here
            poses = np.zeros((len(tf), len(names), 7))
        elif here != names:
            raise BadEpisode(f"{path}: the {TF_TOPIC} bodies change within the episode")
        for b, t in enumerate(transforms):
            p, q = t.translation, t.rotation
            poses[k, b] = (p.x, p.y, p.z, q.w, q.x, q.y, q.z)
    stamps = np.array([r[0] for r in tf], dtype=np.int64)
    return Scene(names or [], clocks.times(TF_TOPIC, stamps), poses)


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
