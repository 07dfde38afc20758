"""The PNG report of one episode: trajectories with events, a contact sheet, sync figures."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from teledemo.common.episode_file import EpisodeFile, EpisodeFileError
from teledemo.schemas.recorded import JSON_ENCODING

EVENT_COLORS = {"start": "tab:green", "stop": "tab:red", "discard": "tab:gray",
                "label": "tab:purple", "reset": "tab:orange"}  # fmt: skip


def sync_lines(sync: dict) -> list[str]:
    """The sync report as a table: one row per stream, then its latency, gaps, stalls."""
    lines = [
        f"sync: {'stream':<20}{'frames':>7}{'rate Hz':>9}{'dropped':>8}{'max gap s':>10}"
        f"{'skew mean/p99/max ms':>23}"
    ]
    for topic, r in sorted(sync.items()):
        skew = (
            f"{r['skew_mean_ms']:.2f} / {r['skew_p99_ms']:.2f} / {r['skew_max_ms']:.2f}"
            if "skew_mean_ms" in r
            else ""
        )
        lines.append(
            f"      {topic:<20}{r['frames']:>7}{r['rate_hz']:>9.2f}{r['dropped']:>8}"
            f"{r['max_interval_s']:>10.3f}{skew:>23}"
        )
        if "corrected_skew_mean_ms" in r:
            lines.append(
                f"      {'':<20}on the launcher's clock ({r.get('machine') or 'its machine'}): "
                f"skew {r['corrected_skew_mean_ms']:.2f} / {r['corrected_skew_p99_ms']:.2f} / "
                f"{r['corrected_skew_max_ms']:.2f} ms"
            )
        if "latency_p50_ms" in r:
            lines.append(
                f"      {'':<20}latency p50/p99/max {r['latency_p50_ms']:.1f} / "
                f"{r['latency_p99_ms']:.1f} / {r['latency_max_ms']:.1f} ms"
            )
        if loop := r.get("loop"):
            lines.append(
                f"      {'':<20}control loop lateness p50/p99/max {loop['lateness_p50_ms']:.2f} / "
                f"{loop['lateness_p99_ms']:.2f} / {loop['lateness_max_ms']:.2f} ms, "
                f"{loop['missed_deadlines']} missed deadlines"
            )
        for kind, spans in (("gap", r.get("gaps", [])), ("stall", r.get("stalls", []))):
            for start, length in spans:
                lines.append(f"      {'':<20}{kind} of {length:.2f} s at {start:.2f} s")
    return lines


def _series(rows: list[tuple[float, dict]], field: str) -> tuple[np.ndarray, np.ndarray] | None:
    """Time and values of one numeric (scalar or array) field; None when absent or flat."""
    times, values = [], []
    for t, body in rows:
        value = body.get(field)
        if value is None or value == []:
            continue
        times.append(t)
        values.append(np.atleast_1d(np.asarray(value, dtype=float)))
    if not values or len({v.shape for v in values}) != 1:
        return None
    data = np.vstack(values)
    if not np.any(np.nan_to_num(data) != 0):
        return None
    return np.asarray(times), data


def _axes_series(rows: list[tuple[float, dict]]) -> dict[str, tuple[list, list]]:
    out: dict[str, tuple[list, list]] = {}
    for t, body in rows:
        for name, value in (body.get("axes") or {}).items():
            ts, vs = out.setdefault(name, ([], []))
            ts.append(t)
            vs.append(value)
    return out


CONTROL_COLORS = {"human": "tab:orange", "paused": "tab:gray"}
"""Spans of the timeline where the policy was not in control (a rig with a policy)."""


def control_spans(rows: list[tuple[float, dict]]) -> list[tuple[float, float, str]]:
    """(start, end, source) of each run of one control source (control/source), in time
    order; the last runs to the last message."""
    spans: list[tuple[float, float, str]] = []
    for t, body in sorted(rows, key=lambda r: r[0]):
        source = body.get("source", "?")
        if spans and spans[-1][2] == source:
            spans[-1] = (spans[-1][0], t, source)
        else:
            if spans:
                spans[-1] = (spans[-1][0], t, spans[-1][2])
            spans.append((t, t, source))
    return spans


def control_line(spans: list[tuple[float, float, str]]) -> str:
    """What the control spans say: the takeovers and the share of time a human had it."""
    total = sum(end - start for start, end, _ in spans)
    human = sum(end - start for start, end, s in spans if s == "human")
    takeovers = sum(
        1 for a, b in zip(spans, spans[1:], strict=False) if a[2] == "policy" and b[2] == "human"
    )
    share = f"{100 * human / total:.0f}%" if total else "-"
    return f"control: {takeovers} takeover(s) from the policy, human in control {share} of the time"


def read_episode(ep: EpisodeFile) -> dict:
    """The JSON streams and metadata of one episode."""
    json_topics = [c.topic for c in ep.channels.values() if c.message_encoding == JSON_ENCODING]
    return {"json": ep.json_rows(json_topics), "metadata": ep.episode}


def start_stamp(ep: EpisodeFile) -> int:
    """Where an episode's time axis starts: the operator's start as stamped at its source,
    or (older files) the first camera frame."""
    start = ep.episode or ep.metadata.get("episode_start", {})
    if int(start.get("start_stamp_ns") or 0):
        return int(start["start_stamp_ns"])
    return min((f.stamp_ns for f in ep.frames()), default=0)


def camera_rows(
    ep: EpisodeFile, t0: int, columns: int = 6, width: int = 320
) -> dict[str, np.ndarray]:
    """Camera topic -> one BGR image of `columns` of its frames, evenly spread over the
    episode, each `width` pixels wide and labelled with its time since t0."""
    import cv2

    frames: dict[str, list] = {}
    for frame in ep.frames():
        frames.setdefault(frame.topic, []).append(frame)
    rows = {}
    for topic in sorted(frames):
        picks = frames[topic]
        tiles = []
        for i in np.linspace(0, len(picks) - 1, min(columns, len(picks))).astype(int):
            frame = picks[i]
            img = cv2.imdecode(np.frombuffer(frame.jpeg, np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                continue  # a torn frame: the others still show
            img = cv2.resize(img, (width, width * img.shape[0] // img.shape[1]))
            label = f"{frame.camera}  t={(frame.stamp_ns - t0) / 1e9:.2f}s"
            cv2.putText(img, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3)
            cv2.putText(img, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
            tiles.append(img)
        if tiles:
            height = min(t.shape[0] for t in tiles)
            rows[topic] = np.hstack([t[:height] for t in tiles])
    return rows


def write_contact_sheet(path: Path, out: Path, columns: int = 6, width: int = 320) -> Path:
    """A PNG with `columns` frames of each camera, evenly spread over the episode."""
    import cv2

    with EpisodeFile(path) as ep:
        rows = camera_rows(ep, start_stamp(ep), columns, width)
    if not rows:
        raise EpisodeFileError(f"{path}: no camera frames to show")
    wide = max(row.shape[1] for row in rows.values())  # a camera with fewer frames
    sheet = np.vstack(
        [np.pad(row, ((0, 0), (0, wide - row.shape[1]), (0, 0))) for row in rows.values()]
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), sheet):
        raise EpisodeFileError(f"{out}: could not write the contact sheet")
    return out


def write_report(path: Path, out: Path, columns: int = 6) -> Path:
    """Draw the report of episode `path` into PNG `out`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with EpisodeFile(path) as ep:
        data = read_episode(ep)
        t0 = start_stamp(ep)
        sheets = camera_rows(ep, t0, columns)
    meta = data["metadata"]
    rows = data["json"]

    def rel(topic: str) -> list[tuple[float, dict]]:
        return [((t - t0) / 1e9, body) for t, body in rows.get(topic, [])]

    state, command = rel("/robot/state"), rel("/robot/command")
    inputs = {t: rel(t) for t in rows if t.startswith("/input/")}
    # The operator's requests: on /episode/request, or /episode/control in recordings
    # made before episode control had replies (EpisodeControl version 1).
    events = [
        (t, b.get("action", "?"), b.get("success"))
        for t, b in rel("/episode/request") + rel("/episode/control")
    ]

    plots: list[tuple[str, list[tuple[str, np.ndarray, np.ndarray]]]] = []
    for title, source, fields in (
        ("robot state", state, ("ee_pos", "gripper", "base_pose")),
        ("joint positions (rad)", state, ("joint_pos",)),
        # velocities, or per-tick deltas in recordings of message set 3 and before
        (
            "command",
            command,
            (
                "ee_velocity",
                "ee_delta",
                "gripper",
                "base_velocity",
                "joint_velocity",
                "joint_delta",
            ),
        ),  # fmt: skip
    ):
        lines = []
        for field in fields:
            series = _series(source, field)
            if series is None:
                continue
            times, data = series
            for k in range(data.shape[1]):
                label = field if data.shape[1] == 1 else f"{field}[{k}]"
                lines.append((label, times, data[:, k]))
        if lines:
            plots.append((title, lines))
    for topic, source in sorted(inputs.items()):
        axes = _axes_series(source)
        lines = [(name, np.asarray(ts), np.asarray(vs)) for name, (ts, vs) in sorted(axes.items())]
        if lines:
            plots.append((f"input {topic}", lines))

    sync = json.loads(meta.get("sync", "{}") or "{}")
    reasons = json.loads(meta.get("flag_reasons", "[]") or "[]")
    spans = control_spans(rel("/control/source"))

    n_plot, n_cam = len(plots), len(sheets)
    text = sync_lines(sync) if sync else ["sync: no report"]
    text += [f"FLAG: {reason}" for reason in reasons] or ["not flagged"]
    if spans:
        text.append(control_line(spans))
    heights = [2.2] * n_plot + [1.9] * n_cam + [0.5 + 0.2 * len(text)]
    fig = plt.figure(figsize=(15, sum(heights)), layout="constrained")
    grid = fig.add_gridspec(len(heights), 1, height_ratios=heights)
    title = (
        f"{path.name}   task: {meta.get('task', '?')!r}   success: {meta.get('success', '?')}   "
        f"duration: {meta.get('duration_s', '?')} s   seed: {meta.get('scene_seed', '?')}"
    )
    fig.suptitle(title + ("   FLAGGED" if meta.get("flagged") == "true" else ""), fontsize=12)
    first_ax = None
    for i, (name, lines) in enumerate(plots):
        ax = fig.add_subplot(grid[i], sharex=first_ax)
        first_ax = first_ax or ax
        for label, times, values in lines:
            ax.plot(times, values, label=label, linewidth=1)
        for start, end, source in spans:  # the operator's corrections, shaded
            if source in CONTROL_COLORS:
                ax.axvspan(start, end, color=CONTROL_COLORS[source], alpha=0.18, linewidth=0)
                if i == 0:
                    ax.annotate(source, (start, 0.02), xycoords=("data", "axes fraction"),
                                fontsize=8, color=CONTROL_COLORS[source])  # fmt: skip
        for t, action, success in events:
            ax.axvline(t, color=EVENT_COLORS.get(action, "k"), linestyle="--", linewidth=1)
            if i == 0:
                text = action + ("" if success is None else f" ({'ok' if success else 'fail'})")
                ax.annotate(text, (t, 1.0), xycoords=("data", "axes fraction"), fontsize=8,
                            rotation=90, va="top", ha="right")  # fmt: skip
        ax.set_ylabel(name, fontsize=9)
        ax.legend(loc="upper left", fontsize=7, ncol=min(len(lines), 8), framealpha=0.6)
        ax.grid(alpha=0.3)
    if first_ax is not None:
        first_ax.figure.axes[n_plot - 1].set_xlabel("time since start (s, capture stamps)")
    for j, (cam, sheet) in enumerate(sheets.items()):
        ax = fig.add_subplot(grid[n_plot + j])
        ax.imshow(sheet[:, :, ::-1])
        ax.set_title(cam, fontsize=9, loc="left")
        ax.axis("off")
    ax = fig.add_subplot(grid[-1])
    ax.axis("off")
    ax.text(0, 1, "\n".join(text), family="monospace", fontsize=9, va="top")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out
