"""teledemo episode: control the logger from the command line, and relabel episodes.

    teledemo episode start [--task T]       start recording (answers with the index)
    teledemo episode stop [--success | --failure]
    teledemo episode discard
    teledemo episode reset [--seed N]       home the robot, new object positions (sim)
    teledemo episode label --success | --failure          the episode being recorded
    teledemo episode label PATH --success | --failure     a saved episode, after the fact

Each request is a query to the logger (reset: to the robot driver) and gets one reply:
ok, or refused / error with a reason code. When nobody answers within --timeout the
command says which key it asked on and exits 1.

Relabelling a saved file rewrites it with the new label in its metadata (every message,
schema and channel copied as is), then replaces the original atomically, so a crash
midway leaves the original untouched.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from mcap.writer import CompressionType, Writer

from teledemo.common.config import ConfigError, load_launch
from teledemo.common.episode_client import EpisodeClient, NoAnswer, describe
from teledemo.common.episode_file import EpisodeFile, EpisodeFileError
from teledemo.common.node import open_bus


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", choices=["start", "stop", "discard", "label", "reset"])
    parser.add_argument("path", nargs="?", help="label: a saved episode file to relabel")
    label = parser.add_mutually_exclusive_group()
    label.add_argument("--success", action="store_true", help="label it a success")
    label.add_argument("--failure", action="store_true", help="label it a failure")
    parser.add_argument("--task", default="", help="start: the task description")
    parser.add_argument(
        "--seed", type=int, help="reset: this scene seed (a recorded episode's), not a new one"
    )
    parser.add_argument("--config", default="launch.yaml", help="launch file (for the bus)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument(
        "--timeout", type=float, default=2.0, help="seconds to wait for the answer (default 2)"
    )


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


def run(args: argparse.Namespace) -> int:
    success = True if args.success else False if args.failure else None
    if args.action == "label" and success is None:
        print("error: label needs --success or --failure", file=sys.stderr)
        return 2
    if args.seed is not None and args.action != "reset":
        print("error: only reset takes --seed", file=sys.stderr)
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
    client = EpisodeClient(bus)
    try:
        if args.action == "reset":
            reply = client.reset(timeout_s=args.timeout, seed=args.seed)
        else:
            reply = client.request(
                args.action, task=args.task, success=success, timeout_s=args.timeout
            )
    except NoAnswer as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    else:
        print(describe(reply), file=sys.stdout if reply.ok else sys.stderr)
        return 0 if reply.ok else 1
    finally:
        bus.close()
