"""The tests' harness: the `teledemo` command, waiting with a deadline, `--set` arguments,
and a launched rig. One of each, so that every test waits, launches and fails alike."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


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
) -> T:
    """Call check() until it returns something true, and return that. Fail naming `what` at
    the deadline, or as soon as one of `procs` has exited. Between two calls, `between()`
    (a SubMaster's update, a device's wait: something that waits a little for news), else
    a 20 ms sleep."""
    procs = list(procs)
    deadline = time.monotonic() + timeout
    while True:
        result = check()
        if result:
            return result
        dead = [p.args for p in procs if p.poll() is not None]
        assert not dead, f"waiting for {what}: {dead} exited first"
        assert time.monotonic() < deadline, f"timed out after {timeout:g} s waiting for {what}"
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


class LaunchedRig:
    """`teledemo launch CONFIG` as a test runs it: its output in a log file, stopped (as
    Ctrl-C does) and waited for when the test is done, its log in the failure message."""

    def __init__(
        self,
        config: Path,
        log: Path,
        *args: str,
        overrides: Mapping[str, Any] = {},
        env: Mapping[str, str] | None = None,
    ):
        self.log_path = log
        self._log = log.open("w")
        self.proc = subprocess.Popen(
            cli_argv("launch", str(config), *args, *set_args(overrides)),
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=env,
        )

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text() if self.log_path.exists() else ""

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 60) -> int:
        """Stop it as Ctrl-C would, wait for its processes to stop in order; its exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(
                f"the rig did not stop within {timeout:g} s:\n{self.log()}"
            ) from None
        finally:
            self._log.close()

    def wait(self, timeout: float) -> int:
        """Wait for it to end by itself (--episodes N); its exit code."""
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(
                f"the rig did not end within {timeout:g} s:\n{self.log()}"
            ) from None

    def __enter__(self) -> LaunchedRig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
