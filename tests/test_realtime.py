"""Real-time scheduling from launch.yaml's `realtime:`, on real processes."""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import pytest

from teledemo.common.bus import Bus, SubMaster
from teledemo.common.config import ConfigError, load_launch
from teledemo.schemas import Heartbeat, topics

from .conftest import process_cmd, zenoh_override

ROOT = os.geteuid() == 0


def heartbeat_of(zenoh_section, prefix: str, process: str, cmd: list[str]):
    """Start `cmd` and wait for its first heartbeat: (the heartbeat, the process)."""
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    bus = Bus("realtime-test", prefix, zenoh_section)
    sm = SubMaster(bus, [topics.heartbeat_topic(process)])
    try:
        deadline = time.monotonic() + 60
        while not isinstance(beat := sm[topics.heartbeat_topic(process)], Heartbeat):
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, f"no heartbeat from {process}"
            sm.update(timeout=0.1)
        return beat, proc
    finally:
        bus.close()


def stop(proc: subprocess.Popen) -> str:
    proc.terminate()
    _, err = proc.communicate(timeout=30)
    return err


@pytest.mark.skipif(not ROOT, reason="SCHED_FIFO needs root or CAP_SYS_NICE here")
def test_a_realtime_process_and_every_zenoh_thread_run_sched_fifo(zenoh_loopback, prefix):
    """launch.yaml gives the mapper SCHED_FIFO 55: applied before its Zenoh session opens,
    so every thread of the process, Zenoh's runtime threads included, has it."""
    args = ["--set", f"rig.prefix={prefix}", "--set", zenoh_override(zenoh_loopback)]
    beat, proc = heartbeat_of(zenoh_loopback, prefix, "mapper", process_cmd("mapper", *args))
    try:
        assert beat.realtime and beat.scheduling.startswith("SCHED_FIFO 55"), beat
        assert beat.scheduling_refused == ""
        threads = sorted(Path(f"/proc/{proc.pid}/task").iterdir())
        names = {t.name: (t / "comm").read_text().strip() for t in threads}
        assert len(threads) > 3  # Zenoh's runtime threads
        assert any(n != "python" for n in names.values()), names  # named Zenoh threads
        for t in threads:
            tid = int(t.name)
            assert os.sched_getscheduler(tid) == os.SCHED_FIFO, names[t.name]
            assert os.sched_getparam(tid).sched_priority == 55, names[t.name]
    finally:
        err = stop(proc)
    assert "scheduling: SCHED_FIFO 55" in err


def test_a_refused_priority_runs_normally_and_says_how_to_allow_it(zenoh_loopback, prefix):
    """As an unprivileged user (setpriv; or already one) the mapper still runs, with normal
    scheduling, says once what was refused and how to allow it, and its heartbeat says so."""
    args = ["--set", f"rig.prefix={prefix}", "--set", zenoh_override(zenoh_loopback)]
    cmd = process_cmd("mapper", *args)
    if ROOT:
        cmd = ["setpriv", "--reuid=nobody", "--regid=nogroup", "--clear-groups",
               "--inh-caps=-all", *cmd]  # fmt: skip
    beat, proc = heartbeat_of(zenoh_loopback, prefix, "mapper", cmd)
    try:
        assert not beat.realtime and beat.scheduling.startswith("normal"), beat
        assert "SCHED_FIFO priority 55 refused" in beat.scheduling_refused
        assert "setcap cap_sys_nice+ep" in beat.scheduling_refused
        assert "rtprio" in beat.scheduling_refused
    finally:
        err = stop(proc)
    assert err.count("SCHED_FIFO priority 55 refused") == 1


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("{priority: 100}", "processes[0].realtime: priority must be 0 (off) to 99, not 100"),
        ("{nice: 30}", "processes[0].realtime: nice must be -20 to 19, not 30"),
        ("{priority: 50, nice: 5}", "nice applies to normal scheduling only"),
        ("{prio: 5}", "processes[0].realtime.prio: unknown key"),
    ],
)
def test_a_bad_realtime_section_names_the_key(tmp_path, value, message):
    rig = tmp_path / "rig.yaml"
    rig.write_text(f"processes:\n  - name: mapper\n    realtime: {value}\n")
    with pytest.raises(ConfigError) as err:
        load_launch(rig, [])
    assert message in str(err.value) and str(rig) in str(err.value)
