"""Running processes on one machine under a restart policy: shared by `teledemo launch`
(its own machine) and `teledemo agent` (the processes other machines ask it for).

A process is `starting` until its liveliness token appears on the bus (a teledemo process
declares one as soon as its session is open), then `running`. One that exits is restarted
by its policy (always / on-failure / never) with exponential backoff (`restarting`), or
ends `failed` or `stopped`. One stopped on purpose is `stopping` from just before its
SIGTERM until it has exited.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from teledemo.common.bus import Bus, Liveliness
from teledemo.common.config import ProcessSpec
from teledemo.schemas import ProcessStatus, topics

BACKOFF_MAX_S = 30.0
HEALTHY_AFTER_S = 10.0  # a process that ran this long starts its backoff afresh
COMMAND_RUNNING_AFTER_S = 1.0  # a command (no token of its own) counts as running after this


def wants_restart(policy: str, returncode: int | None) -> bool:
    """What a restart policy says of a process that ended with returncode."""
    return policy == "always" or (policy == "on-failure" and returncode != 0)


@dataclasses.dataclass
class Child:
    spec: ProcessSpec
    config_path: Path
    launcher: str = ""
    proc: subprocess.Popen | None = None
    state: str = "stopped"
    started_at: float = 0.0
    restarts: int = 0
    next_start: float = 0.0
    returncode: int | None = None
    reader: threading.Thread | None = None

    @property
    def pid(self) -> int:
        return self.proc.pid if self.proc else 0

    def status(self, machine: str, note: str) -> ProcessStatus:
        """This process's state as the launcher and the agents publish it."""
        return ProcessStatus(
            machine=machine,
            process=self.spec.name,
            state=self.state,
            pid=self.pid,
            returncode=self.returncode,
            restarts=self.restarts,
            message=note,
        )


Hook = Callable[[Child, str], None]


class Supervisor:
    """The processes of this machine. `on_output(child, line)` gets every output line,
    `on_state(child, note)` every state change; both run on any thread."""

    def __init__(self, machine: str, bus: Bus, on_output: Hook, on_state: Hook) -> None:
        self.machine = machine
        self.on_output = on_output
        self.on_state = on_state
        self.children: dict[str, Child] = {}
        self._tokens = Liveliness(bus, topics.alive_topic(machine, "*"))

    def add(self, spec: ProcessSpec, config_path: Path, launcher: str = "") -> Child:
        child = Child(spec, config_path, launcher)
        self.children[spec.name] = child
        return child

    def _set(self, child: Child, state: str, note: str) -> None:
        child.state = state
        self.on_state(child, note)

    def _pump(self, child: Child, proc: subprocess.Popen) -> None:
        for raw in proc.stdout:  # keep draining whatever happens: a full pipe hangs the child
            try:
                self.on_output(child, raw.decode(errors="replace").rstrip("\n"))
            except Exception:  # a closed terminal, a bus error: lose the line, not the child
                pass

    def start(self, child: Child) -> None:
        spec = child.spec
        if spec.command:
            # It knows nothing of us: the trampoline makes it die with us too.
            cmd = [sys.executable, "-m", "teledemo.common.deathsig", *spec.command]
        else:
            cmd = [sys.executable, "-m", f"teledemo.processes.{spec.module}"]
            cmd += ["--config", str(child.config_path), "--name", spec.name]
        # The child asks for SIGTERM when we die (node.start), so none outlives us.
        env = dict(
            os.environ,
            PYTHONUNBUFFERED="1",
            TELEDEMO_SUPERVISOR_PID=str(os.getpid()),
            TELEDEMO_MACHINE=self.machine,
        )
        if sys.stdin.isatty():  # the terminal input backend reads the operator's terminal
            env["TELEDEMO_TTY"] = os.ttyname(sys.stdin.fileno())
        try:
            child.proc = subprocess.Popen(
                cmd,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                start_new_session=True,  # Ctrl-C reaches only us; we stop children in order
            )
        except OSError as exc:
            child.proc = None
            child.returncode = None
            self._set(child, "failed", f"cannot start {cmd[0]}: {exc.strerror}")
            return
        child.started_at = time.monotonic()
        child.returncode = None
        child.reader = threading.Thread(target=self._pump, args=(child, child.proc), daemon=True)
        child.reader.start()
        self._set(child, "starting", f"pid {child.proc.pid}")

    def poll(self) -> None:
        """Advance every child: starting → running, exits → restart by policy."""
        now = time.monotonic()
        alive = {topics.parse_alive(t)[1] for t, up in self._tokens.alive().items() if up}
        for child in list(self.children.values()):
            if child.state == "restarting" and now >= child.next_start:
                self.start(child)
                continue
            if child.proc is None or child.state not in ("starting", "running"):
                continue
            if child.proc.poll() is None:
                if child.state == "starting" and (
                    child.spec.name in alive
                    or (child.spec.command and now - child.started_at > COMMAND_RUNNING_AFTER_S)
                ):
                    self._set(child, "running", f"pid {child.proc.pid}")
                continue
            self._exited(child, now)

    def _exited(self, child: Child, now: float) -> None:
        rc = child.returncode = child.proc.returncode
        child.reader.join(timeout=1.0)
        policy = child.spec.restart
        restart = wants_restart(policy, rc)
        if child.spec.shutdown_on_exit and not (restart and rc != 0):
            self._set(child, "stopped", f"exited ({rc}) by itself")
            return
        if not restart:
            state = "failed" if rc != 0 else "stopped"
            self._set(child, state, f"exited with {rc}; policy {policy}: not restarted")
            return
        if now - child.started_at > HEALTHY_AFTER_S:
            child.restarts = 0
        delay = min(BACKOFF_MAX_S, 0.5 * 2**child.restarts)
        child.restarts += 1
        child.next_start = now + delay
        self._set(child, "restarting", f"exited with {rc}; restarting in {delay:.1f} s")

    def stop(self, child: Child, timeout_s: float) -> int | None:
        """SIGTERM, then SIGKILL after timeout_s; returns the exit code."""
        proc = child.proc
        if proc is None or proc.poll() is not None or child.state not in ("starting", "running"):
            if child.state not in ("failed", "stopped"):
                self._set(child, "stopped", "was not running")
            return proc.returncode if proc else None
        # Said before the signal: watchers (the monitor) then know that the liveliness
        # token about to go is a stop on purpose, not a death.
        self._set(child, "stopping", "SIGTERM")
        # The whole process group (each child leads its own session): a command that is a
        # shell script takes its own children with it.
        _signal_group(proc, signal.SIGTERM)
        note = ""
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            note = f"; did not stop in {timeout_s:g} s: killed"
            _signal_group(proc, signal.SIGKILL)
            proc.wait()
        if child.reader:
            child.reader.join(timeout=1.0)
        child.returncode = proc.returncode
        self._set(child, "stopped", f"({proc.returncode}){note}")
        return proc.returncode

    def close(self) -> None:
        self._tokens.close()


def _signal_group(proc: subprocess.Popen, signum: int) -> None:
    try:
        os.killpg(proc.pid, signum)
    except ProcessLookupError:
        pass
