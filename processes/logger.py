"""logger: records every topic of the rig into one MCAP file per episode.

Between an episode's start and stop it writes each message with log time = receive time,
publish time = the source's stamp_ns and sequence = seq, in Foxglove-decodable channels
(schemas/recorded.py). Episode metadata and the sync report (common/sync.py) go into MCAP
metadata records. Each channel's metadata names the machine its publisher runs on
(launch.yaml's `machine:`, empty for the launcher's), and the agents' clock offsets
(clock/offset/<machine>) are recorded like any topic, the latest of each machine again at
an episode's start, so the sync report and the export can put every stamp on the
launcher's clock.

Crash safety: the file is `episode_NNNNNN.mcap.part` while open. Every `flush_interval_s`
the open chunk is closed, written and fsynced, so a SIGKILL or a power cut loses at most
that much; `teledemo recover` turns what is on disk into a valid episode. A finished
episode is fsynced and renamed to `episode_NNNNNN.mcap`. A write error (a full disk)
stops the episode, keeps what was written as `episode_NNNNNN.mcap.<reason>.part`, and
the logger stays up. Stopping only writes the last chunk and the summary, so the next
episode can start at once.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import signal
import socket
import time
from pathlib import Path

from mcap.writer import CompressionType, Writer

from teledemo.common import episode_file
from teledemo.common import node as node_lib
from teledemo.common.bus import SubMaster, TopicStats
from teledemo.common.clock import ClockTrack, clock_report
from teledemo.common.config import expected_rates
from teledemo.common.episode_client import Answerer
from teledemo.common.sync import SyncThresholds, sync_report
from teledemo.processes.configs.logger import LoggerConfig
from teledemo.schemas import (
    SCHEMA_VERSION,
    CameraFrame,
    ClockOffset,
    EpisodeControl,
    EpisodeReply,
    EpisodeStatus,
    RobotState,
    RobotStatus,
    recorded,
    topics,
)
from teledemo.schemas.codec import Message

DISK_FULL = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)


CONFIG_CLASS = LoggerConfig


def write_reason(exc: OSError) -> str:
    """The reply's reason code for a failed write: disk_full or write_error."""
    return "disk_full" if exc.errno in DISK_FULL else "write_error"


class WriteError(Exception):
    """The episode file cannot be written (full disk, I/O error): stop it, keep it."""

    def __init__(self, episode: Episode, exc: OSError):
        self.episode = episode
        self.code = write_reason(exc)
        self.reason = self.code.replace("_", "-")
        """As it appears in the kept file's name: episode_NNNNNN.mcap.disk-full.part."""
        super().__init__(f"{exc.strerror or exc} ({self.reason})")


