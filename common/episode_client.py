"""Episode control as request and reply, both ends of it.

A client sends an EpisodeControl as a Zenoh query: to the logger on episode/request, or
to the robot driver on robot/reset. The one process that serves the key answers that
asker alone with one EpisodeReply carrying the request's id; when nobody serves it, the
query ends with no reply, and the client says so (`NoAnswer`) instead of guessing.

Requests are idempotent by id (`Answerer` keeps the replies to recent ids), so a client
may ask again with the same id whenever it got no reply: the request is acted on once.
"""

from __future__ import annotations

import collections
import time
import uuid
from collections.abc import Callable

import zenoh

from teledemo.common.bus import Bus
from teledemo.schemas import EpisodeControl, EpisodeReply, topics
from teledemo.schemas.codec import CodecError, decode, encode

RETRY_S = 0.05
"""How soon a blocking request asks again after a query ended with no reply (a session
that has only just opened may not know the serving process yet)."""
GIVE_UP_POLL_S = 0.25
"""With `give_up`, how long one query may wait before the request asks `give_up` again."""
EVENT_ACTIONS: dict[str, list[tuple[str, bool | None]]] = {
    "toggle": [("toggle", None)],
    "stop_if_recording": [("stop_if_recording", None)],
    "start": [("start", None)],
    "stop": [("stop", None)],
    "stop_success": [("stop", True)],
    "stop_failure": [("stop", False)],
    "discard": [("discard", None)],
    "label_success": [("label", True)],
    "label_failure": [("label", False)],
    "rerecord": [("discard", None), ("start", None)],
}
"""What an operator's episode button asks the logger: (action, success) requests, in
order. The mapper's device buttons and the web pages' buttons name these."""


class NoAnswer(Exception):
    """Nobody answered a request within its timeout."""


def new_request_id() -> str:
    return uuid.uuid4().hex


class EpisodeClient:
    """Asks the logger and the robot driver, from any process that has a bus.

    `request()` and `reset()` wait for the reply; `send()` and `send_reset()` return at
    once and their replies come out of `replies()` later, for loops that must never wait
    (the mapper's, the dashboard's)."""

    def __init__(self, bus: Bus):
        self.bus = bus
        self._seq = 0
        self._pending: collections.deque[tuple[EpisodeControl, str, zenoh.Handler]] = (
            collections.deque()
        )

    def request(
        self,
        action: str,
        *,
        task: str = "",
        success: bool | None = None,
        request_id: str | None = None,
        timeout_s: float = 2.0,
        give_up: Callable[[], bool] | None = None,
    ) -> EpisodeReply:
        """Ask the logger; its reply (ok, refused or error), or NoAnswer after timeout_s,
        or as soon as `give_up()` is true (a process asked to stop must not wait)."""
        req = self._control(action, task, success, request_id)
        return self._ask(topics.EPISODE_REQUEST, req, timeout_s, "logger", give_up)

    def reset(
        self,
        timeout_s: float = 2.0,
        give_up: Callable[[], bool] | None = None,
        seed: int | None = None,
    ) -> EpisodeReply:
        """Ask the robot driver for a new scene (from `seed`, or a random one); the reply
        carries its scene_seed."""
        req = self._control("reset", "", None, None)
        req.seed = seed
        return self._ask(topics.ROBOT_RESET, req, timeout_s, "robot driver", give_up)

    def send(
        self,
        action: str,
        *,
        task: str = "",
        success: bool | None = None,
        request_id: str | None = None,
        timeout_s: float = 2.0,
    ) -> EpisodeControl:
        """Ask the logger without waiting; the request sent (its id names the reply)."""
        req = self._control(action, task, success, request_id)
        return self._send(topics.EPISODE_REQUEST, req, timeout_s, "logger")

    def send_reset(self, timeout_s: float = 2.0) -> EpisodeControl:
        """Ask the robot driver for a new scene without waiting."""
        req = self._control("reset", "", None, None)
        return self._send(topics.ROBOT_RESET, req, timeout_s, "robot driver")

    def _send(self, topic: str, req: EpisodeControl, timeout_s: float, who: str) -> EpisodeControl:
        key = self.bus.key(topic)
        handler = self.bus.session.get(
            key, zenoh.handlers.FifoChannel(4), payload=encode(req), timeout=timeout_s,
            consolidation=zenoh.ConsolidationMode.NONE,
        )  # fmt: skip
        self._pending.append((req, f"no {who} answered on {key} within {timeout_s:g} s", handler))
        return req

    def replies(self) -> list[tuple[EpisodeControl, EpisodeReply | NoAnswer]]:
        """The sent requests that were answered, or that nobody answered, since the last
        call, in the order they were sent (one still waiting holds back those after it,
        for at most its timeout); never waits."""
        done: list[tuple[EpisodeControl, EpisodeReply | NoAnswer]] = []
        while self._pending:
            req, no_answer, handler = self._pending[0]
            outcome = self._poll(handler, no_answer)
            if outcome is None:
                break
            self._pending.popleft()
            done.append((req, outcome))
        return done

    @property
    def waiting(self) -> int:
        """Sent requests with no reply yet."""
        return len(self._pending)

    def _control(
        self, action: str, task: str, success: bool | None, request_id: str | None
    ) -> EpisodeControl:
        self._seq += 1
        return EpisodeControl(
            action=action, request_id=request_id or new_request_id(), task=task,
            success=success, seq=self._seq, stamp_ns=time.time_ns(), src=self.bus.process,
        )  # fmt: skip

    def _ask(
        self,
        topic: str,
        req: EpisodeControl,
        timeout_s: float,
        who: str,
        give_up: Callable[[], bool] | None,
    ) -> EpisodeReply:
        key = self.bus.key(topic)
        payload = encode(req)
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            if give_up is not None:
                if give_up():
                    raise NoAnswer(f"gave up waiting for a {who} on {key}")
                left = min(left, GIVE_UP_POLL_S)  # then ask again: the same id, acted on once
            replies = self.bus.session.get(
                key, payload=payload, timeout=left, consolidation=zenoh.ConsolidationMode.NONE
            )  # a reply as soon as it comes, not held back to the query's end
            for reply in replies:
                if reply.ok is not None:
                    return _reply(reply, key)
            time.sleep(min(RETRY_S, max(0.0, deadline - time.monotonic())))
        raise NoAnswer(f"no {who} answered on {key} within {timeout_s:g} s")

    @staticmethod
    def _poll(handler: zenoh.Handler, no_answer: str) -> EpisodeReply | NoAnswer | None:
        try:
            while (reply := handler.try_recv()) is not None:
                if reply.ok is not None:
                    return _reply(reply, no_answer)
        except zenoh.ZError:  # the query ended (timed out, or nobody serves the key)
            return NoAnswer(no_answer)
        except CodecError as exc:
            return NoAnswer(str(exc))
        return None


