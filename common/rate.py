"""Fixed-rate loops that measure themselves (openpilot's Ratekeeper, with jitter stats)."""

from __future__ import annotations

import collections
import math
import time


class Ratekeeper:
    """Sleeps so that successive `keep_time()` calls are one period apart.

    An iteration that misses its deadline by over 10% of a period is an overrun. A short
    stall (a virtual machine can pause for tens of ms) is caught up by running the next
    ticks back to back, so a 30 Hz loop still gives 30 ticks a second; a stall longer than
    `max_catch_up` periods restarts the schedule from now instead.
    """

    def __init__(self, rate_hz: float, window: int = 300, max_catch_up: int = 5):
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"rate must be a positive number of Hz, got {rate_hz!r}")
        self.period = 1.0 / rate_hz
        self.max_catch_up = max_catch_up
        self.overruns = 0
        self.frame = 0
        self._next = time.monotonic() + self.period
        self._last = None
        self._periods: collections.deque[float] = collections.deque(maxlen=window)

    def keep_time(self) -> bool:
        """Wait for the next tick. Returns True when this iteration overran."""
        self.frame += 1
        now = time.monotonic()
        remaining = self._next - now
        lagged = remaining < -0.1 * self.period
        if remaining > 0:
            time.sleep(remaining)
        if lagged:
            self.overruns += 1
        if remaining < -self.max_catch_up * self.period:
            self._next = time.monotonic() + self.period
        else:
            self._next += self.period
        tick = time.monotonic()
        if self._last is not None:
            self._periods.append(tick - self._last)
        self._last = tick
        return lagged

    def time_left(self) -> float:
        """Seconds until the next tick's deadline (negative when it has passed)."""
        return self._next - time.monotonic()

    @property
    def mean_period(self) -> float:
        return sum(self._periods) / len(self._periods) if self._periods else self.period

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.mean_period if self.mean_period > 0 else 0.0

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
