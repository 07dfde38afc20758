"""The PNG report of one episode: trajectories with events, a contact sheet, sync figures."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from teledemo.schemas.recorded import camera_topics, image_jpeg

EVENT_COLORS = {"start": "tab:green", "stop": "tab:red", "discard": "tab:gray",
                "label": "tab:purple", "reset": "tab:orange"}  # fmt: skip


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


def read_episode(path: Path) -> dict:
    """The JSON streams, events, camera JPEGs and metadata of one episode."""
    json_rows: dict[str, list[tuple[int, dict]]] = {}
    jpegs: dict[str, list[tuple[int, bytes]]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        cameras = camera_topics(summary.schemas, summary.channels) if summary else set()
        for _schema, channel, message in reader.iter_messages():
            if channel.topic in cameras:
                jpegs.setdefault(channel.topic, []).append((message.publish_time, message.data))
            elif channel.message_encoding == "json":
                json_rows.setdefault(channel.topic, []).append(
                    (message.publish_time, json.loads(message.data))
                )
    return {"json": json_rows, "jpegs": jpegs, "metadata": metadata.get("episode", {})}


def _frames(jpegs: list[tuple[int, bytes]], columns: int) -> list[tuple[int, np.ndarray]]:
    import cv2

    picks = np.linspace(0, len(jpegs) - 1, min(columns, len(jpegs))).astype(int)
    out = []
    for i in picks:
        stamp, data = jpegs[i]
        jpeg = image_jpeg(data)
        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        if img is not None:
            out.append((stamp, img[:, :, ::-1]))
    return out


def write_report(path: Path, out: Path, columns: int = 6) -> Path:
    """Draw the report of episode `path` into PNG `out`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = read_episode(path)
    meta = ep["metadata"]
    rows = ep["json"]
    starts = [t for topic in rows for t, _ in rows[topic]] + [
        t for frames in ep["jpegs"].values() for t, _ in frames
    ]
    t0 = int(meta.get("start_stamp_ns") or 0) or (min(starts) if starts else 0)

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
        ("command", command, ("ee_delta", "gripper", "base_velocity", "joint_delta")),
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

    sheets = {cam: _frames(frames, columns) for cam, frames in sorted(ep["jpegs"].items())}
    sync = json.loads(meta.get("sync", "{}") or "{}")
    reasons = json.loads(meta.get("flag_reasons", "[]") or "[]")

    n_plot, n_cam = len(plots), len(sheets)
    heights = [2.2] * n_plot + [1.9] * n_cam + [0.5 + 0.3 * (len(sync) + len(reasons) + 2)]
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
    for j, (cam, frames) in enumerate(sheets.items()):
        ax = fig.add_subplot(grid[n_plot + j])
        if frames:
            h = min(img.shape[0] for _, img in frames)
            tiles = [img[:h] for _, img in frames]
            ax.imshow(np.hstack(tiles))
            w = tiles[0].shape[1]
            for k, (stamp, _img) in enumerate(frames):
                ax.text(k * w + 8, 20, f"{(stamp - t0) / 1e9:.2f} s", color="white", fontsize=9,
                        bbox={"facecolor": "black", "alpha": 0.5, "pad": 1})  # fmt: skip
        ax.set_title(cam, fontsize=9, loc="left")
        ax.axis("off")
    ax = fig.add_subplot(grid[-1])
    ax.axis("off")
    header = f"{'stream':<22}{'frames':>8}{'rate Hz':>9}{'dropped':>9}{'max gap s':>11}"
    header += f"{'skew mean':>11}{'p99':>8}{'max ms':>8}"
    lines = ["sync report", header]
    for topic, r in sorted(sync.items()):
        skew = (
            f"{r['skew_mean_ms']:>11.2f}{r['skew_p99_ms']:>8.2f}{r['skew_max_ms']:>8.2f}"
            if "skew_mean_ms" in r
            else ""
        )
        lines.append(
            f"{topic:<22}{r['frames']:>8}{r['rate_hz']:>9.2f}{r['dropped']:>9}"
            f"{r['max_interval_s']:>11.3f}{skew}"
        )
    lines += [f"FLAG: {reason}" for reason in reasons] or ["not flagged"]
    ax.text(0, 1, "\n".join(lines), family="monospace", fontsize=9, va="top")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out
