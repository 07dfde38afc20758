"""Keyboard input from a terminal (termios, cbreak mode): works over SSH and without X.

A terminal sends no key-release events, only the key again while it is held (key
repeat). So a key counts as held for `initial_hold_s` after its first press (long enough
to cover the repeat delay: 250 ms on the Linux console, 500 ms on many desktops, 660 ms
by Xorg's default) and for `repeat_hold_s` after
each repeat. Consequences: a short tap moves for about `initial_hold_s`; motion stops
about `repeat_hold_s` after the key is let go; and a terminal repeats only the last key
pressed, so two held keys (a diagonal) do not both stay held.
"""

from __future__ import annotations

import dataclasses
import os
import select
import sys
import termios
import threading
import time
import tty

from teledemo.processes.input_devices import EventFlag
from teledemo.processes.input_devices.keymap import KeyMapConfig
from teledemo.schemas import InputState

ESCAPES = {b"[A": "up", b"[B": "down", b"[C": "right", b"[D": "left", b"OA": "up",
           b"OB": "down", b"OC": "right", b"OD": "left"}  # fmt: skip
SPECIAL = {b"\r": "enter", b"\n": "enter", b"\x7f": "backspace", b"\x08": "backspace",
           b" ": "space", b"\t": "tab", b"\x03": "esc", b"\x04": "esc"}  # fmt: skip


@dataclasses.dataclass
class TerminalConfig(KeyMapConfig):
    """Terminal keyboard: the same key map as X11, and hold emulation timings."""

    tty: str = ""
    """Terminal device to read. Empty: standard input if it is a terminal, else the
    supervisor's terminal (TELEDEMO_TTY)."""
    initial_hold_s: float = 0.7
    repeat_hold_s: float = 0.12


def parse_keys(data: bytes) -> list[str]:
    """Key names in a chunk of terminal input. A lone ESC is the Esc key; any other escape
    sequence (Delete, Home, F-keys, Alt+key) is consumed whole, and only the arrows mean
    something, so no stray key quits the rig."""
    keys = []
    i = 0
    while i < len(data):
        byte = data[i : i + 1]
        if byte == b"\x1b":
            nxt = data[i + 1 : i + 2]
            if nxt in (b"[", b"O"):  # CSI or SS3: parameters, then one final byte
                j = i + 2
                while j < len(data) and not (0x40 <= data[j] <= 0x7E):
                    j += 1
                seq = data[i + 1 : j + 1]
                if seq in ESCAPES:
                    keys.append(ESCAPES[seq])
                i = j + 1
                continue
            if nxt:  # Alt+key arrives as ESC key: not Esc
                i += 2
                continue
            keys.append("esc")
        elif byte in SPECIAL:
            keys.append(SPECIAL[byte])
        elif 32 < data[i] < 127:
            keys.append(byte.decode().lower())
        i += 1
    return keys


class TerminalDevice:
    def __init__(self, cfg: TerminalConfig):
        self.cfg = cfg
        self.quit = False
        self.changed = EventFlag()
        path = cfg.tty or ("" if sys.stdin.isatty() else os.environ.get("TELEDEMO_TTY", ""))
        try:
            self.fd = os.open(path, os.O_RDONLY | os.O_NOCTTY) if path else os.dup(0)
        except OSError as exc:
            raise RuntimeError(f"input.terminal.tty: cannot open {path!r}: {exc}") from exc
        if not os.isatty(self.fd):
            os.close(self.fd)
            raise RuntimeError(
                "the terminal backend needs a terminal: run it from one, or set "
                "input.terminal.tty to a terminal device such as /dev/pts/N"
            )
        self._saved = termios.tcgetattr(self.fd)
        tty.setcbreak(self.fd)  # keys arrive at once, unechoed; Ctrl-C still signals
        self._until: dict[str, float] = {}
        self._tapped: set[str] = set()
        self._lock = threading.Lock()
        self._running = True
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while self._running:
            ready, _, _ = select.select([self.fd], [], [], 0.1)
            if not ready:
                continue
            try:
                data = os.read(self.fd, 64)
            except OSError:
                break
            if not data:
                break
            if data == b"\x1b":  # maybe the start of an arrow key: wait for the rest
                more, _, _ = select.select([self.fd], [], [], 0.03)
                if more:
                    data += os.read(self.fd, 8)
            now = time.monotonic()
            with self._lock:
                for key in parse_keys(data):
                    held = self._until.get(key, 0.0) > now
                    hold = self.cfg.repeat_hold_s if held else self.cfg.initial_hold_s
                    self._until[key] = now + hold
                    self._tapped.add(key)
            self.changed.set()

    def read(self) -> InputState:
        now = time.monotonic()
        with self._lock:
            held = {k for k, t in self._until.items() if t > now} | self._tapped
            self._tapped = set()
        axes, buttons = self.cfg.state(held)
        self.quit = self.quit or buttons.get("quit", False)
        return InputState(device="terminal", axes=axes, buttons=buttons)

    def wait(self, timeout: float) -> bool:
        return self.changed.wait(timeout)

    def close(self) -> None:
        self._running = False
        self._thread.join(timeout=1.0)
        try:
            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
        finally:
            os.close(self.fd)
