"""Real-time scheduling for a process: SCHED_FIFO priority, CPU affinity, nice.

Applied to every thread the process has (numpy's BLAS pool starts at import) before it
opens its Zenoh session, so the threads Zenoh's runtime starts then inherit it (Linux
threads take their creator's policy, priority, nice and affinity). Where the OS
refuses (no root or CAP_SYS_NICE, RLIMIT_RTPRIO 0, a container), the process runs as a
normal one and says once what would allow it. A kernel that leaves normal tasks nothing
of a CPU a real-time process spins on is refused too: RT throttling off
(sched_rt_runtime_us -1), or set to its whole period on a kernel older than 6.12 (from
6.12 the fair server keeps 5% back for normal tasks that wait on such a CPU; the throttle
off is still refused there, as the one setting that says nobody meant to keep any back).
"""

from __future__ import annotations

import dataclasses
import os
import resource
import sys
from pathlib import Path
from typing import Literal

RT_RUNTIME = Path("/proc/sys/kernel/sched_rt_runtime_us")
RT_PERIOD = Path("/proc/sys/kernel/sched_rt_period_us")
FAIR_SERVER_SINCE = (6, 12)
HOW_TO_ALLOW = (
    "to allow it: run as root, or `sudo setcap cap_sys_nice+ep {python}`, or add "
    "'{user} - rtprio 99' to /etc/security/limits.conf and log in again (`ulimit -r` then "
    "shows 99)"
)


@dataclasses.dataclass
class RealtimeConfig:
    """A process entry's `realtime:` in launch.yaml."""

    priority: int = 0
    """SCHED_FIFO priority, 1 (lowest) to 99; 0 runs the process with normal scheduling."""
    cpus: list[int] | Literal["control", "others"] = dataclasses.field(default_factory=list)
    """CPUs the process may run on (its threads too); empty: any. `control`: the last CPU
    the process may use, on a machine with three or more, so the control path has a core
    the renderers leave alone; `others`: all but that one. With two CPUs or fewer, where
    a core of its own would starve the cameras, both mean any."""
    nice: int = 0
    """Nice value for a process with normal scheduling, -20 to 19: lower takes more of
    the CPU (below 0 needs the same rights as a priority). For a process whose libraries
    busy-wait, where SCHED_FIFO would keep the kernel's own work (the tty layer that
    delivers a serial reply) off the CPU it spins on."""

    def __post_init__(self) -> None:
        if not 0 <= self.priority <= 99:
            raise ValueError(f"priority must be 0 (off) to 99, not {self.priority}")
        if not -20 <= self.nice <= 19:
            raise ValueError(f"nice must be -20 to 19, not {self.nice}")
        if self.priority and self.nice:
            raise ValueError("nice applies to normal scheduling only: set priority 0 or nice 0")
        if isinstance(self.cpus, list) and any(c < 0 for c in self.cpus):
            raise ValueError(f"cpus must be CPU numbers, not {self.cpus}")

    def describe(self) -> str:
        what = f"SCHED_FIFO priority {self.priority}" if self.priority else "normal scheduling"
        if self.nice:
            what += f", nice {self.nice}"
        if self.cpus:
            what += f", CPUs {self.cpus}"
        return what


def resolve_cpus(cpus: list[int] | str, allowed: list[int]) -> list[int]:
    """The CPU numbers a `cpus:` value means, given the CPUs the process may use now."""
    if isinstance(cpus, list):
        return cpus
    if len(allowed) < 3:
        return []
    return [allowed[-1]] if cpus == "control" else allowed[:-1]


@dataclasses.dataclass
class Applied:
    """What the process got: `realtime` True when SCHED_FIFO is in force."""

    realtime: bool
    summary: str
    """One line for the log and the heartbeat."""
    refused: str = ""
    """Why some of it was refused, with the fix; empty when all was applied."""


def threads() -> list[int]:
    """This process's thread ids: those started at import time (numpy's BLAS pool) too."""
    try:
        return sorted(int(t) for t in os.listdir("/proc/self/task"))
    except OSError:
        return [0]


