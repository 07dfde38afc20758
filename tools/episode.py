"""teledemo episode: control the logger from the command line, and relabel episodes.

    teledemo episode start [--task T]       start recording (answers with the index)
    teledemo episode stop [--success | --failure]
    teledemo episode discard
    teledemo episode reset                  home the robot, new object positions (sim)
    teledemo episode label --success | --failure          the episode being recorded
    teledemo episode label PATH --success | --failure     a saved episode, after the fact

Relabelling a saved file rewrites it with the new label in its metadata (every message,
schema and channel copied as is), then replaces the original atomically, so a crash
midway leaves the original untouched.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from mcap.writer import CompressionType, Writer

from teledemo.common.bus import Bus, PubMaster, SubMaster
from teledemo.common.config import ConfigError, load_launch
from teledemo.common.episode_file import EpisodeFile, EpisodeFileError
from teledemo.common.node import open_bus
from teledemo.schemas import EpisodeControl, EpisodeStatus, RobotStatus, topics

ANSWERS = {"start": {"recording"}, "stop": {"idle", "saved"}, "discard": {"discarded"},
           "label": {"recording", "idle"}}  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", choices=["start", "stop", "discard", "label", "reset"])
    parser.add_argument("path", nargs="?", help="label: a saved episode file to relabel")
    label = parser.add_mutually_exclusive_group()
    label.add_argument("--success", action="store_true", help="label it a success")
    label.add_argument("--failure", action="store_true", help="label it a failure")
    parser.add_argument("--task", default="", help="start: the task description")
    parser.add_argument("--config", default="launch.yaml", help="launch file (for the bus)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the logger")


def relabel(path: Path, success: bool) -> Path:
    """Rewrite `path` with episode.success set; atomic replace."""
    tmp = path.with_name(path.name + ".relabel")
    try:
        with EpisodeFile(path) as ep:
            metadata = dict(ep.metadata)
            metadata["episode"] = {
                **ep.require_episode(),
                "success": "true" if success else "false",
                "success_source": "relabel",
            }
            with open(tmp, "wb") as out:
                writer = Writer(out, compression=CompressionType.LZ4)
                writer.start(profile="", library="teledemo")
                schema_ids = {
                    sid: writer.register_schema(s.name, s.encoding, s.data)
                    for sid, s in ep.schemas.items()
                }
                channel_ids = {
                    cid: writer.register_channel(
                        c.topic,
                        c.message_encoding,
                        schema_ids.get(c.schema_id, 0),
                        dict(c.metadata),
                    )
                    for cid, c in ep.channels.items()
                }
                for _schema, channel, message in ep.messages(log_time_order=False):
                    writer.add_message(
                        channel_ids[channel.id], message.log_time, message.data,
                        message.publish_time, message.sequence,
                    )  # fmt: skip
                for name, values in metadata.items():
                    writer.add_metadata(name, values)
                writer.finish()
                out.flush()
                os.fsync(out.fileno())
    except BaseException:  # the original stays as it was; no half copy beside it
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
    return path


def request(pm: PubMaster, action: str, task: str = "", success: bool | None = None) -> None:
    """Send one episode control event to the logger. This command and the monitor's keys
    both go through here, so the logger sees the same events from either."""
    pm.send(topics.EPISODE_CONTROL, EpisodeControl(action=action, task=task, success=success))


def is_answer(action: str, msg: EpisodeStatus) -> bool:
    """Whether `msg` answers a request for `action` (an error always does), rather than
    being the logger's 1 Hz reminder of its state."""
    if msg.state == "error":
        return True
    answered = msg.state in ("discarded", "saved") or bool(msg.message) or action == "start"
    return msg.state in ANSWERS.get(action, ()) and answered


def reset(bus: Bus, timeout: float) -> int:
    """Ask the robot driver for a reset; wait for its status with a new scene seed."""
    sm = SubMaster(bus, [topics.ROBOT_STATUS])
    deadline = time.monotonic() + timeout
    while sm[topics.ROBOT_STATUS] is None and time.monotonic() < deadline:
        sm.update(timeout=0.1)
    before = sm[topics.ROBOT_STATUS]
    if not isinstance(before, RobotStatus):
        print(f"error: no robot driver on {bus.key(topics.ROBOT_STATUS)}", file=sys.stderr)
        return 1
    PubMaster(bus).send(topics.EPISODE_CONTROL, EpisodeControl(action="reset"))
    while time.monotonic() < deadline:
        sm.update(timeout=0.1)
        now = sm[topics.ROBOT_STATUS]
        if isinstance(now, RobotStatus) and now.scene_seed != before.scene_seed:
            print(f"reset: scene seed {now.scene_seed}")
            return 0
    print("error: the robot did not reset (e-stop engaged?)", file=sys.stderr)
    return 1


def run(args: argparse.Namespace) -> int:
    success = True if args.success else False if args.failure else None
    if args.action == "label" and success is None:
        print("error: label needs --success or --failure", file=sys.stderr)
        return 2
    if args.path:
        if args.action != "label":
            print("error: only label takes a PATH", file=sys.stderr)
            return 2
        try:
            relabel(Path(args.path), success)
        except (OSError, EpisodeFileError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        print(f"{args.path}: success={'true' if success else 'false'}")
        return 0
    try:
        bus = open_bus("episode-cli", load_launch(args.config, args.set))
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        if args.action == "reset":
            return reset(bus, args.timeout)
        sm = SubMaster(bus, [], queued=[topics.EPISODE_STATUS])
        pm = PubMaster(bus)
        time.sleep(0.5)  # let the subscription meet the logger
        request(pm, args.action, args.task, success)
        deadline = time.monotonic() + args.timeout
        while time.monotonic() < deadline:
            sm.update(timeout=0.1)
            for _t, _r, msg in sm.drain():
                if not isinstance(msg, EpisodeStatus):
                    continue
                if msg.state == "error":
                    print(f"error: logger: {msg.message}", file=sys.stderr)
                    return 1
                if is_answer(args.action, msg):
                    print(f"{msg.state}: episode {msg.episode_index} {msg.message}".rstrip())
                    return 0
        print(
            f"error: no answer from a logger on {bus.key(topics.EPISODE_STATUS)}", file=sys.stderr
        )
        return 1
    finally:
        bus.close()
