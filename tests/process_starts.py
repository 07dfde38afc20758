"""A test that starts a process (a rig, a browser, any subprocess) must be marked slow, so
that `make test-fast` (`-m "not slow"`) is the edit-test loop: this plugin fails a test
that is not marked and starts one anyway, naming what it started.

Process starts are seen through Python's audit events (subprocess.Popen, os.fork,
os.posix_spawn, ...), during the test's set-up and its call.
"""

from __future__ import annotations

import sys

import pytest

PROCESS_EVENTS = {
    "subprocess.Popen",
    "os.fork",
    "os.forkpty",
    "os.posix_spawn",
    "os.spawn",
    "os.system",
    "pty.spawn",
}
_started: list[str] = []


def _audit(event: str, args: tuple) -> None:
    if event in PROCESS_EVENTS:
        what = args[1] if event == "subprocess.Popen" else args
        _started.append(f"{event} {str(what)[:120]}")


sys.addaudithook(_audit)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_setup(item):
    _started.clear()
    yield


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if report.when != "call" or not _started or item.get_closest_marker("slow"):
        return
    if report.passed:
        report.outcome = "failed"
        report.longrepr = (
            f"{item.nodeid} started a process ({_started[0]}) but is not marked slow: "
            "mark it @pytest.mark.slow (make test-fast leaves those out)"
        )
