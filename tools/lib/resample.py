"""Resampling an episode's streams onto a fixed fps grid, honestly (for `export lerobot`).

At each tick t (ns):
- a camera gives its frame whose capture stamp is nearest to t; a tick whose nearest frame
  is further than the tolerance is a gap (the export drops, holds or fails it);
- robot state is interpolated linearly between the two samples around t, orientations by
  slerp and angles the short way round; grippers and discrete fields take the latest
  sample at or before t;
- the action is the command in force at t: the latest one captured at or before t.
The grid runs from the first time every stream has data to the last such time.
"""

from __future__ import annotations

import numpy as np


def grid(first_ns: list[int], last_ns: list[int], fps: float) -> np.ndarray:
    """Tick times (ns) from the latest first sample to the earliest last sample."""
    start, end = max(first_ns), min(last_ns)
    if end < start:
        return np.zeros(0, dtype=np.int64)
    n = int((end - start) * fps // 1_000_000_000) + 1
    return start + (np.arange(n, dtype=np.int64) * 1_000_000_000 / fps).astype(np.int64)


def latest(stamps: np.ndarray, ticks: np.ndarray) -> np.ndarray:
    """For each tick, the index of the last stamp at or before it (0 if none)."""
    return np.clip(np.searchsorted(stamps, ticks, side="right") - 1, 0, len(stamps) - 1)


def _bracket(stamps: np.ndarray, ticks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    right = np.clip(np.searchsorted(stamps, ticks, side="right"), 1, len(stamps) - 1)
    left = right - 1
    span = (stamps[right] - stamps[left]).astype(float)
    w = np.clip(np.where(span > 0, (ticks - stamps[left]) / np.where(span > 0, span, 1), 0), 0, 1)
    return left, right, w


def linear(stamps: np.ndarray, values: np.ndarray, ticks: np.ndarray) -> np.ndarray:
    """values (N x D) interpolated linearly at ticks."""
    if len(stamps) == 1:
        return np.repeat(values[:1], len(ticks), axis=0)
    left, right, w = _bracket(stamps, ticks)
    return values[left] + (values[right] - values[left]) * w[:, None]


def angles(stamps: np.ndarray, values: np.ndarray, ticks: np.ndarray) -> np.ndarray:
    """Angles (N x D, radians) interpolated the short way round, wrapped to [-pi, pi)."""
    if len(stamps) == 1:
        return np.repeat(values[:1], len(ticks), axis=0)
    left, right, w = _bracket(stamps, ticks)
    delta = (values[right] - values[left] + np.pi) % (2 * np.pi) - np.pi
    return (values[left] + delta * w[:, None] + np.pi) % (2 * np.pi) - np.pi


def slerp(stamps: np.ndarray, quats_wxyz: np.ndarray, ticks: np.ndarray) -> np.ndarray:
    """Unit quaternions (N x 4, w x y z) interpolated by slerp, sign kept continuous."""
    q = quats_wxyz / np.linalg.norm(quats_wxyz, axis=1, keepdims=True)
    if len(stamps) == 1:
        return np.repeat(q[:1], len(ticks), axis=0)
    left, right, w = _bracket(stamps, ticks)
    a, b = q[left], q[right]
    dot = np.sum(a * b, axis=1)
    b = np.where(dot[:, None] < 0, -b, b)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-6
    sin = np.where(small, 1.0, np.sin(theta))
    wa = np.where(small, 1 - w, np.sin((1 - w) * theta) / sin)
    wb = np.where(small, w, np.sin(w * theta) / sin)
    out = a * wa[:, None] + b * wb[:, None]
    return out / np.linalg.norm(out, axis=1, keepdims=True)
