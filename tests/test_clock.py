"""One clock across machines: the offset estimate on its own, an agent whose clock runs
40 ms ahead (libfaketime) measuring it over Zenoh, and a rig across two network
namespaces whose episode reports it, flags it and is exported with it corrected."""

from __future__ import annotations

import glob
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from teledemo.common.bus import Bus, SubMaster
from teledemo.common.clock import ClockTrack, Exchange, clock_report, estimate
from teledemo.schemas import ClockOffset, topics
from teledemo.tools.clock_sync import ClockServer

from .conftest import LAUNCH, zenoh_override

MS = 1_000_000
SHIFT_S = 0.04
"""How far ahead libfaketime sets the clock of machine B."""
FAKETIME_SITE = Path(__file__).resolve().parent / "faketime_site"


def faketime_env(shift_s: float = SHIFT_S) -> dict[str, str]:
    """The environment of a process whose wall clock is shift_s ahead: what `faketime -f
    +0.04` sets, without its wrapper process (which would keep signals from the process).
    FAKETIME_DONT_FAKE_MONOTONIC keeps the monotonic clock true, as on a real machine with
    a wrong clock; faketime_site/sitecustomize.py keeps time.sleep working with it."""
    libs = glob.glob("/usr/lib/*/faketime/libfaketime.so.1")
    if not libs:
        pytest.fail("libfaketime is needed: apt-get install faketime (make system-deps)")
    path = os.pathsep.join(p for p in (str(FAKETIME_SITE), os.environ.get("PYTHONPATH")) if p)
    return dict(
        os.environ, LD_PRELOAD=libs[0], FAKETIME=f"{shift_s:+g}",
        FAKETIME_DONT_FAKE_MONOTONIC="1", PYTHONPATH=path, PYTHONUNBUFFERED="1",
    )  # fmt: skip


def wait_until(what: str, check, timeout: float):
    deadline = time.monotonic() + timeout
    while not (result := check()):
        assert time.monotonic() < deadline, f"{what}: not within {timeout:g} s"
    return result


def exchange(offset_ns: int, out_ns: int, back_ns: int, serve_ns: int, t_ns: int) -> Exchange:
    """The stamps of an exchange started at t_ns (server clock) by a client whose clock
    is offset_ns ahead, with these leg and serving times."""
    t1 = t_ns + offset_ns
    t2 = t_ns + out_ns
    t3 = t2 + serve_ns
    return Exchange(t1, t2, t3, t3 + back_ns + offset_ns)


def test_equal_legs_give_the_offset_exactly():
    e = exchange(40 * MS, out_ns=300_000, back_ns=300_000, serve_ns=50_000, t_ns=10**18)
    assert e.offset_ns == 40 * MS and e.rtt_ns == 600_000


def test_the_true_offset_is_within_half_the_round_trip_whatever_the_legs():
    rng = random.Random(7)
    for _ in range(2000):
        offset = rng.randint(-500 * MS, 500 * MS)
        e = exchange(offset, rng.randint(0, 5 * MS), rng.randint(0, 5 * MS),
                     rng.randint(0, MS), 1_700_000_000 * 10**9)  # fmt: skip
        est = estimate([e])
        assert abs(est.offset_ns - offset) <= est.uncertainty_ns


def test_the_burst_keeps_its_shortest_round_trip():
    queued = exchange(40 * MS, out_ns=6 * MS, back_ns=200_000, serve_ns=10_000, t_ns=10**18)
    quick = exchange(40 * MS, out_ns=250_000, back_ns=150_000, serve_ns=10_000, t_ns=10**18)
    stepped = Exchange(10**18, 10**18 + 5 * MS, 10**18 + 9 * MS, 10**18 + MS)  # rtt < 0
    est = estimate([queued, quick, stepped])
    assert est.rtt_ns == 400_000 and est.uncertainty_ns == 200_000
    assert est.offset_ns == 40 * MS - 50_000  # the legs' difference, halved
    assert est.samples == 2  # the stepped clock's exchange is not usable
    assert est.sample_time_ns == (quick.received_ns + quick.replied_ns) // 2
    assert estimate([stepped]) is None and estimate([]) is None


