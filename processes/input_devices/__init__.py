"""Operator input devices, one module each, chosen by launch.yaml `input.device`.

Every backend has a small config dataclass and a class with `read() -> InputState`
(a snapshot, never blocking), `wait(timeout)` (returns early when the device reports
something, so the input process publishes on the event, not on the next tick), `quit`
(the operator asked to quit) and `close()`. Axes are in [-1, 1]; buttons are held or not.
A device read on a thread of its own may also have `report_to(callback)`: it then calls
callback() on that thread for each report, and the input process publishes from there
instead of waking its loop (one thread hop less between the device and the bus).
"""

from __future__ import annotations

import threading
from typing import Protocol

from teledemo.common.wakeup import Wakeup
from teledemo.schemas import InputState


class InputDevice(Protocol):
    quit: bool

    def read(self) -> InputState: ...

    def wait(self, timeout: float) -> bool: ...

    def close(self) -> None: ...


class HeldKeys:
    """Which keys or buttons are down, from press and release events on another thread.

    A press is also latched until the next take(), so a tap shorter than one read (Enter,
    Esc, a button) is still seen once.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._held: set[str] = set()
        self._tapped: set[str] = set()

    def set(self, name: str, down: bool) -> None:
        with self._lock:
            if down:
                self._held.add(name)
                self._tapped.add(name)
            else:
                self._held.discard(name)

    def clear(self) -> None:
        with self._lock:
            self._held.clear()
            self._tapped.clear()

    def take(self) -> set[str]:
        """Held now, or pressed since the last take()."""
        with self._lock:
            out = self._held | self._tapped
            self._tapped = set()
        return out


class EventFlag(Wakeup):
    """Set by a device's reader thread when its state changed; the input loop waits on it."""
