"""The baseline of `teledemo bench realtime`: a loop that does nothing but keep a rate.

    python -m teledemo.bench.bare_loop RATE_HZ PRIORITY CPUS SECONDS OUT

It keeps RATE_HZ for SECONDS on CPUS (comma-separated CPU numbers, or "any": where the
scheduler puts it, as the robot driver is on a machine of 2 CPUs), at SCHED_FIFO PRIORITY (0: as it was started;
the bench starts it normal), with the robot loop's own Ratekeeper, and writes every
tick's lateness in ns to OUT as JSON, with the wall time (time.time_ns) of its first and
last tick: the bench takes the robot loop's ticks of that same window. Its lateness is what the machine allows a loop
scheduled like the robot's: a virtual machine whose vCPU the host pauses makes every
loop on it late, and no scheduling inside the guest helps.

It sets the scheduling of its own thread only: threads started at import (numpy's BLAS
pool, which spins for a while) stay normal and cannot hold off the robot loop that the
baseline sits beside. Where SCHED_FIFO is refused (not root, no CAP_SYS_NICE, a kernel
that would let it hold a CPU) it runs normal, as the rig's processes do, and says why on
stderr in the words of common/realtime.py.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from teledemo.common.rate import Ratekeeper
from teledemo.common.realtime import raise_this_thread


def run(rate_hz: float, priority: int, cpus: list[int], seconds: float) -> dict:
    """{"lateness_ns": each tick's, "first_tick_ns", "last_tick_ns"}; cpus empty: any."""
    if cpus:
        os.sched_setaffinity(0, cpus)
    refused = raise_this_thread(priority) if priority else ""
    if refused:
        print(f"bare loop on CPUs {cpus or 'any'}: {refused}", file=sys.stderr)
    rk = Ratekeeper(rate_hz)
    lateness = []
    first_tick_ns = time.time_ns() + int(rk.time_left() * 1e9)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        rk.keep_time()
        lateness.append(int(rk.lateness_s * 1e9))
    return {"lateness_ns": lateness, "first_tick_ns": first_tick_ns, "last_tick_ns": time.time_ns()}


def main() -> None:
    rate_hz, priority, cpus, seconds, out = sys.argv[1:]
    cpu_list = [] if cpus == "any" else [int(c) for c in cpus.split(",")]
    ticks = run(float(rate_hz), int(priority), cpu_list, float(seconds))
    Path(out).write_text(json.dumps(ticks))


if __name__ == "__main__":
    main()