def test_a_track_puts_stamps_on_the_reference_clock_between_its_measurements():
    t0 = 1_700_000_000 * 10**9
    track = ClockTrack("A")
    track.add(t0, 40 * MS, 100_000)
    track.add(t0 + 10 * 10**9, 42 * MS, 100_000)  # drifting 0.2 ms a second
    local = np.array([t0 - 10**9, t0 + 40 * MS, t0 + 5 * 10**9 + 41 * MS, t0 + 20 * 10**9])
    assert track.offsets_at(local).tolist() == [40 * MS, 40 * MS, 41 * MS, 42 * MS]
    assert track.to_reference(local)[1] == t0  # exact to the ns
    assert ClockTrack().to_reference([5, 6]).tolist() == [5, 6]


def test_the_report_flags_an_offset_and_a_drift_past_the_threshold():
    t0 = 1_700_000_000 * 10**9
    good, ahead, drifting = ClockTrack("A"), ClockTrack("A"), ClockTrack("A")
    for i in range(5):
        good.add(t0 + i * 10**9, 300_000 + i * 100_000, 80_000)
        ahead.add(t0 + i * 10**9, 40 * MS + 10_000 * i, 150_000)
        drifting.add(t0 + i * 10**9, i * 700_000, 150_000)
    report, flags = clock_report({"good": good, "B": ahead, "C": drifting}, 2.0)
    assert report["B"] == {
        "reference": "A", "samples": 5, "offset_ms": 40.02, "offset_min_ms": 40.0,
        "offset_max_ms": 40.04, "uncertainty_ms": 0.15, "drift_ms": 0.04,
    }  # fmt: skip
    assert report["C"]["drift_ms"] == pytest.approx(2.8) and report["good"]["drift_ms"] == 0.4
    assert flags == [
        "clock of B: +40.0 ms from A's (±0.15 ms) > 2 ms",
        "clock of C: drifted +2.8 ms over the episode > 2 ms",
    ]


def test_an_agent_measures_its_clock_40_ms_ahead_over_zenoh(zenoh_loopback, prefix):
    """A real agent process under libfaketime, the launcher's clock server in this one."""
    bus = Bus("launch", prefix, zenoh_loopback)
    server = ClockServer(bus, "A")
    sm = SubMaster(bus, [], queued=[topics.CLOCK_OFFSET_ALL])
    agent = subprocess.Popen(
        [sys.executable, "-m", "teledemo.tools.cli", "agent", "--machine", "B",
         "--config", str(LAUNCH), "--set", f"rig.prefix={prefix}",
         "--set", zenoh_override(zenoh_loopback), "--clock-interval", "0.5"],
        env=faketime_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    offsets: list[ClockOffset] = []

    def three() -> bool:
        sm.update(timeout=0.1)
        offsets.extend(m for _t, _r, m in sm.drain() if isinstance(m, ClockOffset))
        assert agent.poll() is None, agent.stdout.read()
        return len(offsets) >= 3

    try:
        wait_until("three clock offsets from B", three, timeout=30)
    finally:
        agent.send_signal(signal.SIGTERM)
        out, _ = agent.communicate(timeout=30)
        server.close()
        bus.close()
    assert agent.returncode == 0, out
    for offset in offsets:
        assert (offset.machine, offset.reference, offset.samples) == ("B", "A", 8)
        assert abs(offset.offset_ns - SHIFT_S * 1e9) < MS, offset
        assert 0 < offset.uncertainty_ns < MS and offset.rtt_ns == pytest.approx(
            2 * offset.uncertainty_ns, abs=1
        )
        # stamped by B's clock, measured on A's
        assert abs(offset.stamp_ns - offset.sample_time_ns - SHIFT_S * 1e9) < 2 * 10**9
    logged = re.search(r"clock: ([+-][\d.]+) ms from A's", out)
    assert logged and abs(float(logged.group(1)) - SHIFT_S * 1e3) < 1.0, out
