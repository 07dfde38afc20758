"""One episode on the dataset's fps grid: the ticks kept and, for each, its values and the
frame of each camera."""

from __future__ import annotations

import dataclasses

import numpy as np

from teledemo.common import policy_features
from teledemo.common.sync import nearest
from teledemo.tools.lib import resample
from teledemo.tools.lib.export.layout import Layout
from teledemo.tools.lib.export.streams import BadEpisode, Streams


@dataclasses.dataclass
class Plan:
    """One episode on the fps grid: the ticks kept and, for each, its values and frames."""

    ticks: np.ndarray
    state: np.ndarray
    action: np.ndarray
    ee_pose: np.ndarray | None
    environment_state: np.ndarray | None
    human: np.ndarray
    """Per kept tick, whether a human was in control (a rig with no policy: always)."""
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
    if layout.environment_bodies:
        firsts.append(int(streams.scene.times[0]))
        lasts.append(int(streams.scene.times[-1]))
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
    env = environment_state(streams, layout, t)
    ee = None
    if streams.joint_names and not layout.lerobot_declared:
        ee = np.hstack([resample.linear(st, s["ee_pos"], t), resample.slerp(st, s["ee_quat"], t)])
    kept_offsets = np.max(np.vstack(offsets), axis=0)[keep] if offsets else np.zeros(0)
    return Plan(
        ticks=t[keep],
        state=state[keep].astype(np.float32),
        action=action[keep].astype(np.float32),
        ee_pose=ee[keep].astype(np.float32) if ee is not None else None,
        environment_state=env[keep].astype(np.float32) if env is not None else None,
        human=human_in_control(streams, t)[keep],
        frame_stamps={k: v[keep] for k, v in chosen.items()},
        first_tick_ns=int(t[keep][0]) if keep.any() else int(t[0]),
        gap_ticks=int(gap.sum()),
        total_ticks=len(ticks),
        max_frame_offset_ms=float(kept_offsets.max() / 1e6) if len(kept_offsets) else 0.0,
    )


def human_in_control(streams: Streams, ticks: np.ndarray) -> np.ndarray:
    """At each tick, whether a human was in control: the control source in force then
    (the first one before it was first published); a rig that recorded none had no policy."""
    if not len(streams.control_t):
        return np.ones(len(ticks), dtype=bool)
    return streams.control_human[resample.latest(streams.control_t, ticks)]


def environment_state(streams: Streams, layout: Layout, ticks: np.ndarray) -> np.ndarray | None:
    """Each tick's pose of the layout's bodies, interpolated between the recorded scene
    poses (positions linearly, orientations by slerp), flattened as the feature names say."""
    if not layout.environment_bodies:
        return None
    scene = streams.scene
    rows = policy_features.body_rows(scene.names, layout.environment_bodies, "--environment-state")
    parts = []
    for row in rows:
        poses = scene.poses[:, row]
        parts += [
            resample.linear(scene.times, poses[:, :3], ticks),
            resample.slerp(scene.times, poses[:, 3:], ticks),
        ]
    return np.hstack(parts)
