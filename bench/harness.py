"""What the benches share: headline figures as ratios to a baseline run in the same
command, interleaved runs, the JSON envelope of a result, a progress bar on stderr, and the
latency helpers more than one bench uses."""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import importlib.metadata
import math
import operator
import os
import platform
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from teledemo.common.bus import Bus, SubMaster
from teledemo.common.config import LaunchConfig
from teledemo.schemas import topics

MOTION_S = 2.6  # the scripted reach-grasp-lift before its hold, measured on the default rig

# The packages whose versions a result records: the bus, the sim, the codecs, the files.
PACKAGES = ("eclipse-zenoh", "mujoco", "opencv-python-headless", "mcap", "numpy", "h5py",
            "lerobot", "torch")  # fmt: skip


class BenchError(Exception):
    """A bench could not run or finish (bad arguments, a process that did not start or
    failed); `code` is the exit code."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


GOAL_OPERATORS: dict[str, Callable[[float, float], bool]] = {"<=": operator.le, ">=": operator.ge}


@dataclasses.dataclass
class Headline:
    """One headline figure of a bench: ours against a baseline measured in the same command
    (interleaved with ours, so that a machine whose speed moves 2x moves both), and the
    goal, which is on the ratio ours / baseline. A figure with no baseline (a fraction, such
    as frames recorded / expected) has its goal on the figure itself."""

    figure: str
    """What is measured, e.g. "stop to next start, max"."""
    ours: float | None
    baseline: float | None
    """The baseline's same figure; None for a figure that has no baseline."""
    baseline_name: str
    """What the baseline is, e.g. "LeRobot 0.7.1's recorder (streaming): save_episode";
    empty for a figure that has none."""
    goal: str
    """"<= 0.02", ">= 0.999": an operator and a bound, on the ratio (or the fraction)."""
    unit: str = ""
    """The unit of ours and the baseline (ms, s, ...); the ratio has none."""

    def __post_init__(self) -> None:
        op, _, bound = self.goal.partition(" ")
        if op not in GOAL_OPERATORS or not bound:
            raise ValueError(f"goal {self.goal!r}: expected '<= N' or '>= N'")

    @property
    def ratio(self) -> float | None:
        """ours / baseline; ours alone when the figure has no baseline; None when either
        is missing or the baseline is 0."""
        if self.ours is None or not math.isfinite(self.ours):
            return None
        if not self.baseline_name:
            return self.ours
        if self.baseline is None or not math.isfinite(self.baseline) or self.baseline == 0:
            return None
        return self.ours / self.baseline

    @property
    def met(self) -> bool:
        op, _, bound = self.goal.partition(" ")
        ratio = self.ratio
        return ratio is not None and GOAL_OPERATORS[op](ratio, float(bound))

    def as_dict(self) -> dict:
        return {
            "figure": self.figure,
            "ours": self.ours,
            "baseline": self.baseline,
            "baseline_name": self.baseline_name,
            "unit": self.unit,
            "ratio": self.ratio,
            "goal": self.goal,
            "met": self.met,
        }

    def line(self) -> str:
        """The headline as the report's line."""
        ratio = "n/a" if self.ratio is None else f"{self.ratio:.3g}"
        verdict = "met" if self.met else "NOT met"
        if not self.baseline_name:
            return f"headline: {self.figure}: {_fmt(self.ours, self.unit)} (goal {self.goal}): {verdict}"
        return (
            f"headline: {self.figure}: ours {_fmt(self.ours, self.unit)}, baseline "
            f"({self.baseline_name}) {_fmt(self.baseline, self.unit)}: ratio {ratio} "
            f"(goal {self.goal}): {verdict}"
        )


def _fmt(value: float | None, unit: str) -> str:
    return "n/a" if value is None else f"{value:.4g}{' ' + unit if unit else ''}"


def interleaved(
    ours: Callable[[], float], baseline: Callable[[], float], pairs: int
) -> tuple[list[float], list[float]]:
    """Run ours and the baseline by turns (A, B, A, B, ...) `pairs` times; each run's figure.
    Interleaving puts both under the same machine: on a VM whose CPU speed moves minute to
    minute, a ratio of medians over interleaved pairs holds where either figure alone
    moves 2x."""
    a, b = [], []
    for _ in range(pairs):
        a.append(ours())
        b.append(baseline())
    return a, b


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def machine() -> dict:
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "arch": platform.machine(),
        "kernel": platform.release(),
    }


def versions() -> dict:
    """Python, teledemo (its git commit when run from a checkout) and its key packages;
    None for a package that is not installed."""
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in ("teledemo", *PACKAGES):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).parent,
            capture_output=True, text=True, timeout=5,
        )  # fmt: skip
        out["teledemo_commit"] = commit.stdout.strip() if commit.returncode == 0 else None
    except (OSError, subprocess.TimeoutExpired):
        out["teledemo_commit"] = None
    return out


def envelope(bench: str, arguments: dict, figures: dict, speed: dict) -> dict:
    """A bench's result as `--json` prints it: when, where (and at what speed), with what,
    then the figures."""
    return {
        "bench": bench,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": {**machine(), "speed": speed},
        "versions": versions(),
        "arguments": arguments,
        "figures": figures,
    }


@contextlib.contextmanager
def report_on_stderr(enabled: bool) -> Iterator[None]:
    """While enabled, whatever the bench and the processes it starts print goes to
    stderr (file descriptor 1 is pointed at 2), so stdout carries the JSON alone."""
    if not enabled:
        yield
        return
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


