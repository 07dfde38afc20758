"""Fixed-rate loops that measure themselves (openpilot's Ratekeeper, with lateness stats)."""

from __future__ import annotations

import collections
import math
import time


class Ratekeeper:
    """Sleeps until each tick's absolute deadline (start + k periods), so errors do not
    accumulate, and measures how late each tick began.

    Lateness is when `keep_time()` returned minus the deadline: the work of the tick before
    ran past it, or the process woke late. A tick over 10% of a period late missed its
    deadline. A short stall (a virtual machine can pause for tens of ms) is caught up by
    running the next ticks back to back, so a 30 Hz loop still gives 30 ticks a second; a
    stall longer than `max_catch_up` periods restarts the schedule from now instead.
    """

    def __init__(self, rate_hz: float, window: int = 300, max_catch_up: int = 5):
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"rate must be a positive number of Hz, got {rate_hz!r}")
        self.period = 1.0 / rate_hz
        self.max_catch_up = max_catch_up
        self.missed_deadlines = 0
        self.frame = 0
        self.lateness_s = 0.0
        """How late the last tick began, in seconds."""
        self._next = time.monotonic() + self.period
        self._last = None
        self._periods: collections.deque[float] = collections.deque(maxlen=window)
        self._lateness: collections.deque[float] = collections.deque(maxlen=window)

    def keep_time(self) -> bool:
        """Wait for the next tick. Returns True when it began past its deadline."""
        self.frame += 1
        deadline = self._next
        remaining = deadline - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)
        tick = time.monotonic()
        self.lateness_s = max(0.0, tick - deadline)
        self._lateness.append(self.lateness_s)
        missed = self.lateness_s > 0.1 * self.period
        if missed:
            self.missed_deadlines += 1
        if remaining < -self.max_catch_up * self.period:
            self._next = tick + self.period
        else:
            self._next += self.period
        if self._last is not None:
            self._periods.append(tick - self._last)
        self._last = tick
        return missed

    def time_left(self) -> float:
        """Seconds until the next tick's deadline (negative when it has passed)."""
        return self._next - time.monotonic()

    @property
    def mean_period(self) -> float:
        return sum(self._periods) / len(self._periods) if self._periods else self.period

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.mean_period if self.mean_period > 0 else 0.0

    def lateness_ms(self) -> tuple[float, float, float]:
        """p50, p99 and max of how late the ticks of the window began, in ms."""
        if not self._lateness:
            return 0.0, 0.0, 0.0
        late = sorted(self._lateness)
        n = len(late)
        return 1000.0 * late[n // 2], 1000.0 * late[min(n - 1, int(0.99 * n))], 1000.0 * late[-1]

    @property
    def jitter_p99_ms(self) -> float:
        """99th percentile of how far a period strayed from the nominal one, in ms."""
        if not self._periods:
            return 0.0
        errors = sorted(abs(p - self.period) for p in self._periods)
        return 1000.0 * errors[min(len(errors) - 1, int(0.99 * len(errors)))]

    @property
    def jitter_ms(self) -> float:
        """Standard deviation of the measured period, in milliseconds."""
        n = len(self._periods)
        if n < 2:
            return 0.0
        mean = self.mean_period
        return 1000.0 * math.sqrt(sum((p - mean) ** 2 for p in self._periods) / (n - 1))
