"""X11 keyboard through pynput: real press and release events, so holding moves."""

from __future__ import annotations

import dataclasses
import threading

from teledemo.processes.input_devices import EventFlag
from teledemo.processes.input_devices.keymap import KeyMapConfig
from teledemo.schemas import InputState


@dataclasses.dataclass
class KeyboardConfig(KeyMapConfig):
    """X11 keyboard (needs DISPLAY): the key map."""


class KeyboardDevice:
    """Tracks which keys are held from an X11 listener.

    A tap shorter than one tick still shows as pressed in the next read, so a quick press
    of Enter or Esc is never lost between two samples.
    """

    def __init__(self, cfg: KeyboardConfig):
        try:
            from pynput import keyboard  # needs an X server: import only for this backend
        except ImportError as exc:
            raise RuntimeError(
                f"the keyboard backend needs an X server ({exc}); over SSH or without a "
                "display use `input.device: terminal`"
            ) from exc
        self.cfg = cfg
        self.quit = False
        self.changed = EventFlag()
        self._held: set[str] = set()
        self._tapped: set[str] = set()
        self._lock = threading.Lock()
        self.listener = keyboard.Listener(on_press=self._on_press, on_release=self._on_release)
        self.listener.start()
        self.listener.wait()

    @staticmethod
    def _name(key: object) -> str | None:
        char = getattr(key, "char", None)
        if char:
            return char.lower()
        name = getattr(key, "name", None)
        return name.removesuffix("_l").removesuffix("_r") if name else None

    def _on_press(self, key: object) -> None:
        name = self._name(key)
        if name:
            with self._lock:
                self._held.add(name)
                self._tapped.add(name)
            self.changed.set()

    def _on_release(self, key: object) -> None:
        name = self._name(key)
        if name:
            with self._lock:
                self._held.discard(name)
            self.changed.set()

    def read(self) -> InputState:
        with self._lock:
            held = self._held | self._tapped
            self._tapped = set()
        axes, buttons = self.cfg.state(held)
        self.quit = self.quit or buttons.get("quit", False)
        return InputState(device="keyboard", axes=axes, buttons=buttons)

    def wait(self, timeout: float) -> bool:
        return self.changed.wait(timeout)

    def close(self) -> None:
        self.listener.stop()
