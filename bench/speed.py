"""The machine's speed through a bench: a fixed pure-Python loop and a 64 MB memory copy,
timed in CPU time every few seconds by a process of its own at nice 19.

A virtual machine's CPU can run at about half its speed for minutes with nothing else
running in the guest and no steal time to show for it (another guest on the host's core,
by all signs), and every figure of a bench moves with it. So each bench reports the
speed it ran at. CPU time, not wall time: a busy machine delays the loop, it does not make
it take more CPU. Two figures, as they move apart: rendering, JPEG and video encoding
lean on memory more than the loop does.

    python -c "from teledemo.bench.speed import main; main()"
        prints the loop's ms and the copy's GB/s every few seconds
"""

from __future__ import annotations

import dataclasses
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

LOOP_ITERATIONS = 300_000
"""The loop's length: about 8 ms of CPU on a 2.6 GHz AMD EPYC core at full speed."""
COPY_BYTES = 64 * 1024 * 1024
"""The memory copy's size: twice the 32 MB L3 cache of the AMD EPYC VMs the README's
figures come from, so it is the memory that is timed."""
SAMPLE_EVERY_S = 5.0
"""Seconds between samples: each costs three loops and three copies, about 1% of a core."""


def loop_cpu_ms() -> float:
    """CPU time of one run of the fixed loop, in ms."""
    start = time.thread_time()
    total = 0
    for i in range(LOOP_ITERATIONS):
        total += i
    return (time.thread_time() - start) * 1e3


def copy_gbps(source: np.ndarray, target: np.ndarray) -> float:
    """GB/s of one copy of `source` into `target`, by CPU time."""
    start = time.thread_time()
    np.copyto(target, source)
    return source.nbytes / 1e9 / max(time.thread_time() - start, 1e-9)


def sample_ms() -> float:
    """The best of three runs of the loop: one cut short by an interrupt or a migration is
    not the machine's speed."""
    return min(loop_cpu_ms() for _ in range(3))


def steal_s() -> float:
    """Seconds the hypervisor ran something else while this machine's CPUs had work, summed
    over the CPUs since boot (the `steal` column of /proc/stat); 0 where it is not kept."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


@dataclasses.dataclass
class Speed:
    loop_ms: list[float]
    """The samples, in order: CPU ms of the fixed loop (lower is faster)."""
    copy_gbps: list[float]
    """The same samples' memory copy, GB/s by CPU time (higher is faster)."""
    steal_s: float
    """Steal time over the bench, all CPUs."""

    def figures(self) -> dict:
        def spread(name: str, values: list[float]) -> dict:
            if not values:
                return {f"{name}_p50": None, f"{name}_min": None, f"{name}_max": None}
            return {
                f"{name}_p50": round(statistics.median(values), 2),
                f"{name}_min": round(min(values), 2),
                f"{name}_max": round(max(values), 2),
            }

        return {
            **spread("loop_cpu_ms", self.loop_ms),
            **spread("copy_gbps", self.copy_gbps),
            "samples": len(self.loop_ms),
            "steal_s": round(self.steal_s, 2),
        }

    def line(self) -> str:
        f = self.figures()
        if not self.loop_ms:
            return f"machine speed: not sampled; steal time {f['steal_s']:.2f} s"
        return (
            f"machine speed, median of {f['samples']} samples through the bench: a fixed "
            f"Python loop took {f['loop_cpu_ms_p50']:.1f} ms of CPU ({f['loop_cpu_ms_min']:.1f} "
            f"to {f['loop_cpu_ms_max']:.1f}; lower is faster), a 64 MB copy ran at "
            f"{f['copy_gbps_p50']:.1f} GB/s ({f['copy_gbps_min']:.1f} to "
            f"{f['copy_gbps_max']:.1f}); steal time {f['steal_s']:.2f} s"
        )


class SpeedProbe:
    """The sampler process for the length of a `with` block; `.result` once it is over."""

    def __init__(self) -> None:
        self.result: Speed | None = None

    def __enter__(self) -> SpeedProbe:
        self._steal = steal_s()
        self._proc = subprocess.Popen(
            # -c, not -m: this package's __init__ imports this module already
            [sys.executable, "-c", "from teledemo.bench.speed import main; main()"],
            stdout=subprocess.PIPE,
            text=True,
            start_new_session=True,  # the bench's Ctrl-C is the bench's to handle
        )
        return self

    def __exit__(self, *exc: object) -> None:
        self._proc.terminate()
        out, _ = self._proc.communicate(timeout=10)
        samples = [line.split() for line in out.splitlines() if len(line.split()) == 2]
        self.result = Speed(
            loop_ms=[float(loop) for loop, _ in samples],
            copy_gbps=[float(copy) for _, copy in samples],
            steal_s=steal_s() - self._steal,
        )


def main() -> None:
    os.nice(19)
    source = np.ones(COPY_BYTES, np.uint8)
    target = source.copy()  # both written once now: no page faults in the timing
    try:
        while True:
            loop = sample_ms()
            copy = max(copy_gbps(source, target) for _ in range(3))
            print(f"{loop:.3f} {copy:.3f}", flush=True)
            time.sleep(SAMPLE_EVERY_S)
    except (KeyboardInterrupt, BrokenPipeError):
        pass


if __name__ == "__main__":
    main()