def apply(cfg: RealtimeConfig) -> Applied:
    """Apply `cfg` to every thread of the process, and so to every thread it starts from
    now on (a thread inherits its creator's)."""
    refused = []
    tids = threads()
    cpus = resolve_cpus(cfg.cpus, sorted(os.sched_getaffinity(0)))
    if cpus:
        try:
            for tid in tids:
                os.sched_setaffinity(tid, cpus)
        except OSError as exc:
            refused.append(f"CPUs {cpus} refused ({exc.strerror})")
    if cfg.nice:
        try:
            for tid in tids:
                os.setpriority(os.PRIO_PROCESS, tid, cfg.nice)  # Linux: per thread
        except OSError as exc:
            refused.append(f"nice {cfg.nice} refused ({exc.strerror}; {_how_to_allow()})")
    realtime = False
    if cfg.priority:
        problem = _realtime_problem(cfg.priority)
        if not problem:
            try:
                for tid in tids:
                    os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(cfg.priority))
                realtime = True
            except OSError as exc:
                problem = f"{exc.strerror}; " + _how_to_allow()
        if problem:
            refused.append(f"SCHED_FIFO priority {cfg.priority} refused ({problem})")
    return Applied(realtime=realtime, summary=current(), refused="; ".join(refused))


def raise_this_thread(priority: int) -> str:
    """SCHED_FIFO at `priority` for the calling thread alone (Linux schedules threads, not
    processes), for the one thread of a normal process that serves a control path; why it
    was refused, or ''."""
    problem = _realtime_problem(priority)
    if not problem:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except OSError as exc:
            problem = f"{exc.strerror}; " + _how_to_allow()
    return f"SCHED_FIFO priority {priority} refused ({problem})" if problem else ""


def _realtime_problem(priority: int) -> str:
    """Why SCHED_FIFO at `priority` cannot or must not be had here, or ''."""
    try:
        runtime, period = int(RT_RUNTIME.read_text()), int(RT_PERIOD.read_text())
    except (OSError, ValueError):
        pass  # not Linux's /proc: let the call say
    else:
        guard = guard_problem(runtime, period, os.uname().release)
        if guard:
            return guard
    if os.geteuid() != 0:
        soft, _hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
        if soft != resource.RLIM_INFINITY and soft < priority:
            return f"RLIMIT_RTPRIO is {soft} (`ulimit -r`); " + _how_to_allow()
    return ""


def guard_problem(runtime_us: int, period_us: int, release: str) -> str:
    """Why this kernel would let a spinning real-time process hold a CPU from every normal
    task, or '': the throttle's runtime and period (µs) and the kernel's release."""
    if runtime_us < 0:
        return (
            f"{RT_RUNTIME} is -1: the kernel's RT throttling is off, and a spinning "
            "real-time process could lock out the machine; write 950000 to it"
        )
    if runtime_us >= period_us and kernel_version(release) < FAIR_SERVER_SINCE:
        return (
            f"{RT_RUNTIME} is its whole period ({period_us}) on Linux {release}, older than "
            "the fair server: a spinning real-time process could lock out the machine; "
            "write 950000 to it"
        )
    return ""


def kernel_version(release: str) -> tuple[int, int]:
    """(major, minor) of a release string such as '6.1.0-18-amd64'; (0, 0) if unreadable."""
    try:
        major, minor = release.split("-")[0].split(".")[:2]
        return int(major), int(minor)
    except ValueError:
        return (0, 0)


def _how_to_allow() -> str:
    user = os.environ.get("USER") or str(os.geteuid())
    return HOW_TO_ALLOW.format(python=os.path.realpath(sys.executable), user=user)


def current() -> str:
    """This thread's scheduling now, as one line: 'SCHED_FIFO 50, CPUs [0, 1]'."""
    policy = os.sched_getscheduler(0)
    if policy == os.SCHED_FIFO:
        what = f"SCHED_FIFO {os.sched_getparam(0).sched_priority}"
    elif policy == os.SCHED_RR:
        what = f"SCHED_RR {os.sched_getparam(0).sched_priority}"
    else:
        what = "normal"
        nice = os.getpriority(os.PRIO_PROCESS, 0)
        if nice:
            what += f" nice {nice}"
    return f"{what}, CPUs {sorted(os.sched_getaffinity(0))}"
