"""The rate loop. Rates and windows are chosen so the tests hold on a VM that now and then
pauses for ~80 ms: 30 Hz with a catch-up window longer than such a pause."""

import time

import pytest

from teledemo.common.rate import Ratekeeper


def test_holds_its_period_on_average():
    rk = Ratekeeper(30.0, max_catch_up=10)
    t0 = time.monotonic()
    for _ in range(60):
        rk.keep_time()
    elapsed = time.monotonic() - t0
    assert 1.97 <= elapsed <= 2.2  # 60 ticks at 30 Hz, a short pause caught up
    assert rk.rate_hz == pytest.approx(30.0, rel=0.1)


def test_counts_missed_deadlines_and_restarts_after_a_long_stall():
    rk = Ratekeeper(30.0, max_catch_up=2)
    rk.keep_time()
    lagged = []
    for i in range(8):
        if i in (3, 6):
            time.sleep(0.05)  # one and a half periods of work in one iteration
        lagged.append(rk.keep_time())
    assert lagged[3] and lagged[6]
    assert rk.missed_deadlines >= 2
    time.sleep(0.2)  # six periods: past max_catch_up, the schedule restarts from now
    rk.keep_time()
    t0 = time.monotonic()
    rk.keep_time()
    assert time.monotonic() - t0 >= 0.025  # a full period later, not a burst


def test_catches_up_after_a_short_stall():
    rk = Ratekeeper(30.0, max_catch_up=10)
    rk.keep_time()
    t0 = time.monotonic()
    time.sleep(0.1)  # three periods late
    for _ in range(9):
        rk.keep_time()
    # Nine ticks still end about nine periods after the first: the missed ones ran back
    # to back instead of being dropped.
    assert time.monotonic() - t0 == pytest.approx(9 / 30, abs=0.06)


def test_lateness_is_measured_against_absolute_deadlines():
    rk = Ratekeeper(50.0, max_catch_up=10)
    rk.keep_time()
    time.sleep(0.05)  # two and a half periods of work: the next ticks run back to back
    for _ in range(3):
        rk.keep_time()
    # Each late tick is measured against its own deadline (start + k periods), so the
    # three catch-up ticks are about 30, 10 and 0 ms late, not all 30 ms.
    p50, p99, longest = rk.lateness_ms()
    assert 25.0 <= longest <= 80.0
    assert rk.missed_deadlines >= 2
    assert p50 < longest
    assert rk.lateness_s * 1000 <= longest


def test_jitter_is_measured():
    uneven = Ratekeeper(50.0, max_catch_up=10)
    for i in range(30):
        if i % 2:
            time.sleep(0.03)  # every other iteration runs 10 ms past its deadline
        uneven.keep_time()
    # Periods alternate about 30 ms and 10 ms: a standard deviation near 10 ms.
    assert 5.0 < uneven.jitter_ms < 30.0
    assert uneven.mean_period == pytest.approx(0.02, rel=0.25)


def test_rejects_bad_rates():
    for bad in (0, -1, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            Ratekeeper(bad)
