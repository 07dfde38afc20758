"""logger: records every topic of the rig into one MCAP file per episode.

Between an episode's start and stop it writes each message with log time = receive time,
publish time = the source's stamp_ns and sequence = seq, in Foxglove-decodable channels
(schemas/recorded.py). The file is `episode_NNNNNN.mcap.part` while open, and is renamed
to `episode_NNNNNN.mcap` once finished and fsynced. Stopping only writes the last chunk
and the summary, so the next episode can start at once.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import socket
import struct
import time
from pathlib import Path

from mcap.writer import CompressionType, Writer

from teledemo.common import node as node_lib
from teledemo.common.bus import SubMaster, TopicStats
from teledemo.common.codec import Message
from teledemo.schemas import (
    SCHEMA_VERSION,
    CameraFrame,
    EpisodeControl,
    EpisodeStatus,
    RobotStatus,
    recorded,
    topics,
)

EPISODE_RE = re.compile(r"^episode_(\d{6})\.mcap(\.part)?$")


@dataclasses.dataclass
class LoggerConfig:
    """Episode recorder: where, how big the chunks are, how many episodes at most."""

    data_dir: str = ""
    """Empty uses the rig's data_dir."""
    max_episodes: int = 0
    """Refuse to start an episode once this many are saved in this run; 0 is no limit."""
    chunk_size: int = 1 << 20
    """MCAP chunk size. The open chunk lives in memory until it is full, so a killed
    logger loses at most this much of the open episode (1 MiB: about 0.3 s of two
    cameras); crash recovery proper comes with `teledemo recover`."""
    flush_interval_s: float = 0.5
    """How often written chunks are pushed from Python's buffer to the OS."""
    status_interval_s: float = 1.0
    late_window_s: float = 0.3
    """After a stop, how long messages captured before it are still taken into the
    episode (frames on their way from a camera running behind)."""


CONFIG_CLASS = LoggerConfig


def episode_name(index: int, part: bool = False) -> str:
    return f"episode_{index:06d}.mcap" + (".part" if part else "")


def next_index(data_dir: Path) -> int:
    """One past the highest index in the folder, finished or not."""
    indices = [int(m.group(1)) for p in data_dir.iterdir() if (m := EPISODE_RE.match(p.name))]
    return max(indices, default=-1) + 1


