"""Operator input devices, one module each, chosen by launch.yaml `input.device`.

Every backend has a small config dataclass and a class with `read() -> InputState`
(a snapshot, never blocking), `wait(timeout)` (returns early when the device reports
something, so the input process publishes on the event, not on the next tick), `quit`
(the operator asked to quit) and `close()`. Axes are in [-1, 1]; buttons are held or not.
"""

from __future__ import annotations

import threading
from typing import Protocol

from teledemo.schemas import InputState


class InputDevice(Protocol):
    quit: bool

    def read(self) -> InputState: ...

    def wait(self, timeout: float) -> bool: ...

    def close(self) -> None: ...


class EventFlag:
    """Set by a device's reader thread when its state changed; the input loop waits on it."""

    def __init__(self) -> None:
        self._event = threading.Event()

    def set(self) -> None:
        self._event.set()

    def wait(self, timeout: float) -> bool:
        fired = self._event.wait(timeout)
        self._event.clear()
        return fired