class Episode:
    """One open MCAP episode file."""

    def __init__(
        self,
        data_dir: Path,
        task: str,
        rig: dict,
        chunk_size: int,
        machines: dict[str, str] | None = None,
    ):
        index = episode_file.next_index(data_dir)
        while True:  # O_EXCL: two loggers on one folder never share an index
            part = data_dir / episode_file.episode_name(index, part=True)
            try:
                fd = os.open(part, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
                break
            except FileExistsError:
                index += 1
        fcntl.flock(fd, fcntl.LOCK_EX)  # `teledemo recover` leaves a file being written alone
        self.index = index
        self.part_path = part
        self.final_path = data_dir / episode_file.episode_name(index)
        self.file = os.fdopen(fd, "wb")
        self.task = task
        self.rig = rig
        self.success: bool | None = None
        self.start_ns = time.time_ns()
        self.end_ns = 0
        self.start_stamp_ns = 0
        self.stop_stamp_ns = 0
        self.scene_seed = -1
        self.scene_stamp_ns = 0
        """The stamp of the robot/status the scene seed came from."""
        self.success_source = ""
        self.finish_at = 0.0
        self.ended_by = "stop"
        self.drops_at_start: dict[str, int] = {}
        self.drops: dict[str, int] = {}
        self.write_errors: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self.cameras: dict[str, dict] = {}
        self.streams: dict[str, tuple[list[int], list[int], list[int]]] = {}
        self.frame_indexes: dict[str, list[int]] = {}
        """Each camera's frame_index per recorded frame: its gaps are skipped frames."""
        """Capture stamps, seqs and receive times of the cameras and the robot state, for
        the sync report."""
        self.loop: tuple[list[float], list[int]] = ([], [])
        """The control loop's lateness and missed-deadline count from each robot state."""
        self.machines = machines or {}
        """Process -> the machine it runs on (launch.yaml's `machine:`; empty: the
        launcher's)."""
        self.stream_machines: dict[str, str] = {}
        self.clocks: dict[str, ClockTrack] = {}
        """Each machine's clock offsets recorded in this episode."""
        self.failed: WriteError | None = None
        self.writer = Writer(self.file, chunk_size=chunk_size, compression=CompressionType.LZ4)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._guard(lambda: self.writer.start(profile="", library="teledemo"))

    def _guard(self, write) -> None:
        """Run a write; an OSError (a full disk) becomes a WriteError for this episode."""
        try:
            write()
        except OSError as exc:
            raise WriteError(self, exc) from exc

    def start_metadata(self) -> dict[str, str]:
        """What is known at the start: written at once, so a crashed episode keeps it."""
        return {
            "index": str(self.index),
            "task": self.task,
            "scene_seed": str(self.scene_seed),
            "start_time_ns": str(self.start_ns),
            "start_stamp_ns": str(self.start_stamp_ns),
            "schema_version": str(SCHEMA_VERSION),
            "host": socket.gethostname(),
            **self.rig,
        }

    def begin(self) -> None:
        self._guard(lambda: self.writer.add_metadata("episode_start", self.start_metadata()))
        self.flush()

    def _channel(self, record: recorded.Record, msg: Message) -> int:
        channel = self._channels.get(record.topic)
        if channel is not None:
            return channel
        schema = record.schema
        if schema.name not in self._schemas:
            self._schemas[schema.name] = self.writer.register_schema(
                name=schema.name, encoding=schema.encoding, data=schema.data
            )
        src = "rig" if record.topic == recorded.LOG_TOPIC else msg.src
        channel = self.writer.register_channel(
            topic=record.topic,
            message_encoding=record.message_encoding,
            schema_id=self._schemas[schema.name],
            metadata={"src": src, "machine": self.machines.get(src, ""),
                      "teledemo_schema": msg.SCHEMA, "version": str(msg.VERSION)},
        )  # fmt: skip
        self._channels[record.topic] = channel
        return channel

    def write(self, topic: str, recv_ns: int, msg: Message) -> None:
        """Raises WriteError when the file cannot take it; ValueError and kin for a
        message that cannot be recorded."""
        out = recorded.records(topic, msg)
        if isinstance(msg, CameraFrame) and msg.camera not in self.cameras:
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
        try:
            for record in out:
                self.writer.add_message(
                    channel_id=self._channel(record, msg),
                    log_time=recv_ns,
                    publish_time=msg.stamp_ns,
                    data=record.data,
                    sequence=msg.seq & 0xFFFFFFFF,
                )
                self.counts[record.topic] = self.counts.get(record.topic, 0) + 1
        except OSError as exc:
            raise WriteError(self, exc) from exc
        if isinstance(msg, (CameraFrame, RobotState)):
            stamps, seqs, recvs = self.streams.setdefault(topic, ([], [], []))
            stamps.append(msg.stamp_ns)
            seqs.append(msg.seq)
            recvs.append(recv_ns)
            self.stream_machines[topic] = self.machines.get(msg.src, "")
            if isinstance(msg, CameraFrame):
                self.frame_indexes.setdefault(topic, []).append(msg.frame_index)
        elif isinstance(msg, ClockOffset):
            track = self.clocks.setdefault(msg.machine, ClockTrack(msg.reference))
            track.add(msg.sample_time_ns, msg.offset_ns, msg.uncertainty_ns)
        if isinstance(msg, RobotState):
            self.loop[0].append(msg.loop_lateness_ms)
            self.loop[1].append(msg.loop_missed_deadlines)

    def flush(self) -> None:
        """Close the open chunk and put it on the disk: a crash loses nothing before this."""

        def flush() -> None:
            self.writer.flush()
            os.fdatasync(self.file.fileno())

        self._guard(flush)

    def metadata(self, drops: dict[str, int], thresholds: SyncThresholds, rates: dict) -> dict:
        end_ns = self.end_ns or time.time_ns()
        cameras = sorted(t for t in self.streams if t != topics.ROBOT_STATE)
        sync, flags = sync_report(self.streams, cameras, topics.ROBOT_STATE, thresholds, rates,
                                  self.stream_machines, self.clocks, self.loop,
                                  self.frame_indexes)  # fmt: skip
        clock, clock_flags = clock_report(self.clocks, thresholds.max_clock_offset_ms)
        flags += clock_flags
        return {
            **self.start_metadata(),
            "success": {True: "true", False: "false", None: "unknown"}[self.success],
            "success_source": self.success_source or "none",
            "end_time_ns": str(end_ns),
            # The operator's start and stop as stamped at their source: an episode holds the
            # messages captured between them (start_stamp_ns is in episode_start).
            "stop_stamp_ns": str(self.stop_stamp_ns),
            "duration_s": f"{(end_ns - self.start_ns) / 1e9:.3f}",
            "message_counts": json.dumps(self.counts, sort_keys=True),  # per MCAP topic
            "dropped": json.dumps(drops, sort_keys=True),
            "write_errors": json.dumps(self.write_errors, sort_keys=True),
            "cameras": json.dumps(self.cameras, sort_keys=True),
            "sync": json.dumps(sync, sort_keys=True),
            "clock": json.dumps(clock, sort_keys=True),  # per machine, against the launcher's
            "flagged": "true" if flags else "false",
            "flag_reasons": json.dumps(flags),
            "ended_by": self.ended_by,
        }

    def finish(self, meta: dict[str, str]) -> Path:
        def finish() -> None:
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

        self._guard(finish)
        return self.final_path

    def abandon(self, reason: str) -> Path:
        """After a write error: close what is on disk and rename it so it is marked."""
        try:
            self.file.close()
        except OSError:
            pass  # the buffered tail could not be written: the disk said why already
        marked = self.part_path.with_name(
            episode_file.episode_name(self.index, part=True, reason=reason)
        )
        try:
            os.rename(self.part_path, marked)
        except OSError:
            return self.part_path
        return marked

    def discard(self) -> None:
        try:
            self.file.close()
        except OSError:
            pass
        self.part_path.unlink(missing_ok=True)

    @property
    def writable(self) -> bool:
        return not self.file.closed

    @property
    def duration_s(self) -> float:
        return ((self.end_ns or time.time_ns()) - self.start_ns) / 1e9


class Recorder:
    """The episode state machine: answers every request with one reply, and publishes
    its state on episode/status when it changes (and each status_interval_s)."""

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
        if cfg.run:
            self.rig_meta["launch_run"] = cfg.run
        self.episode: Episode | None = None
        self.closing: list[Episode] = []
        self.scene: RobotStatus | None = None  # the driver's latest: seed, task success
        self.machines = {spec.name: spec.machine for spec in node.launch.processes}
        self.clock_offsets: dict[str, tuple[str, ClockOffset]] = {}
        """Each machine's latest clock offset and its topic: an episode starts with them."""
        # This run's saved episodes (discarded ones do not count), and how many were labelled.
        self.kept, self.labelled, self.succeeded = self.saved_in_run()
        self.reply_seq = 0
        self.failure: tuple[Episode, str, str, str] | None = None
        """The last write error since the last start (episode, reason code, message, the
        kept file): a stop or a label that finds nothing recording is answered with it."""
        self.rates = expected_rates(node.launch)
        unfinished = [p.name for p in episode_file.unfinished(self.data_dir)]
        if unfinished:
            node.log.warning(
                "unfinished episodes in %s (kept, not overwritten): %s; "
                "turn them into episodes with: teledemo recover %s",
                self.data_dir,
                ", ".join(unfinished),
                self.data_dir,
            )

    def saved_in_run(self) -> tuple[int, int, int]:
        """Episodes in the folder saved under this launch run, by this logger before a
        restart: (saved, labelled success or failure, labelled success); zeros with no run."""
        saved = labelled = succeeded = 0
        if not self.cfg.run:
            return saved, labelled, succeeded
        for path in episode_file.finished(self.data_dir):
            try:
                with episode_file.EpisodeFile(path) as ep:
                    if ep.episode.get("launch_run") != self.cfg.run:
                        continue
                    saved += 1
                    labelled += ep.episode.get("success") in ("true", "false")
                    succeeded += ep.episode.get("success") == "true"
            except episode_file.EpisodeFileError:
                continue  # not one of ours, whatever it is
        return saved, labelled, succeeded

    @property
    def done(self) -> bool:
        """exit_at_limit and the limit is reached, with nothing left to finish."""
        limit = self.cfg.max_episodes
        idle = self.episode is None and not self.closing
        return self.cfg.exit_at_limit and bool(limit) and self.kept >= limit and idle

    def status(self, state: str, message: str = "", **kw: object) -> None:
        ep = self.episode
        fields = {
            "episode_index": ep.index if ep else -1,
            "path": str(ep.part_path) if ep else "",
            "task": ep.task if ep else "",
            "duration_s": ep.duration_s if ep else 0.0,
            **self.disk(),
            "saved_this_run": self.kept,
            "labelled_this_run": self.labelled,
            "succeeded_this_run": self.succeeded,
        } | kw
        self.node.pm.send(
            topics.EPISODE_STATUS, EpisodeStatus(state=state, message=message, **fields)
        )

    def disk(self) -> dict[str, int]:
        """Free and total bytes on the disk of the data folder, as this (unprivileged)
        process can use them, for the operator to see before a full disk stops an episode."""
        try:
            st = os.statvfs(self.data_dir)
        except OSError:
            return {}
        return {"disk_free_bytes": st.f_bavail * st.f_frsize,
                "disk_total_bytes": st.f_blocks * st.f_frsize}  # fmt: skip

    def _drops(self) -> dict[str, int]:
        stats: dict[str, TopicStats] = self.sm.stats
        return {t: s.dropped + s.overflow + s.invalid for t, s in stats.items()}

    def handle(self, ctl: EpisodeControl, recv_ns: int) -> EpisodeReply:
        """Act on one request and answer it. The request and its reply go into the
        episode the request opens or closes (else the one recording)."""
        action = ctl.action
        if action == "toggle":
            action = "stop" if self.episode else "start"
        elif action == "stop_if_recording" and self.episode:
            action = "stop"
        target: Episode | None = None
        if action == "start":
            reply, target = self.start(ctl)
        elif action == "stop_if_recording":
            reply = self.reply(ctl, "ok", message="no episode was recording")
        elif action in ("stop", "discard", "label"):
            reply, target = self.end(ctl, action)
        else:
            reply = self.reply(ctl, "refused", "bad_request", f"unknown action {ctl.action!r}; "
                               f"one of {', '.join(EpisodeControl.ACTIONS)}")  # fmt: skip
        if reply.result != "ok":
            self.node.log.warning("%s from %s refused: %s", ctl.action, ctl.src, reply.message)
        target = target or self.episode
        if target is not None and target.writable:
            self.write_to(target, topics.EPISODE_REQUEST, recv_ns, ctl)
            self.write_to(target, topics.EPISODE_REPLY, reply.stamp_ns, reply)
        return reply

    def reply(
        self, ctl: EpisodeControl, result: str, reason: str = "", message: str = "",
        ep: Episode | None = None, path: str = "",
    ) -> EpisodeReply:  # fmt: skip
        """The answer to `ctl`, with the state after it and the episode it concerns."""
        ep = ep or self.episode
        self.reply_seq += 1
        return EpisodeReply(
            request_id=ctl.request_id, action=ctl.action, result=result, reason=reason,
            message=message, state="recording" if self.episode else "idle",
            episode_index=ep.index if ep else -1, path=path or (str(ep.part_path) if ep else ""),
            seq=self.reply_seq, stamp_ns=time.time_ns(), src=self.node.name,
        )  # fmt: skip

    def start(self, ctl: EpisodeControl) -> tuple[EpisodeReply, Episode | None]:
        if self.episode:
            why = f"episode {self.episode.index} is already recording"
            return self.reply(ctl, "refused", "already_recording", why), None
        if self.cfg.max_episodes and self.kept + len(self.closing) >= self.cfg.max_episodes:
            why = f"episode limit reached ({self.cfg.max_episodes})"
            return self.reply(ctl, "refused", "episode_limit", why), None
        task = ctl.task or self.node.launch.rig.task
        try:
            ep = Episode(self.data_dir, task, self.rig_meta, self.cfg.chunk_size, self.machines)
        except OSError as exc:
            why = f"cannot create an episode in {self.data_dir}: {exc}"
            return self.reply(ctl, "error", write_reason(exc), why), None
        except WriteError as exc:
            return self.fail(exc, ctl), None
        ep.drops_at_start = self._drops()
        if self.scene:
            ep.scene_seed, ep.scene_stamp_ns = self.scene.scene_seed, self.scene.stamp_ns
        ep.start_stamp_ns = ctl.stamp_ns
        self.episode = ep
        self.failure = None
        try:
            ep.begin()
        except WriteError as exc:
            return self.fail(exc, ctl), None
        for topic, offset in self.clock_offsets.values():  # in force now, measured before
            self.write_to(ep, topic, ep.start_ns, offset)
        self.node.log.info("recording episode %d: %s", ep.index, task)
        self.status("recording")
        return self.reply(ctl, "ok", message=f"task {task!r}"), ep

    def end(self, ctl: EpisodeControl, action: str) -> tuple[EpisodeReply, Episode | None]:
        """stop, discard or label (label also the episode still finishing after a stop)."""
        target = self.episode or (self.closing[-1] if self.closing and action == "label" else None)
        if target is None and self.failure is not None:
            ep, code, message, path = self.failure
            return self.reply(ctl, "error", code, message, ep, path), None
        if target is None:
            why = f"{ctl.action}: no episode is recording"
            return self.reply(ctl, "refused", "not_recording", why), None
        if ctl.success is not None:
            target.success = ctl.success
            target.success_source = "operator"
        if action == "stop":
            self.stop(ctl.stamp_ns)
            message = "stopped, finishing"
            return self.reply(ctl, "ok", message=message, ep=target), target
        if action == "discard":
            self.episode = None
            target.discard()
            self.node.log.info("discarded episode %d", target.index)
            self.status("discarded", episode_index=target.index, path=str(target.part_path))
            return self.reply(ctl, "ok", message="discarded", ep=target), None
        self.status("recording" if self.episode else "idle", f"labelled success={ctl.success}")
        return self.reply(ctl, "ok", message=f"labelled success={ctl.success}", ep=target), target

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
        meta = ep.metadata(
            {t: n for t, n in ep.drops.items() if n}, self.node.launch.sync, self.rates
        )
        try:
            path = ep.finish(meta)
        except WriteError as exc:
            self.fail(exc)
            return
        finalize_ms = (time.perf_counter() - t0) * 1000
        if meta["flagged"] == "true":
            self.node.log.warning(
                "episode %d flagged for review: %s",
                ep.index,
                "; ".join(json.loads(meta["flag_reasons"])),
            )
        self.kept += 1
        self.labelled += ep.success is not None
        self.succeeded += ep.success is True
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

    def fail(self, err: WriteError, ctl: EpisodeControl | None = None) -> EpisodeReply | None:
        """A write error: stop that episode, keep what is on disk, marked, and stay up.
        The reply to `ctl`, the request that met it, if one did."""
        ep = err.episode
        if self.episode is ep:
            self.episode = None
        if ep in self.closing:
            self.closing.remove(ep)
        path = ep.abandon(err.reason)
        self.node.log.error(
            "episode %d stopped: cannot write %s: %s. What was written is kept as %s; "
            "free space, then `teledemo recover %s`",
            ep.index, ep.part_path, err, path, path,
        )  # fmt: skip
        message = f"episode {ep.index} stopped by a write error: {err}; kept as {path}"
        self.failure = (ep, err.code, message, str(path))
        self.status("error", message, episode_index=ep.index, path=str(path))
        return None if ctl is None else self.reply(ctl, "error", err.code, message, ep, str(path))

    def flush(self) -> None:
        for ep in [e for e in (self.episode, *self.closing) if e]:
            try:
                ep.flush()
            except WriteError as exc:
                self.fail(exc)

    def dispatch(self, topic: str, recv_ns: int, msg: Message) -> None:
        """Record a message; the driver's status also gives the episode its scene."""
        if isinstance(msg, RobotStatus):
            self.scene = msg
            # The newest status stamped before the start is the scene the episode began
            # in, even when it arrives after the start's request (a reset just before),
            # or after the stop (a short episode still taking its late messages).
            for ep in [e for e in (self.episode, *self.closing) if e]:
                if ep.scene_seed < 0 or ep.scene_stamp_ns < msg.stamp_ns <= ep.start_stamp_ns:
                    ep.scene_seed, ep.scene_stamp_ns = msg.scene_seed, msg.stamp_ns
        elif isinstance(msg, ClockOffset):
            self.clock_offsets[msg.machine] = (topic, msg)
        self.record(topic, recv_ns, msg)

    def write_to(self, ep: Episode, topic: str, recv_ns: int, msg: Message) -> None:
        """Write into this episode, whatever the message's stamp."""
        try:
            ep.write(topic, recv_ns, msg)
        except WriteError as exc:
            self.fail(exc)
        except Exception as exc:  # a message we cannot convert must not stop the recording
            ep.write_errors[topic] = ep.write_errors.get(topic, 0) + 1
            if ep.write_errors[topic] == 1:
                self.node.log.warning("%s: message not recordable, dropped: %s", topic, exc)

    def record(self, topic: str, recv_ns: int, msg: Message) -> None:
        target = self.episode
        if target is not None and msg.stamp_ns < target.start_stamp_ns:
            target = None  # captured before the start (a camera's backlog): not this episode
        for ep in self.closing:  # captured before that episode's stop: it belongs there
            if msg.stamp_ns <= ep.stop_stamp_ns:
                target = ep
                break
        if target is not None:
            self.write_to(target, topic, recv_ns, msg)

    def shutdown(self) -> None:
        if self.episode:
            self.episode.ended_by = "shutdown"
            self.stop(time.time_ns())
        self.finish_due(force=True)


def main(argv: list[str] | None = None) -> None:
    node, cfg = node_lib.start("logger", LoggerConfig, argv)
    # Past a file size limit the kernel sends SIGXFSZ, which kills by default: take the
    # EFBIG error instead, like a full disk.
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    with node:  # closes the bus on any exit, exceptions included
        sm = SubMaster(node.bus, [], queued=["**"])
        rec = Recorder(node, cfg, sm)
        requests = Answerer(node.bus, topics.EPISODE_REQUEST, rec.handle, wake=sm.wake)
        node.log.info("recording into %s", rec.data_dir.resolve())
        next_flush = next_status = 0.0
        try:
            while node.running and not rec.done:
                sm.update(timeout=0.02)
                # Requests first: a start then takes what was captured from its stamp on,
                # and a stop what was captured up to its stamp (see record()).
                requests.answer()
                for topic, recv_ns, msg in sm.drain():
                    rec.dispatch(topic, recv_ns, msg)
                rec.finish_due()
                now = time.monotonic()
                if now >= next_flush:
                    rec.flush()
                    next_flush = now + cfg.flush_interval_s
                if now >= next_status:
                    rec.status("recording" if rec.episode else "idle")
                    next_status = now + cfg.status_interval_s
                node.heartbeat(invalid_messages=sm.invalid_total)
            if rec.done:
                node.log.info("%d episodes saved (max_episodes): exiting", rec.kept)
                rec.status("idle", f"{rec.kept} episodes saved: exiting")
            else:
                sm.update()
                for topic, recv_ns, msg in sm.drain():
                    rec.dispatch(topic, recv_ns, msg)
        finally:  # whatever happened, close what is open: nothing recorded is lost
            rec.shutdown()


if __name__ == "__main__":
    main()
