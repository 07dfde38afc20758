"""The monitor process on a real bus: rates, drops from seq gaps, recording state."""

from __future__ import annotations

import re
import subprocess
import time

import numpy as np

from teledemo.common.bus import Bus, PubMaster
from teledemo.common.rate import Ratekeeper
from teledemo.schemas import EpisodeStatus, RobotState, topics

from .conftest import process_cmd, zenoh_override


def test_monitor_shows_rates_drops_and_recording(zenoh_loopback, prefix):
    proc = subprocess.Popen(
        process_cmd(
            "monitor",
            "--set", f"rig.prefix={prefix}",
            "--set", "monitor.log_interval_s=1.0",
            "--set", zenoh_override(zenoh_loopback),
        ),
        stdout=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    bus = Bus("robot", prefix, zenoh_loopback)
    pm = PubMaster(bus)
    state = RobotState(
        robot_type="arm", joint_names=["j"], joint_pos=np.zeros(1), joint_vel=np.zeros(1),
        ee_pos=np.zeros(3), ee_quat=np.array([1.0, 0, 0, 0]), gripper=0.0,
    )  # fmt: skip
    try:
        time.sleep(1.0)
        rk = Ratekeeper(30)
        for i in range(120):
            if i == 60:
                pm._seq[topics.ROBOT_STATE] += 3  # three messages lost on the way
            pm.send(topics.ROBOT_STATE, state)
            if i % 30 == 0:
                pm.send(topics.EPISODE_STATUS, EpisodeStatus(state="recording", episode_index=7))
            rk.keep_time()
        time.sleep(1.5)
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
        bus.close()
    rows = re.findall(r"^robot/state\s+([\d.]+)\s+(\d+)\s+(\d+)", out, re.MULTILINE)
    assert rows, out
    rates = [float(r[0]) for r in rows]
    assert any(22 <= r <= 38 for r in rates), (rates, out)
    assert 3 <= int(rows[-1][1]) <= 6, out  # dropped: the seq gap (and any real loss)
    assert "RECORDING episode 7" in out
