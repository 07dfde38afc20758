import time

import pytest

from teledemo.common.rate import Ratekeeper


def test_holds_its_period_on_average():
    rk = Ratekeeper(100.0)
    t0 = time.monotonic()
    for _ in range(100):
        rk.keep_time()
    elapsed = time.monotonic() - t0
    assert 0.97 <= elapsed <= 1.1
    assert rk.rate_hz == pytest.approx(100.0, rel=0.05)


def test_counts_overruns_and_restarts_after_a_long_stall():
    rk = Ratekeeper(100.0, max_catch_up=5)
    rk.keep_time()
    lagged = []
    for i in range(10):
        if i in (3, 6):
            time.sleep(0.08)  # eight periods of work in one iteration
        lagged.append(rk.keep_time())
    assert lagged[3] and lagged[6]
    assert rk.overruns >= 2
    # Past max_catch_up the schedule restarts: the next tick is a full period later.
    time.sleep(0.08)
    rk.keep_time()
    t0 = time.monotonic()
    rk.keep_time()
    assert time.monotonic() - t0 >= 0.008


def test_catches_up_after_a_short_stall():
    rk = Ratekeeper(100.0, max_catch_up=5)
    rk.keep_time()
    t0 = time.monotonic()
    time.sleep(0.03)  # three periods late
    for _ in range(10):
        rk.keep_time()
    # 10 ticks still take about 10 periods in all: the missed ones ran back to back.
    assert time.monotonic() - t0 < 0.125


def test_jitter_is_measured():
    rk = Ratekeeper(200.0)
    for i in range(40):
        if i % 2:
            time.sleep(0.004)
        rk.keep_time()
    assert rk.jitter_ms < 5.0
    assert rk.mean_period == pytest.approx(0.005, rel=0.2)


def test_rejects_bad_rates():
    for bad in (0, -1, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            Ratekeeper(bad)
