"""Linux input devices (evdev `struct input_event` streams) read through `inputs`.

`inputs` decodes the events but enumerates devices only at import (zeth/inputs#87) and
spins on end-of-file, so this module finds devices itself, turns EOF and ENODEV into an
unplug, and keeps trying to reopen: a pad unplugged and plugged back is picked up again.
A device is a path: /dev/input/eventN, a /dev/input/by-id link, or (in tests) a FIFO.
"""

from __future__ import annotations

import abc
import glob
import logging
import os
import threading
import time
from collections.abc import Callable, Iterable

import inputs

from teledemo.processes.input_devices import EventFlag, HeldKeys

log = logging.getLogger("input")

TROUBLESHOOTING = (
    "check `ls -la /dev/input` (the event nodes must be readable by you), add yourself "
    "to the input group (`sudo usermod -aG input $USER`) and log in again, or set "
    "input.{section}.path to the device's /dev/input/eventN"
)


class Unplugged(Exception):
    pass


class _EventNode(inputs.InputDevice):
    """An `inputs` device on any event path: no sysfs name lookup, EOF is an unplug."""

    def __init__(self, path: str, name: str):
        self._given_name = name
        # `inputs` parses a /dev/input/by-id style name; the real path is the override.
        super().__init__(
            inputs.devices, "/dev/input/by-id/teledemo-node-event-joystick", char_path_override=path
        )

    def _set_name(self) -> None:
        self.name = self._given_name

    def _get_data(self, read_size: int) -> bytes:
        data = self._character_device.read(read_size)
        if not data:
            raise Unplugged("end of file")
        return data

    def open(self) -> None:
        self._character_device  # noqa: B018 (the property opens the file)

    def close(self) -> None:
        if self._character_file:
            self._character_file.close()
            self._character_file = None


def device_name(path: str) -> str:
    node = os.path.basename(os.path.realpath(path))
    try:
        with open(f"/sys/class/input/{node}/device/name") as f:
            return f.read().strip()
    except OSError:
        return os.path.basename(path)


def find_devices(
    by_id_patterns: Iterable[str], name_words: Iterable[str]
) -> tuple[list[str], list[str]]:
    """Candidate device paths now, and every node looked at (for troubleshooting)."""
    tried: list[str] = []
    found: list[str] = []
    for pattern in by_id_patterns:
        for path in sorted(glob.glob(f"/dev/input/by-id/{pattern}")):
            tried.append(path)
            found.append(path)
    words = [w.lower() for w in name_words]

    def number(path: str) -> int:
        digits = "".join(ch for ch in os.path.basename(path) if ch.isdigit())
        return int(digits or 0)

    for path in sorted(glob.glob("/dev/input/event*"), key=number):
        tried.append(path)
        name = device_name(path).lower()
        if any(w in name for w in words) and os.path.realpath(path) not in map(
            os.path.realpath, found
        ):
            found.append(path)
    return found, tried


class EvdevReader:
    """Reads one event device on a thread; calls `on_event(ev_type, code, value)`.

    `connected` says whether a device is open. On unplug `on_disconnect()` runs and the
    reader goes back to looking for the device every `retry_s`. Each report (SYN) sets
    `changed`, or, with `on_report` set, calls it here on the reader's thread instead.
    """

    def __init__(
        self,
        section: str,
        path: str,
        discover: Callable[[], tuple[list[str], list[str]]],
        on_event: Callable[[str, str, int], None],
        on_disconnect: Callable[[], None],
        retry_s: float = 1.0,
    ):
        self.section = section
        self.path = path
        self.discover = discover
        self.on_event = on_event
        self.on_disconnect = on_disconnect
        self.retry_s = retry_s
        self.connected = False
        self.changed = EventFlag()
        self.on_report: Callable[[], None] | None = None
        self.last_event_ns = 0
        self._running = True
        self._last_problem = ""
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _problem(self, text: str) -> None:
        if text != self._last_problem:  # say it once, not every retry
            log.warning("%s", text)
            self._last_problem = text

    def _target(self) -> str | None:
        if self.path and self.path != "auto":
            if os.path.exists(self.path):
                return self.path
            self._problem(
                f"{self.section}: {self.path} does not exist (yet); "
                + TROUBLESHOOTING.format(section=self.section)
            )
            return None
        found, tried = self.discover()
        if found:
            return found[0]
        self._problem(
            f"{self.section}: no device found; tried {', '.join(tried) or 'no /dev/input nodes (none exist)'}; "
            + TROUBLESHOOTING.format(section=self.section)
        )
        return None

    def _run(self) -> None:
        while self._running:
            path = self._target()
            if path is None:
                time.sleep(self.retry_s)
                continue
            node = _EventNode(path, device_name(path))
            try:
                node.open()  # a FIFO blocks here until its writer appears
                self.connected = True
                self._last_problem = ""
                log.info("%s: reading %s (%s)", self.section, path, node.name)
                self.changed.set()
                while self._running:
                    for event in node.read():
                        self.last_event_ns = time.time_ns()
                        self.on_event(event.ev_type, event.code, event.state)
                        if event.ev_type == "Sync":
                            self._report()
            except PermissionError:
                self._problem(
                    f"{self.section}: permission denied on {path}; "
                    + TROUBLESHOOTING.format(section=self.section)
                )
            except (Unplugged, OSError) as exc:
                log.warning("%s: %s unplugged (%s)", self.section, path, exc)
            except Exception as exc:  # an event `inputs` cannot decode, a short read: reopen
                log.warning(
                    "%s: %s: %s: %s; reopening", self.section, path, type(exc).__name__, exc
                )
            finally:
                node.close()
                if self.connected:
                    self.connected = False
                    self.on_disconnect()
                    self.changed.set()
            time.sleep(self.retry_s)

    def _report(self) -> None:
        on_report = self.on_report
        if on_report is None:
            self.changed.set()
            return
        try:
            on_report()
        except Exception:  # the consumer's failure, not the device's: keep reading
            log.exception("%s: handling a report failed", self.section)

    def close(self) -> None:
        self._running = False


class EvdevDevice(abc.ABC):
    """What the gamepad and the spacemouse share: a reader thread on one event device,
    the raw values it last reported (under a lock) and the buttons held. A subclass
    files events in `_on_event` and turns `_snapshot()` into an InputState in `read()`."""

    def __init__(
        self,
        section: str,
        path: str,
        discover: Callable[[], tuple[list[str], list[str]]],
        retry_s: float,
    ):
        self.quit = False
        self._lock = threading.Lock()
        self._raw: dict = {}
        self.buttons = HeldKeys()
        self.reader = EvdevReader(
            section, path, discover, self._on_event, self._on_disconnect, retry_s
        )

    @abc.abstractmethod
    def _on_event(self, ev_type: str, code: str, value: int) -> None:
        """File one decoded event; runs on the reader thread, so take `_lock` for `_raw`."""

    def _on_disconnect(self) -> None:
        with self._lock:
            self._raw.clear()
        self.buttons.clear()

    def _snapshot(self) -> tuple[bool, dict, set[str]]:
        """(connected, a copy of the raw values, the buttons held or tapped since last)."""
        connected = self.reader.connected
        with self._lock:
            raw = dict(self._raw)
        return connected, raw, self.buttons.take()

    def wait(self, timeout: float) -> bool:
        return self.reader.changed.wait(timeout)

    def report_to(self, callback: Callable[[], None] | None) -> None:
        """Call `callback` on the reader's thread for each report instead of waking
        wait() (which then returns early only when the device comes or goes); None
        stops it."""
        self.reader.on_report = callback

    def close(self) -> None:
        self.reader.close()
