"""The message bus: one Zenoh session per process, openpilot-style Pub/SubMaster helpers.

Keys are `<rig prefix>/<topic>`, so two rigs share a LAN without hearing each other.
Publishers use CongestionControl.DROP: a real-time publisher must never block on a slow or
hung subscriber (a BLOCK put to a SIGSTOPped peer waits for seconds).
Consumers see what was lost as gaps in `seq`.

Zenoh callbacks run on Zenoh's threads and must not block, so they only append the raw
bytes with their receive time to a bounded deque. Decoding happens in `SubMaster.update()`,
on the caller's thread.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import threading
import time
from collections.abc import Iterable

import zenoh

from teledemo.common.network import meeting_candidates
from teledemo.common.wakeup import Wakeup
from teledemo.schemas.codec import CodecError, Message, decode, encode
from teledemo.schemas.topics import is_control

MSGPACK = zenoh.Encoding("application/msgpack")
PRIORITY_OF_CONTROL = zenoh.Priority.REAL_TIME
TX_QUEUE_DEFAULTS = {
    "transport/link/tx/queue/size/data": 16,  # Zenoh allows at most 16
    "transport/link/tx/queue/congestion_control/drop/wait_before_drop": 10_000,  # µs
}


class BusConfigError(ValueError):
    """The `zenoh:` section could not be turned into a Zenoh config."""


def zenoh_config(section: dict | None) -> zenoh.Config:
    """Build a Zenoh config from a `zenoh:` map (Zenoh's own JSON5 keys), as given: a
    launch file's is first made by its `network:` key (LaunchConfig.zenoh)."""
    cfg = zenoh.Config()
    # Room for bursts: an express put takes a whole batch of the transmit queue (Zenoh's
    # default is 2 batches), and a publisher catching up after a stall sends several at
    # once. A DROP put then waits up to 10 ms (Zenoh: 1 ms) for room before dropping. With
    # Zenoh's defaults a loaded 2-core machine lost a few messages per episode; a hung
    # subscriber still cannot hold a put for long.
    for key, value in (section or {}).items():
        try:
            cfg.insert_json5(key, json.dumps(value))
        except Exception as exc:
            raise BusConfigError(f"zenoh.{key}: {exc}") from exc
    for key, value in TX_QUEUE_DEFAULTS.items():  # after: a `transport:` map must not undo them
        if not _has_path(section or {}, key.split("/")):
            cfg.insert_json5(key, json.dumps(value))
    return cfg


def open_session(section: dict) -> zenoh.Session:
    """A Zenoh session; on a local rig's meeting point, holding the first free meeting
    port (a taken one fails the open at once, and the next is tried)."""
    *candidates, last = meeting_candidates(section)
    for candidate in candidates:
        try:
            return zenoh.open(zenoh_config(candidate))
        except zenoh.ZError:
            continue  # that port is held, by another process of the rig or anything else
    return zenoh.open(zenoh_config(last))


def _has_path(section: dict, path: list[str]) -> bool:
    node: object = section
    for part in path:
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


class Bus:
    """A process's Zenoh session plus its name and rig prefix."""

    def __init__(self, process: str, prefix: str, zenoh_section: dict | None = None):
        self.process = process
        self.prefix = prefix.strip("/")
        self.session = open_session(zenoh_section or {})
        self._submasters: list[SubMaster] = []
        self._closed = False
        # Subscriber callbacks run on non-daemon Zenoh threads that live until the session
        # closes, and the interpreter waits for them at exit before atexit runs: a process
        # leaving by an exception would hang. This hook runs before that wait (the stdlib's
        # concurrent.futures uses it the same way).
        register = getattr(threading, "_register_atexit", None)
        if register is not None:
            register(self.close)

    def key(self, topic: str) -> str:
        return f"{self.prefix}/{topic}"

    def topic(self, key: str) -> str:
        return key[len(self.prefix) + 1 :] if key.startswith(self.prefix + "/") else key

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        # Undeclare subscribers first: a Python callback keeps a Zenoh thread alive, which
        # would otherwise hold the interpreter open at exit.
        for sm in self._submasters:
            sm.close()
        self.session.close()


class PubMaster:
    """Publishes messages, filling in the envelope: seq per topic, src, stamp_ns."""

    def __init__(self, bus: Bus, topics: Iterable[str] = ()):
        self.bus = bus
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._seq: dict[str, int] = {}
        for topic in topics:
            self.declare(topic)

    def declare(self, topic: str, bulk: bool = False) -> zenoh.Publisher:
        """The topic's publisher, declared now if need be (before threads share it).

        Small real-time messages go express (sent at once, each in a batch of its own);
        bulk streams (camera frames) are batched, so a burst of them fits the transmit
        queue instead of being dropped. The control path's topics (topics.is_control) go at
        Zenoh's REAL_TIME priority, everything else at DATA: Zenoh keeps a transmit queue
        per priority on each link and empties the higher one first."""
        pub = self._pubs.get(topic)
        if pub is None:
            pub = self.bus.session.declare_publisher(
                self.bus.key(topic),
                encoding=MSGPACK,
                congestion_control=zenoh.CongestionControl.DROP,
                priority=PRIORITY_OF_CONTROL if is_control(topic) else zenoh.Priority.DATA,
                express=not bulk,
            )
            self._pubs[topic] = pub
            self._seq[topic] = 0
        return pub

    def send(self, topic: str, msg: Message) -> Message:
        """Publish msg on topic. A zero stamp_ns means "now"; a set one is kept."""
        pub = self.declare(topic)
        self._seq[topic] += 1
        msg.seq = self._seq[topic]
        msg.src = self.bus.process
        if not msg.stamp_ns:
            msg.stamp_ns = time.time_ns()
        pub.put(encode(msg))
        return msg


@dataclasses.dataclass
class TopicStats:
    received: int = 0
    invalid: int = 0
    dropped: int = 0
    """Messages missing from seq gaps: lost on the bus or by a slow reader."""
    overflow: int = 0
    """Messages pushed out of our own bounded queue before update() read them."""
    last_recv_ns: int = 0


class SubMaster:
    """Subscribes to topics and keeps, for each, the latest message and its receive time.

    Topics may be Zenoh wildcards ("camera/*", "**"); messages are then filed under the
    concrete topic they came on. Topics listed in `queued` must not be missed: every message
    on them is also kept in order for `drain()`.
    """

    def __init__(
        self,
        bus: Bus,
        topics: Iterable[str],
        queued: Iterable[str] = (),
        queue_size: int = 8192,
        max_age_s: float = 0.5,
    ):
        self.bus = bus
        bus._submasters.append(self)
        self.max_age_s = max_age_s
        self.latest: dict[str, Message] = {}
        self.recv_ns: dict[str, int] = {}
        self.stats: dict[str, TopicStats] = collections.defaultdict(TopicStats)
        self.updated: set[str] = set()
        self._last_seq: dict[tuple[str, str], int] = {}
        self._wake = Wakeup()
        self._lock = threading.Lock()
        self._subs = []
        self._raw: list[tuple[collections.deque, bool, collections.Counter[str]]] = []
        self._queue: collections.deque[tuple[str, int, Message]] = collections.deque()
        queued = set(queued)
        for topic in list(topics) + [t for t in queued if t not in topics]:
            self._subscribe(topic, topic in queued, queue_size if topic in queued else 256)

    def _subscribe(self, topic: str, is_queued: bool, size: int) -> None:
        raw: collections.deque = collections.deque(maxlen=size)
        overflow: collections.Counter[str] = collections.Counter()
        lock = self._lock
        wake = self._wake

        def on_sample(sample: zenoh.Sample) -> None:
            item = (str(sample.key_expr), time.time_ns(), sample.payload.to_bytes())
            with lock:
                if len(raw) == raw.maxlen:
                    overflow[raw[0][0]] += 1  # the oldest, about to be pushed out
                raw.append(item)
            wake.set()

        self._subs.append(self.bus.session.declare_subscriber(self.bus.key(topic), on_sample))
        self._raw.append((raw, is_queued, overflow))

    def update(self, timeout: float = 0.0) -> int:
        """Decode what arrived; wait up to `timeout` seconds if nothing has. Returns count."""
        if timeout > 0 and not any(raw for raw, _, _ in self._raw):
            self._wake.wait(timeout)
        self._wake.clear()  # whatever set it is in the buffers, read below
        self.updated.clear()
        n = 0
        arrived: list[tuple[str, int, Message]] = []
        for raw, is_queued, overflow in self._raw:
            with self._lock:
                items = list(raw)
                raw.clear()
                lost = dict(overflow)
                overflow.clear()
            for key, count in lost.items():
                self.stats[self.bus.topic(key)].overflow += count
            for key, recv_ns, payload in items:
                topic = self.bus.topic(key)
                stats = self.stats[topic]
                try:
                    msg = decode(payload)
                except CodecError:
                    stats.invalid += 1
                    continue
                self._count_gap(topic, msg, stats)
                stats.received += 1
                stats.last_recv_ns = recv_ns
                self.latest[topic] = msg
                self.recv_ns[topic] = recv_ns
                self.updated.add(topic)
                if is_queued:
                    arrived.append((topic, recv_ns, msg))
                n += 1
        # Each subscription has its own buffer: merge them so drain() keeps arrival order.
        self._queue.extend(sorted(arrived, key=lambda item: item[1]))
        return n

    def _count_gap(self, topic: str, msg: Message, stats: TopicStats) -> None:
        key = (topic, msg.src)
        last = self._last_seq.get(key)
        if last is not None and msg.seq > last + 1:
            stats.dropped += msg.seq - last - 1
        self._last_seq[key] = msg.seq

    def wake(self) -> None:
        """End a waiting update() now: something else for its caller has arrived."""
        self._wake.set()

    def drain(self) -> list[tuple[str, int, Message]]:
        """Every queued-topic message since the last drain, in arrival order."""
        out = list(self._queue)
        self._queue.clear()
        return out

    def __getitem__(self, topic: str) -> Message | None:
        return self.latest.get(topic)

    def age_s(self, topic: str) -> float:
        recv = self.recv_ns.get(topic)
        return float("inf") if recv is None else (time.time_ns() - recv) / 1e9

    def fresh(self, topic: str, max_age_s: float | None = None) -> bool:
        return self.age_s(topic) <= (self.max_age_s if max_age_s is None else max_age_s)

    @property
    def invalid_total(self) -> int:
        return sum(s.invalid for s in self.stats.values())

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()


class Liveliness:
    """Who holds a liveliness token under `topic_expr` (on any machine), and the changes
    since last asked. Zenoh calls back on its own thread: only a dict and a list change
    there; callers read them on theirs."""

    def __init__(self, bus: Bus, topic_expr: str):
        self.bus = bus
        self._lock = threading.Lock()
        self._alive: dict[str, bool] = {}
        self._changes: list[tuple[str, bool, bool | None]] = []
        self._sub = bus.session.liveliness().declare_subscriber(
            bus.key(topic_expr), self._on_sample, history=True
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        topic = self.bus.topic(str(sample.key_expr))
        up = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            was = self._alive.get(topic)
            self._alive[topic] = up
            self._changes.append((topic, up, was))

    def alive(self) -> dict[str, bool]:
        """Every topic seen: True while its token is held, False once it went away."""
        with self._lock:
            return dict(self._alive)

    def take_changes(self) -> list[tuple[str, bool, bool | None]]:
        """(topic, up now, up before: None if never seen) for each change since the last call."""
        with self._lock:
            changes, self._changes = self._changes, []
            return changes

    def close(self) -> None:
        self._sub.undeclare()
