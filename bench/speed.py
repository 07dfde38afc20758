"""The machine's speed through a bench: a fixed pure-Python loop and a 64 MB memory copy,
timed in CPU time every few seconds by a process of its own at nice 19.

A virtual machine's CPU can run at about half its speed for minutes with nothing else
running in the guest and no steal time to show for it (another guest on the host's core,
by all signs), and every figure of a bench moves with it. So each bench reports the speed
it ran at. CPU time, not wall time: the time the sampler waits for a CPU does not count.
What the bench's own work does to the caches and memory it shares still does, so the
figures through a bench that keeps every CPU busy are slower than on a quiet machine. Two
figures, as they move apart: rendering, JPEG and video encoding lean on memory more than
the loop does.

    python bench/speed.py    prints the loop's ms and the copy's GB/s every few seconds
"""

from __future__ import annotations

import dataclasses
import os
import select
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

LOOP_ITERATIONS = 300_000
"""The loop's length: about 7 ms of CPU on a current server core at full speed."""
COPY_BYTES = 64 * 1024 * 1024
"""The memory copy's size: larger than a server CPU's L3 cache (32 MB is common), so it is
the memory that is timed."""
SAMPLE_EVERY_S = 5.0
"""Seconds between samples: each costs three loops and three copies, about 1% of a core."""
FIRST_SAMPLE_WAIT_S = 10.0
"""How long a bench waits for the sampler's first figures before it starts without them."""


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
    """The best of three runs of the loop: one slowed by an interrupt or a migration is not
    the machine's speed."""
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
    """The samples of one bench, and what the report and the JSON say of them."""

    loop_ms: list[float]
    """The samples, in order: CPU ms of the fixed loop (lower is faster)."""
    copy_gbps: list[float]
    """The same samples' memory copy, GB/s by CPU time (higher is faster)."""
    steal_s: float
    """Steal time over the bench, all CPUs."""
    sampler_failed: str = ""
    """Why the sampler stopped before the bench did, or ''."""

    def figures(self) -> dict:
        """Median, min and max of each figure, the sample count and the steal time."""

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
            "sampler_failed": self.sampler_failed or None,
        }

    def line(self) -> str:
        """The report's last line."""
        f = self.figures()
        failed = f"; the sampler {self.sampler_failed}" if self.sampler_failed else ""
        if not self.loop_ms:
            return f"machine speed: not sampled{failed}; steal time {f['steal_s']:.2f} s"
        return (
            f"machine speed, median of {f['samples']} samples through the bench: a fixed "
            f"Python loop took {f['loop_cpu_ms_p50']:.1f} ms of CPU ({f['loop_cpu_ms_min']:.1f} "
            f"to {f['loop_cpu_ms_max']:.1f}; lower is faster), a {COPY_BYTES >> 20} MB copy "
            f"ran at {f['copy_gbps_p50']:.1f} GB/s ({f['copy_gbps_min']:.1f} to "
            f"{f['copy_gbps_max']:.1f}){failed}; steal time {f['steal_s']:.2f} s"
        )


class SpeedProbe:
    """The sampler process for the length of a `with` block, its first figures taken before
    the block starts; `.result` once the block is over."""

    def __init__(self) -> None:
        self.result: Speed | None = None
        self._first = ""

    def __enter__(self) -> SpeedProbe:
        self._steal = steal_s()
        self._proc = subprocess.Popen(
            # The file, not the module: the package's __init__ would import the whole bench.
            [sys.executable, str(Path(__file__).resolve())],
            stdout=subprocess.PIPE,
            text=True,
            start_new_session=True,  # the bench's Ctrl-C is the bench's to handle
        )
        ready, _, _ = select.select([self._proc.stdout], [], [], FIRST_SAMPLE_WAIT_S)
        if ready:
            self._first = self._proc.stdout.readline()
        return self

    def __exit__(self, *exc: object) -> None:
        ended = self._proc.poll()
        self._proc.terminate()
        try:
            out, _ = self._proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            out, _ = self._proc.communicate()
        failed = ""
        if ended is not None:
            failed = f"ended with code {ended} before the bench did"
        elif self._proc.returncode != -signal.SIGTERM:
            failed = f"ended with code {self._proc.returncode} when stopped"
        fields = [line.split() for line in (self._first + out).splitlines()]
        samples = [pair for pair in fields if len(pair) == 2]
        self.result = Speed(
            loop_ms=[float(loop) for loop, _ in samples],
            copy_gbps=[float(copy) for _, copy in samples],
            steal_s=steal_s() - self._steal,
            sampler_failed=failed,
        )


def main() -> None:
    try:  # normal scheduling even under a real-time parent, then the lowest share of it
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass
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
