"""The episode file: its names, its forms on disk, and one reader.

An episode lives in a data folder under one of these names:
- `episode_NNNNNN.mcap.part` while the logger writes it, and after a crash (SIGKILL, power
  cut) until `teledemo recover` turns it into an episode;
- `episode_NNNNNN.mcap.REASON.part` when a write error stopped it (REASON: `disk-full`,
  `write-error`);
- `episode_NNNNNN.mcap` once finished: by the logger, by recover (then its `episode`
  metadata says `recovered: true`), or rewritten by a relabel.
The index NNNNNN is never reused in a folder, whatever the form.
"""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

from teledemo.schemas import recorded, topics

NAME_RE = re.compile(r"^episode_(\d{6})\.mcap(?:(?:\.([a-z-]+))?\.(part))?$")
EPISODE_GLOB = "episode_*.mcap"
CLOCK_TOPICS = recorded.mcap_topic(topics.clock_offset_topic(""))


@dataclasses.dataclass(frozen=True)
class EpisodeName:
    """What an episode file's name says."""

    index: int
    part: bool = False
    """Unfinished: being written, crashed, or stopped by a write error."""
    reason: str = ""
    """Why a write error stopped it (`disk-full`, `write-error`); empty otherwise."""

    def __str__(self) -> str:
        return episode_name(self.index, self.part, self.reason)


def episode_name(index: int, part: bool = False, reason: str = "") -> str:
    """episode_NNNNNN.mcap, .mcap.part or .mcap.REASON.part."""
    if reason and not part:
        raise ValueError("a reason marks an unfinished (.part) episode only")
    return (
        f"episode_{index:06d}.mcap" + (f".{reason}" if reason else "") + (".part" if part else "")
    )


def parse(name: str) -> EpisodeName | None:
    """The parts of an episode file name; None for any other name."""
    m = NAME_RE.match(name)
    if not m:
        return None
    return EpisodeName(int(m.group(1)), part=bool(m.group(3)), reason=m.group(2) or "")


def finished(data_dir: Path) -> list[Path]:
    """The finished episodes of a folder, by index."""
    return sorted(p for p in data_dir.glob(EPISODE_GLOB) if (n := parse(p.name)) and not n.part)


def unfinished(data_dir: Path) -> list[Path]:
    """Episode files never finished: open ones, crashed ones, stopped by a write error."""
    return sorted(p for p in data_dir.glob("episode_*.part") if (n := parse(p.name)) and n.part)


def next_index(data_dir: Path) -> int:
    """One past the highest index in the folder, finished or not."""
    indices = [n.index for p in data_dir.iterdir() if (n := parse(p.name))]
    return max(indices, default=-1) + 1


