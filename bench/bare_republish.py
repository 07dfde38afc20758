"""The baseline's mapper half in `teledemo bench realtime`: republish each message on receipt.

    python bench/bare_republish.py SETUP_JSON

SETUP_JSON: {"key", "out_key", "priority", "cpus", "zenoh"}, as bench/bare_input.py takes
them. Each message on `key` is put again on `out_key`, prefixed with time.time_ns() taken
just before the put (8 bytes, little-endian), as the mapper stamps its command just before
it sends it. It is the mapper without teledemo's code: the receive and the put, nothing else.
Messages are taken from a FIFO channel on this process's own thread, as Zenoh's docs ask
(no put inside a callback). Started by path beside bare_input.py, whose helpers it uses.
"""

from __future__ import annotations

import json
import sys
import time

import zenoh
from bare_input import control_publisher, open_session, schedule_every_thread


def main() -> None:
    setup = json.loads(sys.argv[1])
    schedule_every_thread(setup["priority"], setup["cpus"])
    session = open_session(setup["zenoh"])
    publisher = control_publisher(session, setup["out_key"])
    subscriber = session.declare_subscriber(setup["key"], zenoh.handlers.FifoChannel(4096))
    for sample in subscriber:  # ends when the session closes (the bench's SIGTERM)
        payload = sample.payload.to_bytes()
        publisher.put(time.time_ns().to_bytes(8, "little") + payload)


if __name__ == "__main__":
    main()
