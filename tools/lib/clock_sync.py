"""The clock exchange over Zenoh: the launcher's machine answers clock/query with its
clock (ClockServer), and each agent measures its machine's offset to it and publishes it
on clock/offset/<machine> (ClockProbe). The arithmetic is common/clock.py's.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import zenoh

from teledemo.common.bus import Bus
from teledemo.common.clock import Estimate, Exchange, estimate
from teledemo.schemas import ClockOffset, ClockReply, ClockRequest, topics
from teledemo.schemas.codec import CodecError, decode, encode

log = logging.getLogger("clock")
BURST = 8
"""Exchanges per measurement: the one with the shortest round trip is kept."""
INTERVAL_S = 2.0
REPLY_TIMEOUT_S = 0.5


class ClockServer:
    """Answers every ClockRequest on Zenoh's own thread, as it is handed over: t2 is taken
    first thing, t3 just before the reply goes, so nothing of ours queues in between."""

    def __init__(self, bus: Bus, machine: str):
        self.bus = bus
        self.machine = machine
        self._queryable = bus.session.declare_queryable(bus.key(topics.CLOCK_QUERY), self._answer)

    def _answer(self, query: zenoh.Query) -> None:
        received = time.time_ns()
        try:
            request = decode(query.payload.to_bytes()) if query.payload else None
        except CodecError:
            return  # not a clock request: no answer, the asker's query times out
        if not isinstance(request, ClockRequest):
            return
        reply = ClockReply(
            machine=self.machine,
            request_sent_ns=request.sent_ns,
            received_ns=received,
            replied_ns=time.time_ns(),
            src=self.bus.process,
        )
        reply.stamp_ns = reply.replied_ns
        try:
            query.reply(query.key_expr, encode(reply), express=True)
        except zenoh.ZError as exc:  # the asker left: nothing to answer
            log.debug("clock reply not sent: %s", exc)

    def close(self) -> None:
        self._queryable.undeclare()


class ClockProbe:
    """Measures this machine's offset to the launcher's clock with a burst of exchanges
    every interval_s, on a thread of its own (a burst waits for its round trips), and
    hands each measurement to `publish`."""

    def __init__(
        self,
        bus: Bus,
        machine: str,
        publish: Callable[[ClockOffset], None],
        interval_s: float = INTERVAL_S,
        burst: int = BURST,
    ):
        self.bus = bus
        self.machine = machine
        self.publish = publish
        self.interval_s = interval_s
        self.burst = burst
        self.reference = ""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="clock-probe", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def exchange(self) -> tuple[str, Exchange] | None:
        """One request and its reply: the answering machine and the four stamps."""
        request = ClockRequest(machine=self.machine, sent_ns=0, src=self.bus.process)
        request.sent_ns = request.stamp_ns = time.time_ns()
        replies = self.bus.session.get(
            self.bus.key(topics.CLOCK_QUERY), payload=encode(request), timeout=REPLY_TIMEOUT_S,
            consolidation=zenoh.ConsolidationMode.NONE, express=True,
        )  # fmt: skip
        for reply in replies:
            returned = time.time_ns()
            if reply.ok is None:
                continue
            try:
                answer = decode(reply.ok.payload.to_bytes())
            except CodecError:
                continue
            if isinstance(answer, ClockReply) and answer.request_sent_ns == request.sent_ns:
                stamps = Exchange(request.sent_ns, answer.received_ns, answer.replied_ns, returned)
                return answer.machine, stamps
        return None

    def measure(self) -> tuple[str, Estimate] | None:
        """A burst against the first machine that answers; None if none did."""
        reference, exchanges = "", []
        for _ in range(self.burst):
            answered = self.exchange()
            if answered is None:
                continue
            machine, stamps = answered
            reference = reference or machine
            if machine == reference:  # one launcher per rig: another answering is ignored
                exchanges.append(stamps)
        found = estimate(exchanges)
        return (reference, found) if found else None

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                measured = self.measure()
            except zenoh.ZError as exc:  # the session is closing
                log.debug("clock measurement failed: %s", exc)
                measured = None
            if measured is not None:
                reference, est = measured
                if reference != self.reference:
                    log.info(
                        "clock: %+.3f ms from %s's (±%.3f ms, %d exchanges)",
                        est.offset_ns / 1e6, reference, est.uncertainty_ns / 1e6, est.samples,
                    )  # fmt: skip
                    self.reference = reference
                self.publish(
                    ClockOffset(
                        machine=self.machine,
                        reference=reference,
                        offset_ns=est.offset_ns,
                        uncertainty_ns=est.uncertainty_ns,
                        rtt_ns=est.rtt_ns,
                        sample_time_ns=est.sample_time_ns,
                        samples=est.samples,
                    )  # fmt: skip
                )
            self._stop.wait(self.interval_s)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=self.interval_s + self.burst * REPLY_TIMEOUT_S)
