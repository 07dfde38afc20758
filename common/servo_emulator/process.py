"""An emulated arm in a process of its own, scheduled as hardware (a real arm answers
whatever the rig's CPUs do), driven from its parent over a pipe."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Iterable
from multiprocessing.connection import Connection
from pathlib import Path

from teledemo.common.servo_emulator.arm import EmulatedArm
from teledemo.common.servo_emulator.scripts import leader_arm

HARDWARE_PRIORITY = 70
"""SCHED_FIFO priority of an emulator, above every process of a rig (launch.yaml's highest
is 60): the servos it stands for have processors of their own, so a real-time process
waiting on them (LeRobot's bus code polls for the reply) must not starve them."""


def run_as_hardware(reset_on_fork: bool = False) -> bool:
    """Take HARDWARE_PRIORITY (for the calling thread and those it starts) where the OS
    allows; else stay a normal process, as the rig's may be too. True if it was taken.
    With `reset_on_fork` the threads and processes it starts from then on run normal."""
    policy = os.SCHED_FIFO | (os.SCHED_RESET_ON_FORK if reset_on_fork else 0)
    try:
        os.sched_setscheduler(0, policy, os.sched_param(HARDWARE_PRIORITY))
        return True
    except OSError:
        return False


def serve_arm(conn: Connection) -> None:
    """The child of `ArmProcess`: serves the arm and carries out its parent's calls until
    it says stop or goes away."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent's Ctrl-C is the parent's
    run_as_hardware()
    path, script, kwargs = conn.recv()
    arm = (leader_arm(path, script, **kwargs) if script else EmulatedArm(path, **kwargs)).start()
    conn.send(arm.started_ns)
    while True:
        try:
            name, args = conn.recv()
        except EOFError:
            break
        if name == "stop":
            break
        try:
            value = getattr(arm, name)
            conn.send(("ok", value(*args) if callable(value) else list(value)))
        except Exception as exc:  # handed back to the caller, raised there
            conn.send(("error", exc))
    arm.stop()
    conn.send(("ok", None))


class ArmProcess:
    """An `EmulatedArm` served from a process of its own, with the same controls: the
    emulator then shares no interpreter lock with the code under test, whose timing stays
    its own. `script` names a leader's hand trajectory (`SCRIPTS`); None: a follower."""

    def __init__(self, path: str | os.PathLike, script: str | None = None, **kwargs) -> None:
        self.path = Path(path)
        self._setup = (str(self.path), script, kwargs)
        self._conn: Connection | None = None
        self._process: subprocess.Popen | None = None
        self._lock = threading.Lock()

    def start(self) -> ArmProcess:
        ours, theirs = socket.socketpair()
        self._process = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "teledemo.common.servo_emulator",
                "--control-fd",
                str(theirs.fileno()),
            ],
            pass_fds=[theirs.fileno()],
        )
        theirs.close()
        self._conn = Connection(ours.detach())
        self._conn.send(self._setup)
        if not self._conn.poll(30):
            raise TimeoutError(f"emulated arm at {self.path} did not start")
        self.started_ns: int = self._conn.recv()
        """When the hands' trajectories start (time.monotonic_ns(), the same clock here)."""
        return self

    def stop(self) -> None:
        if self._process is None:
            return
        if self._process.poll() is None:
            try:
                self._call("stop")
            except (EOFError, OSError):
                pass
        try:
            self._process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()
        self._conn.close()
        self._process = None

    def __enter__(self) -> ArmProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _call(self, name: str, *args):
        with self._lock:
            self._conn.send((name, args))
            status, value = self._conn.recv()
        if status == "error":
            raise value
        return value

    def unplug(self) -> None:
        self._call("unplug")

    def replug(self) -> None:
        self._call("replug")

    def set_fault(
        self, kind: str, ids: Iterable[int] | None = None, count: int | None = None
    ) -> None:
        self._call("set_fault", kind, None if ids is None else list(ids), count)

    def clear_faults(self) -> None:
        self._call("clear_faults")

    def present_positions(self) -> dict[int, int]:
        return self._call("present_positions")

    def register(self, servo_id: int, name: str) -> int:
        return self._call("register", servo_id, name)

    @property
    def device(self) -> str | None:
        return os.readlink(self.path) if self.path.is_symlink() else None

    @property
    def goal_writes(self) -> list[tuple[int, dict[int, int]]]:
        """The arm's goal write log so far (a copy)."""
        return self._call("goal_writes")

    @property
    def position_reads(self) -> list[tuple[int, dict[int, int]]]:
        """The arm's Present_Position read log so far (a copy)."""
        return self._call("position_reads")