def describe(reply: EpisodeReply) -> str:
    """One line for people: what was done, or what was refused and why."""
    if reply.action == "reset":
        return f"reset: scene seed {reply.scene_seed}" if reply.ok else reply.message
    if not reply.ok:
        return f"{reply.action} {reply.result} ({reply.reason}): {reply.message}"
    where = f"episode {reply.episode_index}" if reply.episode_index >= 0 else "no episode"
    return f"{reply.state}: {where} {reply.message}".rstrip()


def _reply(reply: zenoh.Reply, where: str) -> EpisodeReply:
    try:
        msg = decode(reply.ok.payload.to_bytes(), expect=EpisodeReply)
    except CodecError as exc:  # another teledemo version answered
        raise CodecError(f"an answer on {where} we cannot read: {exc}") from exc
    assert isinstance(msg, EpisodeReply)
    return msg


class Answerer:
    """The serving end: a queryable whose queries are answered from the owner's loop.

    Zenoh callbacks must not block or call Zenoh, so the callback only keeps the query
    (at most `backlog`; an older one left over times out at its client) and calls `wake`,
    which lets the owner's loop wait on its own events and still answer at once.
    `answer()` (called each loop turn) takes the queries, acts through `handle(request,
    recv_ns)` and replies. Each request gets exactly one reply with its id; a repeated id
    gets the reply it got before, and `handle` is not called again."""

    def __init__(
        self,
        bus: Bus,
        topic: str,
        handle: Callable[[EpisodeControl, int], EpisodeReply],
        remember: int = 256,
        wake: Callable[[], None] | None = None,
        backlog: int = 256,
    ):
        self.bus = bus
        self.handle = handle
        self.remember = remember
        self._queries: collections.deque[zenoh.Query] = collections.deque(maxlen=backlog)

        def on_query(query: zenoh.Query) -> None:  # a Zenoh thread: keep it, wake, return
            self._queries.append(query)
            if wake is not None:
                wake()

        self._queryable = bus.session.declare_queryable(bus.key(topic), on_query)
        self._replies: collections.OrderedDict[str, EpisodeReply] = collections.OrderedDict()
        self._seq = 0

    def answer(self) -> int:
        """Answer every query that arrived; how many."""
        n = 0
        while self._queries:
            query = self._queries.popleft()
            recv_ns = time.time_ns()
            reply = self._reply_to(query.payload.to_bytes() if query.payload else b"", recv_ns)
            query.reply(query.key_expr, encode(reply))
            query.drop()
            n += 1
        return n

    def _reply_to(self, payload: bytes, recv_ns: int) -> EpisodeReply:
        try:
            req = decode(payload, expect=EpisodeControl)
        except CodecError as exc:
            return self._stamp(EpisodeReply(
                request_id="", action="", result="refused", reason="bad_request",
                message=f"not an episode_control request: {exc}",
            ))  # fmt: skip
        assert isinstance(req, EpisodeControl)
        if not req.request_id:
            return self._stamp(EpisodeReply(
                request_id="", action=req.action, result="refused", reason="bad_request",
                message="the request has no request_id",
            ))  # fmt: skip
        known = self._replies.get(req.request_id)
        if known is not None:
            return known
        reply = self._stamp(self.handle(req, recv_ns))
        self._replies[req.request_id] = reply
        while len(self._replies) > self.remember:
            self._replies.popitem(last=False)
        return reply

    def _stamp(self, reply: EpisodeReply) -> EpisodeReply:
        if not reply.seq:
            self._seq += 1
            reply.seq = self._seq
        reply.stamp_ns = reply.stamp_ns or time.time_ns()
        reply.src = reply.src or self.bus.process
        return reply

    def close(self) -> None:
        self._queryable.undeclare()
