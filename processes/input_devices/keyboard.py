"""X11 keyboard through pynput: real press and release events, so holding moves."""

from __future__ import annotations

import dataclasses

from teledemo.processes.input_devices import EventFlag, HeldKeys
from teledemo.processes.input_devices.keymap import KeyMapConfig
from teledemo.schemas import InputState


@dataclasses.dataclass
class KeyboardConfig(KeyMapConfig):
    """X11 keyboard (needs DISPLAY): the key map."""


class KeyboardDevice:
    """Tracks which keys are held from an X11 listener (taps latched, see HeldKeys)."""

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
        self.keys = HeldKeys()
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
            self.keys.set(name, True)
            self.changed.set()

    def _on_release(self, key: object) -> None:
        name = self._name(key)
        if name:
            self.keys.set(name, False)
            self.changed.set()

    def read(self) -> InputState:
        axes, buttons = self.cfg.state(self.keys.take())
        self.quit = self.quit or buttons.get("quit", False)
        return InputState(device="keyboard", axes=axes, buttons=buttons)

    def wait(self, timeout: float) -> bool:
        return self.changed.wait(timeout)

    def close(self) -> None:
        self.listener.stop()
