"""The baseline's input half in `teledemo bench realtime`: read a gamepad, publish it.

    python bench/bare_input.py SETUP_JSON

SETUP_JSON: {"fifo", "key", "priority", "cpus", "zenoh"}. It reads Linux
`struct input_event` reports from the FIFO the bench writes, as the input process reads its
gamepad, and publishes the bytes of each report (up to its SYN_REPORT) on `key`. It is the
input process without teledemo's code: no decoding, no InputState, no msgpack, only the read
and the put, so bench/bare_republish.py's echo of it is what the OS and Zenoh alone cost.

It is started by path, not as a module, so that not even teledemo's packages are imported.
Before its Zenoh session starts any thread, every thread it has takes SCHED_FIFO `priority`
(0: normal) and `cpus` (empty: any), as common/realtime.py does for the rig's processes;
`zenoh` is the list of configs the rig's own sessions try in turn (the loopback meeting
ports), each a map of Zenoh config keys to their JSON (the whole config of that key, as the
bench's zenoh_config made it). Its publisher is declared as the rig's
control topics are: express, REAL_TIME priority, congestion control DROP.
"""

from __future__ import annotations

import json
import os
import struct
import sys
import time

import zenoh

EVENT = struct.Struct("llHHi")  # tv_sec, tv_usec, type, code, value


def schedule_every_thread(priority: int, cpus: list[int]) -> None:
    """SCHED_FIFO `priority` and `cpus` for every thread this process has, so the threads
    Zenoh starts later inherit them; a refusal is said on stderr and the process runs on."""
    for tid in (int(t) for t in os.listdir("/proc/self/task")):
        try:
            if cpus:
                os.sched_setaffinity(tid, cpus)
            if priority:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        except OSError as exc:
            print(f"{sys.argv[0]}: SCHED_FIFO {priority} refused: {exc.strerror}", file=sys.stderr)
            return


def open_session(configs: list[dict[str, str]]) -> zenoh.Session:
    """The first of the configs that opens (a meeting port another process holds fails)."""
    *candidates, last = configs
    for keys in candidates:
        try:
            return zenoh.open(zenoh_config(keys))
        except zenoh.ZError:
            continue
    return zenoh.open(zenoh_config(last))


def zenoh_config(keys: dict[str, str]) -> zenoh.Config:
    cfg = zenoh.Config()
    for key, value in keys.items():
        cfg.insert_json5(key, value)
    return cfg


def control_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher declared as the rig declares its control topics' (common/bus.py)."""
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.DROP,
        priority=zenoh.Priority.REAL_TIME,
        express=True,
    )


def main() -> None:
    setup = json.loads(sys.argv[1])
    schedule_every_thread(setup["priority"], setup["cpus"])
    session = open_session(setup["zenoh"])
    publisher = control_publisher(session, setup["key"])
    while not os.path.exists(setup["fifo"]):  # the bench makes it once its rig is up
        time.sleep(0.05)
    fd = os.open(setup["fifo"], os.O_RDONLY)
    pending = b""
    while chunk := os.read(fd, 4096):  # b"": the bench closed its end
        pending += chunk
        whole = len(pending) - len(pending) % EVENT.size
        start = 0
        for offset in range(0, whole, EVENT.size):
            _sec, _usec, ev_type, code, _value = EVENT.unpack_from(pending, offset)
            if ev_type == 0 and code == 0:  # SYN_REPORT: the report is whole
                publisher.put(pending[start : offset + EVENT.size])
                start = offset + EVENT.size
        pending = pending[start:]
    session.close()


if __name__ == "__main__":
    main()
