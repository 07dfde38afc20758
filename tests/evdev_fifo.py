"""A FIFO that stands in for /dev/input/eventN: real `struct input_event` bytes."""

from __future__ import annotations

import errno
import fcntl
import os
import struct
import time
from pathlib import Path

EVENT = struct.Struct("llHHi")  # tv_sec, tv_usec, type, code, value
EV_SYN, EV_KEY, EV_REL, EV_ABS = 0, 1, 2, 3
ABS = {"X": 0, "Y": 1, "Z": 2, "RX": 3, "RY": 4, "RZ": 5, "HAT0X": 16, "HAT0Y": 17}
REL = {"X": 0, "Y": 1, "Z": 2, "RX": 3, "RY": 4, "RZ": 5}
BTN = {
    "SOUTH": 0x130,
    "EAST": 0x131,
    "NORTH": 0x133,
    "WEST": 0x134,
    "TL": 0x136,
    "TR": 0x137,
    "0": 0x100,
    "1": 0x101,
}


class EventFifo:
    def __init__(self, path: Path):
        self.path = path
        os.mkfifo(path)
        self.fd: int | None = None

    def plug(self, timeout: float = 20.0) -> None:
        """Open the writing end once the device's reader has the FIFO open."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                fd = os.open(self.path, os.O_WRONLY | os.O_NONBLOCK)
                break
            except OSError as exc:
                if exc.errno != errno.ENXIO or time.monotonic() > deadline:
                    raise
                time.sleep(0.02)
        fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) & ~os.O_NONBLOCK)
        self.fd = fd

    def unplug(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    def send(self, *events: tuple[int, int, int]) -> int:
        """Write events then a SYN_REPORT, as one report; returns the write time (ns)."""
        now = time.time_ns()
        sec, usec = divmod(now // 1000, 1_000_000)
        data = b"".join(EVENT.pack(sec, usec, t, c, v) for t, c, v in events)
        data += EVENT.pack(sec, usec, EV_SYN, 0, 0)
        os.write(self.fd, data)
        return now

    def abs(self, **axes: int) -> int:
        return self.send(*[(EV_ABS, ABS[k], v) for k, v in axes.items()])

    def rel(self, **axes: int) -> int:
        return self.send(*[(EV_REL, REL[k], v) for k, v in axes.items()])

    def key(self, name: str, down: bool) -> int:
        return self.send((EV_KEY, BTN[name], int(down)))
