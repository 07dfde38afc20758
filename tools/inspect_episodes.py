"""teledemo inspect: what is in an episode file, or in every episode of a data folder.

Reads only MCAP records (no message decoding), so it is fast even on large episodes:
topics, message counts, rates, duration, metadata, and for each camera the largest gap
between consecutive frames by capture time (publish time).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader

from teledemo.schemas.recorded import IMAGE_SCHEMA


class InspectError(Exception):
    pass


def summarize(path: Path) -> dict:
    """Facts about one finished episode file."""
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                raise InspectError(f"{path}: no summary section (unfinished episode?)")
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            times: dict[str, list[int]] = {}
            first = last = None
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                times.setdefault(channel.topic, []).append(message.publish_time)
                first = message.log_time if first is None else min(first, message.log_time)
                last = message.log_time if last is None else max(last, message.log_time)
    except (OSError, McapError, ValueError) as exc:
        raise InspectError(f"{path}: not a readable MCAP file: {exc}") from exc
    image_topics = {
        ch.topic
        for ch in summary.channels.values()
        if summary.schemas.get(ch.schema_id)
        and summary.schemas[ch.schema_id].name == IMAGE_SCHEMA.name
    }
    duration = (last - first) / 1e9 if first is not None else 0.0
    topics = {}
    for topic in sorted(times):
        stamps = sorted(times[topic])
        span = (stamps[-1] - stamps[0]) / 1e9 if len(stamps) > 1 else 0.0
        entry = {
            "count": len(stamps),
            "rate_hz": round((len(stamps) - 1) / span, 3) if span > 0 else 0.0,
        }
        if topic in image_topics:
            gaps = [(b - a) / 1e9 for a, b in zip(stamps, stamps[1:], strict=False)]
            entry["max_gap_s"] = round(max(gaps), 6) if gaps else 0.0
        topics[topic] = entry
    episode = metadata.get("episode", {})
    for key in ("message_counts", "dropped", "cameras"):
        if key in episode:
            try:
                episode[key] = json.loads(episode[key])
            except json.JSONDecodeError:
                pass
    return {
        "path": str(path),
        "duration_s": round(duration, 3),
        "message_count": sum(t["count"] for t in topics.values()),
        "topics": topics,
        "cameras": sorted(image_topics),
        "metadata": metadata,
    }


def contact_sheet(path: Path, out: Path, columns: int = 6, width: int = 320) -> Path:
    """A PNG with `columns` frames of each camera, evenly spread over the episode."""
    import cv2
    import numpy as np
    from mcap_protobuf.decoder import DecoderFactory

    jpegs: dict[str, list[tuple[int, bytes]]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        cameras = [
            ch.topic
            for ch in (summary.channels.values() if summary else [])
            if summary.schemas.get(ch.schema_id)
            and summary.schemas[ch.schema_id].name == IMAGE_SCHEMA.name
        ]
        for _schema, channel, message, image in reader.iter_decoded_messages(topics=cameras):
            jpegs.setdefault(channel.topic, []).append((message.publish_time, image.data))
    if not jpegs:
        raise InspectError(f"{path}: no camera frames to show")
    t0 = min(v[0][0] for v in jpegs.values())
    rows = []
    for topic in sorted(jpegs):
        frames = jpegs[topic]
        tiles = []
        for i in np.linspace(0, len(frames) - 1, columns).astype(int):
            stamp, data = frames[i]
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            img = cv2.resize(img, (width, width * img.shape[0] // img.shape[1]))
            label = f"{topic}  t={(stamp - t0) / 1e9:.2f}s"
            cv2.putText(img, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3)
            cv2.putText(img, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
            tiles.append(img)
        rows.append(np.hstack(tiles))
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), np.vstack(rows)):
        raise InspectError(f"{out}: could not write the contact sheet")
    return out


def episode_files(path: Path) -> list[Path]:
    if path.is_dir():
        return sorted(path.glob("episode_*.mcap"))
    if path.is_file():
        return [path]
    raise InspectError(f"{path}: no such file or folder")


def format_text(info: dict) -> str:
    meta = info["metadata"].get("episode", {})
    lines = [
        f"{info['path']}",
        f"  episode {meta.get('index', '?')}  task: {meta.get('task', '')!r}  "
        f"success: {meta.get('success', 'unknown')}  duration: {info['duration_s']:.2f} s  "
        f"messages: {info['message_count']}",
        f"  {'topic':<28}{'count':>8}{'rate Hz':>10}{'max gap s':>11}",
    ]
    for topic, t in info["topics"].items():
        gap = f"{t['max_gap_s']:>11.3f}" if "max_gap_s" in t else ""
        lines.append(f"  {topic:<28}{t['count']:>8}{t['rate_hz']:>10.2f}{gap}")
    for key, value in meta.items():
        if key not in ("index", "task", "success"):
            text = json.dumps(value) if isinstance(value, (dict, list)) else value
            lines.append(f"  {key}: {text}")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", help="an episode .mcap file, or a data folder of episodes")
    parser.add_argument("--json", action="store_true", help="print machine-readable JSON")
    parser.add_argument(
        "--contact-sheet",
        metavar="OUT",
        help="also draw frames of every camera: OUT is a .png for one episode file, "
        "or a folder that gets one episode_NNNNNN.png per episode",
    )


def run(args: argparse.Namespace) -> int:
    try:
        files = episode_files(Path(args.path))
        infos = [summarize(p) for p in files]
    except InspectError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if not infos:
        print(f"error: {args.path}: no episode_*.mcap files", file=sys.stderr)
        return 1
    unfinished = (
        sorted(Path(args.path).glob("episode_*.mcap.part")) if Path(args.path).is_dir() else []
    )
    if args.json:
        out = infos[0] if Path(args.path).is_file() else {"episodes": infos}
        print(json.dumps(out, indent=2))
    else:
        print("\n\n".join(format_text(i) for i in infos))
    for p in unfinished:
        print(f"warning: unfinished episode {p} (not inspected)", file=sys.stderr)
    if args.contact_sheet:
        out = Path(args.contact_sheet)
        try:
            for f in files:
                target = out if Path(args.path).is_file() else out / f"{f.name.split('.')[0]}.png"
                print(f"contact sheet: {contact_sheet(f, target)}", file=sys.stderr)
        except InspectError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
    return 0