def jpeg_size(data: bytes) -> tuple[int, int]:
    """(width, height) from a JPEG's frame header, without decoding the image."""
    if data[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG (no start-of-image marker)")
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise ValueError(f"not a JPEG (no marker at byte {i})")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            i += 2
            continue
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # start of frame
            if i + 9 > len(data):
                break
            height = int.from_bytes(data[i + 5 : i + 7], "big")
            width = int.from_bytes(data[i + 7 : i + 9], "big")
            return width, height
        i += 2 + length
    raise ValueError("not a JPEG (no frame header)")


class EpisodeFileError(Exception):
    """An episode file that cannot be read as one; the message names the file and why."""


@dataclasses.dataclass
class Frame:
    """One recorded camera frame."""

    topic: str
    camera: str
    stamp_ns: int
    """Capture stamp (the message's publish time)."""
    log_time_ns: int
    """When the logger received it."""
    sequence: int
    data: bytes
    """The recorded foxglove.CompressedImage message."""

    @property
    def jpeg(self) -> bytes:
        return recorded.image_jpeg(self.data)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height), read from the JPEG itself."""
        return jpeg_size(self.jpeg)


class EpisodeFile:
    """A finished episode, open for reading: its metadata records, channels, camera
    frames and robot state. Use it as a context manager. Every failure to read it is an
    EpisodeFileError naming the file."""

    def __init__(self, path: Path | str):
        from mcap.reader import make_reader

        self.path = Path(path)
        self._file: IO[bytes] | None = None
        try:
            self._file = open(self.path, "rb")  # noqa: SIM115 (closed by close())
            self._reader = make_reader(self._file)
            summary = self._reader.get_summary()
            if summary is None:
                raise EpisodeFileError(
                    f"{self.path}: no summary section (an unfinished episode? "
                    f"run `teledemo recover`)"
                )
            self.summary = summary
            self.metadata: dict[str, dict[str, str]] = {
                m.name: dict(m.metadata) for m in self._reader.iter_metadata()
            }
        except EpisodeFileError:
            self.close()
            raise
        except Exception as exc:
            # A torn or foreign file fails inside mcap, lz4 or zstd in many ways (McapError,
            # struct.error, EOFError, decompression errors): each means it cannot be read.
            self.close()
            raise EpisodeFileError(f"{self.path}: not a readable MCAP file: {_why(exc)}") from exc
        self.schemas = summary.schemas
        self.channels = summary.channels
        self.topics = sorted({c.topic for c in self.channels.values()})
        self.camera_topics = sorted(recorded.camera_topics(self.schemas, self.channels))
        self.clock_topics = [t for t in self.topics if t.startswith(CLOCK_TOPICS)]
        """The machines' clock offsets to the launcher's (files of message set 8 on)."""

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> EpisodeFile:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    @property
    def episode(self) -> dict[str, str]:
        """The `episode` metadata record, written when the episode was finished; {} if
        the file has none."""
        return self.metadata.get("episode", {})

    def require_episode(self) -> dict[str, str]:
        """The `episode` metadata record; an EpisodeFileError if there is none."""
        if "episode" not in self.metadata:
            raise EpisodeFileError(f"{self.path}: no episode metadata (not a teledemo episode)")
        return self.episode

    @property
    def recovered(self) -> bool:
        return self.episode.get("recovered") == "true"

    def machines(self) -> dict[str, str]:
        """MCAP topic -> the machine its publisher ran on, where the file says (empty:
        the launcher's)."""
        return {c.topic: c.metadata.get("machine", "") for c in self.channels.values()}

    def cameras(self) -> dict[str, str]:
        """Camera name -> its MCAP topic."""
        return {camera_name(t): t for t in self.camera_topics}

    def messages(
        self, topics: Iterable[str] | None = None, log_time_order: bool = True
    ) -> Iterator[tuple[Any, Any, Any]]:
        """(schema, channel, message) of every message, or of those on `topics`."""
        wanted = list(topics) if topics is not None else None
        try:
            yield from self._reader.iter_messages(topics=wanted, log_time_order=log_time_order)
        except Exception as exc:  # a torn chunk, as in __init__
            raise EpisodeFileError(f"{self.path}: unreadable from a point on: {_why(exc)}") from exc

    def frames(self, topics: Iterable[str] | None = None) -> Iterator[Frame]:
        """The camera frames, in log-time order; `topics` picks cameras by MCAP topic."""
        wanted = self.camera_topics if topics is None else list(topics)
        for _schema, channel, message in self.messages(wanted):
            yield Frame(
                topic=channel.topic,
                camera=camera_name(channel.topic),
                stamp_ns=message.publish_time,
                log_time_ns=message.log_time,
                sequence=message.sequence,
                data=message.data,
            )

    def camera_sizes(self) -> dict[str, tuple[int, int]]:
        """Camera name -> (width, height) of its first frame, read from the JPEG."""
        sizes = {}
        for topic in self.camera_topics:
            for frame in self.frames([topic]):
                try:
                    sizes[frame.camera] = frame.size
                except ValueError as exc:
                    raise EpisodeFileError(f"{self.path}: {topic}: {exc}") from exc
                break
        return sizes

    def json_rows(self, topics: Iterable[str]) -> dict[str, list[tuple[int, dict]]]:
        """The JSON-encoded messages of `topics` as (capture stamp, body), sorted by stamp."""
        rows: dict[str, list[tuple[int, dict]]] = {t: [] for t in topics}
        for _schema, channel, message in self.messages(rows):
            if channel.message_encoding != recorded.JSON_ENCODING:
                continue
            try:
                body = json.loads(message.data)
            except ValueError as exc:
                raise EpisodeFileError(f"{self.path}: {channel.topic}: bad JSON: {exc}") from exc
            rows[channel.topic].append((message.publish_time, body))
        for values in rows.values():
            values.sort(key=lambda r: r[0])
        return rows

    def robot_state(self) -> list[tuple[int, dict]]:
        """The robot state rows (RobotState as recorded), sorted by capture stamp."""
        topic = recorded.mcap_topic(topics.ROBOT_STATE)
        return self.json_rows([topic])[topic]


def camera_name(topic: str) -> str:
    """/camera/front -> front."""
    return topic.rsplit("/", 1)[-1]


def _why(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
