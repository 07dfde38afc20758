"""A subscriber for the network tests, run inside a network namespace:

    python -m tests.bus_listener KEYEXPR launch [--set KEY=VALUE ...]   # as the rig's tools do
    python -m tests.bus_listener KEYEXPR zenoh JSON                     # a bare Zenoh session

prints `ready` once its session is open, then `count N` (samples so far) every 0.2 s
until SIGTERM."""

from __future__ import annotations

import json
import signal
import sys
import threading

import zenoh

from teledemo.common.bus import zenoh_config
from teledemo.common.config import load_launch
from teledemo.common.node import open_bus


def main(argv: list[str]) -> int:
    key, how, *rest = argv
    if how == "launch":
        sets = [v for flag, v in zip(rest[::2], rest[1::2], strict=True) if flag == "--set"]
        bus = open_bus("listener", load_launch("launch.yaml", sets))
        session = bus.session
    else:
        bus = None
        session = zenoh.open(zenoh_config(json.loads(rest[0])))
    count = [0]
    lock = threading.Lock()

    def on_sample(_sample: zenoh.Sample) -> None:
        with lock:
            count[0] += 1

    sub = session.declare_subscriber(key, on_sample)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print("ready", flush=True)
    while not stop.wait(0.2):
        with lock:
            print(f"count {count[0]}", flush=True)
    sub.undeclare()
    if bus is not None:
        bus.close()
    else:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
