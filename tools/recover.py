"""teledemo recover: turn unfinished episodes (a killed logger, a power cut, a full disk)
into valid MCAP episodes.

The logger writes `episode_NNNNNN.mcap.part` in whole, fsynced chunks, so everything up to
the last chunk on disk can be read back. recover copies every record of every complete
chunk into a new `episode_NNNNNN.mcap` (with its summary and index, so Foxglove and
`make_reader` open it), adds the episode metadata with `recovered: true` and the sync
report, checks the new file reads back, and only then removes the .part file.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import sys
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from teledemo.common import episode_file
from teledemo.common.clock import clock_report, tracks_from_recorded
from teledemo.common.sync import SyncThresholds, sync_report
from teledemo.schemas import recorded, topics


class RecoverError(Exception):
    pass


def _records(f) -> tuple[list, str]:
    """Every record of each complete chunk, in order; and why reading stopped."""
    out = []
    try:
        for record in StreamReader(f, emit_chunks=True, validate_crcs=True).records:
            if isinstance(record, Chunk):
                out += breakup_chunk(record, validate_crc=True)
            else:
                out.append(record)
    except (McapError, EOFError, ValueError, KeyError, OSError) as exc:
        return out, f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    except Exception as exc:  # lz4 and struct errors on a torn chunk
        return out, f"{type(exc).__name__}: {exc}"
    return out, "end of file"


def recover(part: Path, thresholds: SyncThresholds | None = None) -> dict:
    """Write part's readable content as a finished episode; returns what was saved."""
    name = episode_file.parse(part.name)
    if name is None or not name.part:
        raise RecoverError(f"{part}: not an unfinished episode (episode_NNNNNN.mcap[.REASON].part)")
    index, reason = name.index, name.reason or "crash"
    final = part.with_name(episode_file.episode_name(index))
    if final.exists():
        raise RecoverError(f"{part}: {final.name} already exists; not overwritten")
    with open(part, "rb") as f:
        try:  # the logger holds a lock on the episode it is writing
            fcntl.flock(f.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RecoverError(f"{part}: a running logger is recording it") from None
        records, stopped = _records(f)
    schemas = {r.id: r for r in records if isinstance(r, Schema)}
    channels = {r.id: r for r in records if isinstance(r, Channel)}
    metadata = {r.name: dict(r.metadata) for r in records if isinstance(r, Metadata)}
    messages = [r for r in records if isinstance(r, Message) and r.channel_id in channels]
    if not messages:
        raise RecoverError(f"{part}: no complete chunk to recover ({stopped})")

    tmp = part.with_name(final.name + ".recovering")
    counts: dict[str, int] = {}
    streams: dict[str, tuple[list[int], list[int], list[int]]] = {}
    loop: tuple[list[float], list[int]] = ([], [])
    clock_bodies: list[dict] = []
    image_topics = recorded.camera_topics(schemas, channels)
    state_mcap = recorded.mcap_topic(topics.ROBOT_STATE)
    with open(tmp, "wb") as out:
        writer = Writer(out, compression=CompressionType.LZ4)
        writer.start(profile="", library="teledemo recover")
        schema_ids = {
            sid: writer.register_schema(name=s.name, encoding=s.encoding, data=s.data)
            for sid, s in schemas.items()
        }
        channel_ids = {
            cid: writer.register_channel(
                topic=c.topic,
                message_encoding=c.message_encoding,
                schema_id=schema_ids.get(c.schema_id, 0),
                metadata=dict(c.metadata),
            )
            for cid, c in channels.items()
        }
        for m in messages:
            writer.add_message(
                channel_id=channel_ids[m.channel_id],
                log_time=m.log_time,
                publish_time=m.publish_time,
                data=m.data,
                sequence=m.sequence,
            )
            topic = channels[m.channel_id].topic
            counts[topic] = counts.get(topic, 0) + 1
            if topic in image_topics or topic == state_mcap:
                stamps, seqs, recvs = streams.setdefault(topic.lstrip("/"), ([], [], []))
                stamps.append(m.publish_time)
                seqs.append(m.sequence)
                recvs.append(m.log_time)
            if topic == state_mcap:
                try:
                    state = json.loads(m.data)
                except ValueError:
                    continue  # copied as it is; only its loop timing is left out
                if "loop_lateness_ms" in state:  # older files do not carry it
                    loop[0].append(state["loop_lateness_ms"])
                    loop[1].append(state["loop_missed_deadlines"])
            elif topic.startswith(episode_file.CLOCK_TOPICS):
                clock_bodies.append(json.loads(m.data))
        cameras = sorted(t.lstrip("/") for t in image_topics)
        thresholds = thresholds or SyncThresholds()
        machines = {c.topic.lstrip("/"): c.metadata.get("machine", "") for c in channels.values()}
        clocks = tracks_from_recorded(clock_bodies)
        sync, flags = sync_report(
            streams, cameras, topics.ROBOT_STATE, thresholds, None, machines, clocks, loop
        )
        clock, clock_flags = clock_report(clocks, thresholds.max_clock_offset_ms)
        flags += clock_flags
        first = min(m.log_time for m in messages)
        last = max(m.log_time for m in messages)
        start = metadata.get("episode_start", {})
        meta = {
            **start,
            **metadata.get("episode", {}),
            "index": str(index),
            "success": metadata.get("episode", {}).get("success", "unknown"),
            "end_time_ns": str(last),
            "duration_s": f"{(last - int(start.get('start_time_ns', first))) / 1e9:.3f}",
            "message_counts": json.dumps(counts, sort_keys=True),
            "sync": json.dumps(sync, sort_keys=True),
            "clock": json.dumps(clock, sort_keys=True),
            "flagged": "true",
            "flag_reasons": json.dumps([f"recovered after {reason}", *flags]),
            "ended_by": reason,
            "recovered": "true",
            "recovered_stop": stopped,
        }
        for name, data in metadata.items():
            if name not in ("episode", "episode_start"):
                writer.add_metadata(name, data)
        writer.add_metadata("episode", meta)
        writer.finish()
        out.flush()
        os.fsync(out.fileno())
    try:  # read it back before the original goes
        with episode_file.EpisodeFile(tmp) as copy:
            n = sum(1 for _ in copy.messages(log_time_order=False))
    except episode_file.EpisodeFileError as exc:
        tmp.unlink()
        raise RecoverError(f"{part}: the recovered copy does not read back: {exc}") from exc
    if n != len(messages):
        tmp.unlink()
        raise RecoverError(f"{part}: the recovered copy reads back {n} of {len(messages)}")
    os.rename(tmp, final)
    part.unlink()
    dir_fd = os.open(final.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return {
        "part": str(part),
        "path": str(final),
        "messages": len(messages),
        "camera_frames": sum(counts.get(t, 0) for t in image_topics),
        "span_s": round((last - first) / 1e9, 3),
        "stopped_at": stopped,
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "path", help="an unfinished episode (episode_NNNNNN.mcap.part), or a data folder"
    )
    parser.add_argument("--json", action="store_true", help="print machine-readable JSON")


def run(args: argparse.Namespace) -> int:
    path = Path(args.path)
    if path.is_dir():
        parts = episode_file.unfinished(path)
        if not parts:
            print(f"{path}: no unfinished episodes", file=sys.stderr)
            return 0
    elif path.is_file():
        parts = [path]
    else:
        print(f"error: {path}: no such file or folder", file=sys.stderr)
        return 1
    results, status = [], 0
    for part in parts:
        try:
            result = recover(part)
        except (RecoverError, OSError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            status = 1
            continue
        results.append(result)
        if not args.json:
            print(
                f"recovered {result['messages']} messages ({result['camera_frames']} camera "
                f"frames, {result['span_s']:.2f} s) from {part.name} into {result['path']}"
            )
    if args.json:
        print(json.dumps(results, indent=2))
    return status
