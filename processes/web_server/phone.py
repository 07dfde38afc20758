"""What a page sends, checked before it reaches the bus: each page's clock (its offset from
the server's pings, which moves a phone's event stamps onto this machine's clock), the
rate limit on control messages, and phone samples."""

from __future__ import annotations

import collections
import math
import time

from teledemo.common.clock import Exchange, estimate
from teledemo.schemas import (
    PhoneSample,
)

PING_EVERY_S = 2.0


PINGS_AT_CONNECT = 10


FIRST_PINGS_EVERY_S = 0.1
"""A new page's first pings are spaced over its first second: a page still loading answers
late, and a burst sent at once would all wait behind its scripts, leaving no fast exchange
to take the offset from (one answered 90 ms late puts the offset off by about 45 ms)."""


CLOCK_SAMPLES = 16
"""Pings kept per page; the offset is the fastest one's."""


class RateLimit:
    """A token bucket: `rate_hz` a second on average, `burst` at once."""

    def __init__(self, rate_hz: float, burst: int):
        self.rate, self.burst = rate_hz, float(burst)
        self.level, self.t = float(burst), time.monotonic()

    def allow(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        self.level = min(self.burst, self.level + (now - self.t) * self.rate)
        self.t = now
        if self.level >= 1.0:
            self.level -= 1.0
            return True
        return False


class PageClock:
    """A page's clock against this machine's, NTP-style (common/clock.py): the server
    sends a ping, the page answers with its own time, and of the recent exchanges the
    fastest one tells the offset (the page's clock minus ours) within half its round trip."""

    def __init__(self, keep: int = CLOCK_SAMPLES):
        self._sent: dict[int, int] = {}
        self._exchanges: collections.deque[Exchange] = collections.deque(maxlen=keep)
        self._next_id = 0
        self.offset_ns = 0
        self.rtt_ns = 0
        """The exchange used (0: none answered yet)."""

    def ping(self, now_ns: int | None = None) -> dict:
        self._next_id += 1
        self._sent[self._next_id] = time.time_ns() if now_ns is None else now_ns
        while len(self._sent) > 2 * CLOCK_SAMPLES:
            self._sent.pop(next(iter(self._sent)))
        return {"type": "ping", "id": self._next_id}

    def pong(self, ping_id: int, page_ns: int, now_ns: int | None = None) -> None:
        sent = self._sent.pop(ping_id, None)
        if sent is None:
            return
        returned = time.time_ns() if now_ns is None else now_ns
        # We ask and the page answers at once: its one stamp is both t2 and t3.
        self._exchanges.append(Exchange(sent, page_ns, page_ns, returned))
        best = estimate(self._exchanges)
        if best is not None:  # an Exchange's offset is ours minus the page's
            self.offset_ns, self.rtt_ns = -best.offset_ns, best.rtt_ns

    def to_local(self, page_ns: int) -> int:
        return page_ns - self.offset_ns


def _number(value: object, lo: float, hi: float, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{what} must be a finite number, got {value!r}")
    return max(lo, min(hi, float(value)))


def phone_sample(msg: dict, client: str, clock: PageClock, recv_ns: int) -> PhoneSample:
    """A page's phone message as a PhoneSample, its stamp moved onto this clock (never
    later than its receipt); ValueError, naming the field, for anything malformed."""
    try:
        seq = int(msg["seq"])
        page_ns = int(_number(msg["t"], 0, math.inf, "t") * 1e6)
        stick = msg.get("stick") or [0.0, 0.0]
        if not isinstance(stick, list) or len(stick) != 2:
            raise ValueError("stick must be [x, y]")
        orientation = msg.get("orientation") or []
        xr = msg.get("xr") or []
        if not isinstance(orientation, list) or len(orientation) not in (0, 3):
            raise ValueError("orientation must be [alpha, beta, gamma]")
        if not isinstance(xr, list) or len(xr) not in (0, 7):
            raise ValueError("xr must be [x, y, z, qw, qx, qy, qz]")
        sample = PhoneSample(
            client=client,
            page_seq=seq,
            page_stamp_ns=page_ns,
            clock_offset_ns=clock.offset_ns,
            clock_rtt_ns=clock.rtt_ns,
            held=msg.get("held") is True,
            stick=[_number(v, -1, 1, "stick") for v in stick],
            lift=_number(msg.get("lift", 0.0), -1, 1, "lift"),
            orientation=[_number(v, -360, 360, "orientation") for v in orientation],
            xr_pose=[_number(v, -100, 100, "xr") for v in xr],
            gripper=_number(msg.get("gripper", 0.0), 0, 1, "gripper"),
        )
    except (KeyError, TypeError) as exc:
        raise ValueError(f"a phone message needs seq and t: {exc}") from None
    sample.stamp_ns = min(clock.to_local(page_ns), recv_ns) if clock.rtt_ns else recv_ns
    sample.received_ns = recv_ns
    return sample
