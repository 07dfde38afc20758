"""A flag that one thread waits on and others set: the wake-up of a loop from a Zenoh
callback or a device's reader thread."""

from __future__ import annotations

import threading


class Wakeup:
    """Set by any thread; wait() returns once it is set and clears it.

    threading.Event does the same through a Condition: Python code on both sides, a lock
    per wait and the setter's lock to take again on waking. This is one primitive lock,
    held while not set, so set() is a release and wait() an acquire, both in C. Between
    two SCHED_FIFO threads under two CPU hogs on the 2-core benchmark VM a wake-up took
    p50 57-69 / p99 116-130 µs, against 92-144 / 172-231 µs with an Event."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._lock.acquire()  # held: not set

    def set(self) -> None:
        try:
            self._lock.release()  # a primitive lock may be released by any thread
        except RuntimeError:  # already set
            pass

    def clear(self) -> None:
        self._lock.acquire(blocking=False)

    def wait(self, timeout: float) -> bool:
        """Wait until set, at most `timeout` seconds; True when it was set (now cleared)."""
        if timeout <= 0:
            return self._lock.acquire(blocking=False)
        return self._lock.acquire(timeout=timeout)
