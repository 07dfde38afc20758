"""The wake-up flag loops wait on (common/wakeup.py): set by any thread, cleared by the
wait that saw it."""

from __future__ import annotations

import threading
import time

from teledemo.common.wakeup import Wakeup


def test_a_set_before_the_wait_is_seen_once():
    flag = Wakeup()
    flag.set()
    flag.set()  # twice is still once
    assert flag.wait(1.0) is True
    assert flag.wait(0) is False
    t0 = time.monotonic()
    assert flag.wait(0.05) is False
    assert time.monotonic() - t0 >= 0.04


def test_clear_forgets_a_set():
    flag = Wakeup()
    flag.set()
    flag.clear()
    flag.clear()  # clearing a clear flag is fine
    assert flag.wait(0) is False


def test_a_set_from_another_thread_ends_the_wait():
    flag = Wakeup()
    timer = threading.Timer(0.05, flag.set)
    timer.start()
    t0 = time.monotonic()
    assert flag.wait(10.0) is True
    assert time.monotonic() - t0 < 5.0
    timer.join()
