"""The tests' harness: the `teledemo` command, waiting with a deadline, `--set` arguments,
and a launched rig. One of each, so that every test waits, launches and fails alike."""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import pytest

T = TypeVar("T")
POLICY_RIG = Path(__file__).resolve().parent.parent / "rigs" / "sim_policy.yaml"


def cli_argv(*args: str) -> list[str]:
    """The argv of `teledemo ARGS...`, run by this interpreter (this checkout's package)."""
    return [sys.executable, "-m", "teledemo.tools.cli", *args]


def cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run `teledemo ARGS...` to its end: its exit code, stdout and stderr as text."""
    return subprocess.run(cli_argv(*args), capture_output=True, text=True, timeout=timeout)


def wait_until(
    what: str,
    check: Callable[[], T],
    timeout: float,
    procs: Iterable[subprocess.Popen] = (),
    between: Callable[[], Any] | None = None,
    describe: Callable[[], str] | None = None,
) -> T:
    """Call check() until it returns something true, and return that. Fail naming `what` at
    the deadline, or as soon as one of `procs` has exited. Between two calls, `between()`
    (a SubMaster's update, a device's wait: something that waits a little for news), else
    a 20 ms sleep. `describe()` adds to the failure what would explain it (a log's end)."""
    procs = list(procs)
    deadline = time.monotonic() + timeout
    while True:
        result = check()
        if result:
            return result
        dead = [p.args for p in procs if p.poll() is not None]
        more = (
            f"\n{describe()}"
            if describe is not None and (dead or time.monotonic() >= deadline)
            else ""
        )
        assert not dead, f"waiting for {what}: {dead} exited first{more}"
        assert time.monotonic() < deadline, (
            f"timed out after {timeout:g} s waiting for {what}{more}"
        )
        if between is None:
            time.sleep(0.02)
        else:
            between()


def wait_for_message(
    sm, what: str, ok: Callable[[Any], bool], timeout: float, topic: str | None = None
) -> Any:
    """The first message `sm` receives from now (on `topic`, if given) for which ok(msg)
    holds; every message is looked at, not only the latest."""

    def arrived() -> Any:
        sm.update(timeout=0.05)
        for got, _recv_ns, msg in sm.drain():
            if (topic is None or got == topic) and ok(msg):
                return msg
        return None

    return wait_until(what, arrived, timeout)


def set_args(overrides: Mapping[str, Any]) -> list[str]:
    """`--set KEY=VALUE` arguments for each override; a dict or list value as JSON (as
    `--set zenoh={...}` takes it)."""
    argv = []
    for key, value in overrides.items():
        text = json.dumps(value) if isinstance(value, dict | list) else str(value)
        argv += ["--set", f"{key}={text}"]
    return argv


def bench(
    name: str, *args: str, rig: tuple[str, dict] | None = None, timeout: float = 600
) -> tuple[dict, str]:
    """Run `teledemo bench NAME ARGS... --json` to its end, on `rig` (a prefix and a
    `zenoh:` section) if given. Fail unless it exits 0 and stdout is the JSON object alone,
    each headline with a goal and whether it is met. Returns the result and stderr (the
    report and the progress bars)."""
    on_rig = set_args({"rig.prefix": rig[0], "zenoh": rig[1]}) if rig else []
    run = subprocess.run(
        cli_argv("bench", name, *args, "--json", *on_rig),
        capture_output=True,
        text=True,
        timeout=timeout,
        env=dict(os.environ, MUJOCO_GL="egl"),
    )
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads(run.stdout)  # fails on any other text on stdout
    assert result["bench"] == name
    for headline in result["headlines"]:
        assert headline["goal"] and isinstance(headline["met"], bool), headline
    return result, run.stderr


class RigUnderTest:
    """A rig under test: the processes it runs (a `teledemo launch`, or process modules run
    alone), their output in one log file, and the test's own view of the rig's bus (a
    PubMaster, a SubMaster). Each test file's rig builds on this one and adds what its tests
    look at; `pump()` is where it takes in what arrived."""

    def __init__(
        self,
        argvs: Iterable[list[str]],
        log: Path,
        prefix: str,
        zenoh_section: dict,
        watch: Iterable[str] = (),
        queued: Iterable[str] = (),
        name: str = "test",
        env: Mapping[str, str] | None = None,
        new_session: bool = False,
    ):
        """`new_session`: each process leads a process group of its own, which close()
        signals whole (a launcher and all it started)."""
        from teledemo.common.bus import Bus, PubMaster, SubMaster

        self.log_path = log
        self.bus = Bus(name, prefix, zenoh_section)  # first: a bus that fails leaves nothing
        self.pm = PubMaster(self.bus)
        self.sm = SubMaster(self.bus, list(watch), queued=list(queued))
        self._log = log.open("w")
        self.procs = [
            subprocess.Popen(
                argv,
                stdout=self._log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                start_new_session=new_session,
            )
            for argv in argvs
        ]
        self.proc = self.procs[0]
        self.new_session = new_session

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text() if self.log_path.exists() else ""

    def tail(self, chars: int = 4000) -> str:
        return self.log()[-chars:]

    def pump(self) -> None:
        """Take in what arrived on the bus (a rig that keeps messages drains them here)."""
        self.sm.update(timeout=0.02)

    def wait_until(self, what: str, check: Callable[[], T], timeout: float) -> T:
        """wait_until, taking in messages between checks; fails at once if a process of
        the rig exits, with the end of its log."""
        return wait_until(what, check, timeout, self.procs, between=self.pump, describe=self.tail)

    def pump_for(self, seconds: float) -> None:
        """Take in messages for `seconds`."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.pump()

    def _signal(self, proc: subprocess.Popen, sig: int) -> None:
        """`sig` to the process, or to its whole group; one that has just ended is let be."""
        if self.new_session:
            try:
                os.killpg(proc.pid, sig)
                return
            except ProcessLookupError:
                pass  # ended just now, or not a group: the process itself, then
        proc.send_signal(sig)

    def close(self, sig: int = signal.SIGTERM, timeout: float = 60) -> str:
        """Stop its processes (last started first) with `sig`, close the bus; its log. Any
        that does not stop within `timeout` is killed, and then the test fails."""
        stuck = []
        try:
            for proc in reversed(self.procs):
                if proc.poll() is None:
                    self._signal(proc, sig)
            for proc in reversed(self.procs):
                try:
                    proc.wait(timeout)
                except subprocess.TimeoutExpired:
                    self._signal(proc, signal.SIGKILL)
                    proc.wait()
                    stuck.append(proc.args)
        finally:
            self.bus.close()
            self._log.close()
        assert not stuck, f"{stuck} did not stop within {timeout:g} s:\n{self.tail()}"
        return self.log_path.read_text()


def policy_rig_file(path: Path, keep: list[str]) -> Path:
    """rigs/sim_policy.yaml with only the processes `keep`."""
    import yaml

    data = yaml.safe_load(POLICY_RIG.read_text())
    for name in {p["name"] for p in data["processes"]} - set(keep):
        data.pop(name, None)
    data["processes"] = [p for p in data["processes"] if p["name"] in keep]
    path.write_text(yaml.safe_dump(data))
    return path


class Output:
    """A process's output lines, read on a thread, searchable with a deadline."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.lines: list[str] = []
        self._new: queue.Queue[str] = queue.Queue()
        self._thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._thread.start()

    def _read(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            self._new.put(line.rstrip("\n"))

    def wait(self, pattern: str, timeout: float, after: int = 0) -> tuple[int, re.Match]:
        """The first line at index >= after matching pattern; fails after timeout s."""
        deadline = time.monotonic() + timeout
        while True:
            for i in range(after, len(self.lines)):
                found = re.search(pattern, self.lines[i])
                if found:
                    return i, found
            after = max(after, len(self.lines))
            left = deadline - time.monotonic()
            if left <= 0:
                tail = "\n".join(self.lines[-60:])
                pytest.fail(f"no line matching {pattern!r} within {timeout:g} s:\n{tail}")
            try:
                self.lines.append(self._new.get(timeout=min(left, 0.2)))
            except queue.Empty:
                pass

    @property
    def text(self) -> str:
        while not self._new.empty():
            self.lines.append(self._new.get())
        return "\n".join(self.lines)


def run_input_process(launch: Path, sets: list[str], name: str = "policy"):
    """The input process `name` of `launch`, run to its exit (stderr kept)."""
    argv = [sys.executable, "-m", "teledemo.processes.input", "--config", str(launch),
            "--name", name, *sets]  # fmt: skip
    return subprocess.run(argv, capture_output=True, text=True, timeout=120)


def spawn(argv: list[str]) -> subprocess.Popen:
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
    )


def stop_processes(procs: Iterable[subprocess.Popen], timeout: float = 20) -> None:
    """SIGTERM to each process still running, in order; one that has not exited within
    `timeout` is killed."""
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