class Progress:
    """A progress bar on stderr, redrawn in place on one line."""

    WIDTH = 30

    def __init__(self, label: str, total: float, unit: str = ""):
        self.label, self.total, self.unit = label, max(total, 1e-9), unit

    def update(self, done: float, note: str = "") -> None:
        filled = int(self.WIDTH * min(done / self.total, 1.0))
        bar = "#" * filled + "." * (self.WIDTH - filled)
        sys.stderr.write(f"\r{self.label} [{bar}] {done:g}/{self.total:g} {self.unit} {note}  ")
        sys.stderr.flush()

    def close(self) -> None:
        sys.stderr.write("\n")
        sys.stderr.flush()


def percentiles(values_ns: list[int]) -> dict[str, float]:
    ms = np.array(values_ns, dtype=float) / 1e6
    if ms.size == 0:
        return {"n": 0}
    return {
        "n": int(ms.size),
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
    }


def input_latencies(messages, writes: dict[float, int]) -> tuple[dict[int, int], list[int]]:
    """Match input states to the gamepad reports that made them, by their `lx` axis
    (writes: each report's lx value -> when it was written): each state's stamp_ns -> its
    write time, and the nanoseconds from write to state. messages: (topic, recv_ns, msg)."""
    from teledemo.schemas import InputState

    write_of_input: dict[int, int] = {}
    to_input = []
    seen: set[float] = set()
    for _topic, _recv_ns, msg in messages:
        lx = msg.axes.get("lx") if isinstance(msg, InputState) else None
        if lx in writes and lx not in seen:  # keepalives repeat a state: skip them
            seen.add(lx)
            write_of_input[msg.stamp_ns] = writes[lx]
            to_input.append(msg.stamp_ns - writes[lx])
    return write_of_input, to_input


def command_latencies(
    messages, origin: dict[int, int]
) -> tuple[list[int], list[int], list[int], list[int]]:
    """Nanoseconds from the origin of each input state (origin: its stamp_ns -> t0) to the
    first RobotCommand made from it: (the command's stamp, its receive time in
    `messages`); and to the first RobotState that reports it applied: (when the robot
    received it, that state's stamp: the tick that applied it). messages: (topic,
    recv_ns, msg), as SubMaster.drain() gives them."""
    from teledemo.schemas import RobotCommand, RobotState

    to_command, to_receiver, to_robot, to_applied = [], [], [], []
    seen_robot: set[int] = set()
    seen_command: set[int] = set()
    for _topic, recv_ns, msg in messages:
        if isinstance(msg, RobotCommand) and msg.input_stamp_ns in origin:
            if msg.input_stamp_ns in seen_command:
                continue  # the same input mapped again on the keepalive tick
            seen_command.add(msg.input_stamp_ns)
            t0 = origin[msg.input_stamp_ns]
            to_command.append(msg.stamp_ns - t0)
            to_receiver.append(recv_ns - t0)
        elif isinstance(msg, RobotState) and msg.command_input_stamp_ns in origin:
            if msg.command_input_stamp_ns not in seen_robot:  # each command once
                seen_robot.add(msg.command_input_stamp_ns)
                t0 = origin[msg.command_input_stamp_ns]
                to_robot.append(msg.command_recv_ns - t0)
                to_applied.append(msg.stamp_ns - t0)
    return to_command, to_receiver, to_robot, to_applied


def camera_rates(launch: LaunchConfig) -> dict[str, float]:
    """Each camera of launch.yaml's camera processes and its frame rate."""
    return {
        cam["name"]: float(cam.get("rate_hz", 30.0))
        for spec in launch.processes
        if spec.module == "cameras"
        for cam in launch.section(spec.name).get("cameras", [])
    }


def wait_for_frames(
    bus: Bus, cameras: list[str], procs: list[subprocess.Popen], timeout_s: float
) -> None:
    """Until every camera has sent a frame on `bus`: a rig's cameras start rendering some
    seconds after its robot (MuJoCo's renderer, first frames); `procs` must not die."""
    sm = SubMaster(bus, [topics.camera_topic(c) for c in cameras])
    deadline = time.monotonic() + timeout_s
    try:
        while len(sm.latest) < len(cameras):
            if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                waiting = sorted(set(cameras) - {t.split("/")[-1] for t in sm.latest})
                raise BenchError(
                    f"no frame from the cameras {waiting} within {timeout_s:g} s", code=1
                )
            sm.update(timeout=0.1)
    finally:
        sm.close()


class GamepadFifo:
    """A gamepad on a FIFO, as the input process reads one: the bench writes real
    `struct input_event` reports into it and notes when each was written."""

    def __init__(self, path: Path, procs: list[subprocess.Popen], timeout_s: float = 60.0):
        """Wait for the input process to open `path` (made here); `procs` must not die."""
        os.mkfifo(path)
        deadline = time.monotonic() + timeout_s
        self.fd = None
        while self.fd is None:
            try:
                self.fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK)
            except OSError:
                if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                    raise BenchError("the input process did not open the gamepad", code=1) from None
                time.sleep(0.05)
        os.set_blocking(self.fd, True)

    def report(self, *events: tuple[int, int, int]) -> int:
        """Write (type, code, value) events and a SYN_REPORT; time.time_ns() of the write."""
        now = time.time_ns()
        sec, usec = divmod(now // 1000, 1_000_000)
        data = b"".join(struct.pack("llHHi", sec, usec, t, c, v) for t, c, v in events)
        os.write(self.fd, data + struct.pack("llHHi", sec, usec, 0, 0, 0))
        return now

    def close(self) -> None:
        os.close(self.fd)