class Episode:
    """One open MCAP episode file."""

    def __init__(self, data_dir: Path, task: str, rig: dict, chunk_size: int):
        index = next_index(data_dir)
        while True:  # O_EXCL: two loggers on one folder never share an index
            part = data_dir / episode_name(index, part=True)
            try:
                fd = os.open(part, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
                break
            except FileExistsError:
                index += 1
        self.index = index
        self.part_path = part
        self.final_path = data_dir / episode_name(index)
        self.file = os.fdopen(fd, "wb")
        self.task = task
        self.rig = rig
        self.success: bool | None = None
        self.start_ns = time.time_ns()
        self.end_ns = 0
        self.start_stamp_ns = 0
        self.stop_stamp_ns = 0
        self.scene_seed = -1
        self.success_source = ""
        self.finish_at = 0.0
        self.ended_by = "stop"
        self.drops_at_start: dict[str, int] = {}
        self.drops: dict[str, int] = {}
        self.write_errors: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self.cameras: dict[str, dict] = {}
        self.writer = Writer(self.file, chunk_size=chunk_size, compression=CompressionType.LZ4)
        self.writer.start(profile="", library="teledemo")
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}

    def _channel(self, topic: str, msg: Message) -> int:
        channel = self._channels.get(topic)
        if channel is not None:
            return channel
        if isinstance(msg, CameraFrame):
            schema_key = recorded.IMAGE_SCHEMA.name
            if schema_key not in self._schemas:
                self._schemas[schema_key] = self.writer.register_schema(
                    name=recorded.IMAGE_SCHEMA.name,
                    encoding=recorded.IMAGE_SCHEMA.encoding,
                    data=recorded.IMAGE_SCHEMA.data,
                )
            encoding = "protobuf"
        else:
            schema_key = f"teledemo.{msg.SCHEMA}"
            if schema_key not in self._schemas:
                self._schemas[schema_key] = self.writer.register_schema(
                    name=schema_key, encoding="jsonschema", data=recorded.json_schema(type(msg))
                )
            encoding = recorded.JSON_ENCODING
        channel = self.writer.register_channel(
            topic=recorded.mcap_topic(topic),
            message_encoding=encoding,
            schema_id=self._schemas[schema_key],
            metadata={"src": msg.src, "teledemo_schema": msg.SCHEMA, "version": str(msg.VERSION)},
        )
        self._channels[topic] = channel
        return channel

    def write(self, topic: str, recv_ns: int, msg: Message) -> None:
        channel = self._channel(topic, msg)
        if isinstance(msg, CameraFrame):
            data = recorded.image_message(msg)
            if msg.camera not in self.cameras:
                fx, fy, cx, cy = (float(v) for v in msg.intrinsics)
                self.cameras[msg.camera] = {
                    "topic": recorded.mcap_topic(topic),
                    "width": msg.width,
                    "height": msg.height,
                    "fx": fx,
                    "fy": fy,
                    "cx": cx,
                    "cy": cy,
                }
        else:
            data = recorded.to_json(msg)
        self.writer.add_message(
            channel_id=channel,
            log_time=recv_ns,
            publish_time=msg.stamp_ns,
            data=data,
            sequence=msg.seq & 0xFFFFFFFF,
        )
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def flush(self) -> None:
        self.file.flush()

    def finish(self, drops: dict[str, int]) -> Path:
        end_ns = self.end_ns or time.time_ns()
        meta = {
            "index": str(self.index),
            "task": self.task,
            "success": {True: "true", False: "false", None: "unknown"}[self.success],
            "success_source": self.success_source or "none",
            "scene_seed": str(self.scene_seed),
            "start_time_ns": str(self.start_ns),
            "end_time_ns": str(end_ns),
            # The operator's start and stop as stamped at their source: messages are taken
            # in by receive time from the start, and by capture stamp up to the stop.
            "start_stamp_ns": str(self.start_stamp_ns),
            "stop_stamp_ns": str(self.stop_stamp_ns),
            "duration_s": f"{(end_ns - self.start_ns) / 1e9:.3f}",
            "schema_version": str(SCHEMA_VERSION),
            "message_counts": json.dumps(self.counts, sort_keys=True),
            "dropped": json.dumps(drops, sort_keys=True),
            "write_errors": json.dumps(self.write_errors, sort_keys=True),
            "cameras": json.dumps(self.cameras, sort_keys=True),
            "ended_by": self.ended_by,
            "host": socket.gethostname(),
            **self.rig,
        }
        self.writer.add_metadata("episode", meta)
        self.writer.finish()
        self.file.flush()
        os.fsync(self.file.fileno())
        self.file.close()
        os.rename(self.part_path, self.final_path)
        dir_fd = os.open(self.final_path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
        return self.final_path

    def discard(self) -> None:
        self.file.close()
        self.part_path.unlink(missing_ok=True)

    @property
    def duration_s(self) -> float:
        return ((self.end_ns or time.time_ns()) - self.start_ns) / 1e9


class Recorder:
    """The episode state machine: answers every control event with a status."""

    def __init__(self, node: node_lib.Node, cfg: LoggerConfig, sm: SubMaster):
        self.node = node
        self.cfg = cfg
        self.sm = sm
        self.data_dir = Path(cfg.data_dir or node.launch.data_dir).expanduser()
        self.data_dir.mkdir(parents=True, exist_ok=True)
        rig = node.launch.rig
        self.rig_meta = {
            "rig": rig.name,
            "robot_type": rig.robot_type,
            "operator": rig.operator,
        }
        self.episode: Episode | None = None
        self.closing: list[Episode] = []
        self.scene: RobotStatus | None = None  # the driver's latest: seed, task success
        self.kept = 0  # episodes saved in this run (discarded ones do not count)
        unfinished = sorted(p.name for p in self.data_dir.glob("episode_*.mcap.part"))
        if unfinished:
            node.log.warning(
                "unfinished episodes in %s (kept, not overwritten): %s",
                self.data_dir,
                ", ".join(unfinished),
            )

    def status(self, state: str, message: str = "", **kw: object) -> None:
        ep = self.episode
        fields = {
            "episode_index": ep.index if ep else -1,
            "path": str(ep.part_path) if ep else "",
            "task": ep.task if ep else "",
            "duration_s": ep.duration_s if ep else 0.0,
        } | kw
        self.node.pm.send(
            topics.EPISODE_STATUS, EpisodeStatus(state=state, message=message, **fields)
        )

    def _drops(self) -> dict[str, int]:
        stats: dict[str, TopicStats] = self.sm.stats
        return {t: s.dropped + s.overflow + s.invalid for t, s in stats.items()}

    def handle(self, ctl: EpisodeControl) -> None:
        action = ctl.action
        if action == "reset":
            return  # for the sim, not for us
        if action == "start":
            if self.episode:
                self.status("error", f"episode {self.episode.index} is already recording")
                return
            if self.cfg.max_episodes and self.kept + len(self.closing) >= self.cfg.max_episodes:
                self.status("error", f"episode limit reached ({self.cfg.max_episodes})")
                return
            task = ctl.task or self.node.launch.rig.task
            try:
                self.episode = Episode(self.data_dir, task, self.rig_meta, self.cfg.chunk_size)
            except OSError as exc:
                self.status("error", f"cannot create an episode in {self.data_dir}: {exc}")
                return
            self.episode.drops_at_start = self._drops()
            self.episode.scene_seed = self.scene.scene_seed if self.scene else -1
            self.episode.start_stamp_ns = ctl.stamp_ns
            self.node.log.info("recording episode %d: %s", self.episode.index, task)
            self.status("recording")
            return
        target = self.episode or (self.closing[-1] if self.closing and action == "label" else None)
        if target is None:
            self.status("error", f"{action}: no episode is recording")
            return
        if ctl.success is not None:
            target.success = ctl.success
            target.success_source = "operator"
        if action == "stop":
            self.stop(ctl.stamp_ns)
        elif action == "discard":
            self.episode = None
            target.discard()
            self.node.log.info("discarded episode %d", target.index)
            self.status("discarded", episode_index=target.index, path=str(target.part_path))
        elif action == "label":
            self.status("recording" if self.episode else "idle", f"labelled success={ctl.success}")

    def stop(self, stop_stamp_ns: int) -> None:
        """End the episode now; it stays open `late_window_s` more for messages captured
        before the stop that are still on their way, then it is finished. The next
        episode can start at once."""
        ep, self.episode = self.episode, None
        if ep is None:
            return
        now = self._drops()
        ep.drops = {t: n - ep.drops_at_start.get(t, 0) for t, n in now.items()}
        if ep.success is None and self.scene is not None and self.scene.task_success is not None:
            ep.success = self.scene.task_success  # pre-labelled by the scene
            ep.success_source = "scene"
        ep.end_ns = time.time_ns()
        ep.stop_stamp_ns = stop_stamp_ns or ep.end_ns
        ep.finish_at = time.monotonic() + self.cfg.late_window_s
        self.closing.append(ep)
        self.status("idle", f"episode {ep.index} stopped, finishing")

    def finish_due(self, force: bool = False) -> None:
        now = time.monotonic()
        for ep in [e for e in self.closing if force or now >= e.finish_at]:
            self.closing.remove(ep)
            self.finish(ep)

    def finish(self, ep: Episode) -> None:
        t0 = time.perf_counter()
        try:
            path = ep.finish({t: n for t, n in ep.drops.items() if n})
        except OSError as exc:
            self.node.log.error("episode %d could not be finished: %s", ep.index, exc)
            self.status("error", f"episode {ep.index} not finished, kept as {ep.part_path}: {exc}")
            return
        finalize_ms = (time.perf_counter() - t0) * 1000
        self.kept += 1
        self.node.log.info(
            "saved episode %d: %s (%.1f s, finalized in %.1f ms)",
            ep.index,
            path,
            ep.duration_s,
            finalize_ms,
        )
        self.status(
            "saved",
            episode_index=ep.index,
            path=str(path),
            task=ep.task,
            duration_s=ep.duration_s,
            finalize_ms=finalize_ms,
        )

    def dispatch(self, topic: str, recv_ns: int, msg: Message) -> None:
        """Record a message; handle it too if it is an episode control event. The event
        itself goes into the episode it opens or closes."""
        if isinstance(msg, RobotStatus):
            self.scene = msg
            if self.episode and self.episode.scene_seed < 0:
                self.episode.scene_seed = msg.scene_seed
        control = isinstance(msg, EpisodeControl) and topic == topics.EPISODE_CONTROL
        if control and msg.action == "start":
            self.handle(msg)
        self.record(topic, recv_ns, msg)
        if control and msg.action != "start":
            self.handle(msg)

    def record(self, topic: str, recv_ns: int, msg: Message) -> None:
        target = self.episode
        for ep in self.closing:  # captured before that episode's stop: it belongs there
            if msg.stamp_ns <= ep.stop_stamp_ns:
                target = ep
                break
        if target is None:
            return
        try:
            target.write(topic, recv_ns, msg)
        except (ValueError, TypeError, OverflowError, struct.error) as exc:
            target.write_errors[topic] = target.write_errors.get(topic, 0) + 1
            if target.write_errors[topic] == 1:
                self.node.log.warning("%s: message not recordable, dropped: %s", topic, exc)

    def shutdown(self) -> None:
        if self.episode:
            self.episode.ended_by = "shutdown"
            self.stop(time.time_ns())
        self.finish_due(force=True)


def main(argv: list[str] | None = None) -> None:
    node, cfg = node_lib.start("logger", LoggerConfig, argv)
    with node:  # closes the bus on any exit, exceptions included
        sm = SubMaster(node.bus, [], queued=["**"])
        rec = Recorder(node, cfg, sm)
        node.log.info("recording into %s", rec.data_dir.resolve())
        next_flush = next_status = 0.0
        try:
            while node.running:
                sm.update(timeout=0.02)
                for topic, recv_ns, msg in sm.drain():
                    rec.dispatch(topic, recv_ns, msg)
                rec.finish_due()
                now = time.monotonic()
                if rec.episode and now >= next_flush:
                    rec.episode.flush()
                    next_flush = now + cfg.flush_interval_s
                if now >= next_status:
                    rec.status("recording" if rec.episode else "idle")
                    next_status = now + cfg.status_interval_s
                node.heartbeat(invalid_messages=sm.invalid_total)
            sm.update()
            for topic, recv_ns, msg in sm.drain():
                rec.dispatch(topic, recv_ns, msg)
        finally:  # whatever happened, close what is open: nothing recorded is lost
            rec.shutdown()


if __name__ == "__main__":
    main()
