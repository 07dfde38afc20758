"""Put on PYTHONPATH for Python processes run under libfaketime by the tests.

libfaketime 0.9.10 (Debian 12) with FAKETIME_DONT_FAKE_MONOTONIC=1 fails
clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, ...) with EINVAL, and that is how Python's
time.sleep waits: every time.sleep raises OSError. A relative wait is not touched by it, so
time.sleep waits in select() here instead.
"""

import select
import time


def _sleep(seconds: float) -> None:
    if seconds < 0:
        raise ValueError("sleep length must be non-negative")
    select.select([], [], [], seconds)


time.sleep = _sleep
