"""Safety enforced by the robot loop, on the real sim_robot process over a real bus."""

from __future__ import annotations

import subprocess
import time

import numpy as np

from teledemo.common.bus import Bus, PubMaster, SubMaster
from teledemo.common.rate import Ratekeeper
from teledemo.schemas import EStop, RobotCommand, RobotState, RobotStatus, topics

from .conftest import process_cmd, zenoh_override


class Rig:
    def __init__(self, zenoh_section, prefix, *sets):
        args = ["--set", f"rig.prefix={prefix}", "--set", zenoh_override(zenoh_section)]
        for s in sets:
            args += ["--set", s]
        self.proc = subprocess.Popen(process_cmd("sim_robot", *args), stderr=subprocess.PIPE,
                                     text=True)  # fmt: skip
        self.bus = Bus("safety-test", prefix, zenoh_section)
        self.pm = PubMaster(self.bus)
        self.sm = SubMaster(self.bus, [topics.ROBOT_STATE, topics.ROBOT_STATUS])
        deadline = time.monotonic() + 30
        while self.sm[topics.ROBOT_STATUS] is None:
            assert time.monotonic() < deadline, "sim_robot did not come up"
            self.sm.update(timeout=0.1)
        self.rk = Ratekeeper(30)

    def drive(self, velocity, seconds: float, **kw) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.pm.send(topics.ROBOT_COMMAND, RobotCommand(mode="ee_velocity",
                         ee_velocity=np.asarray(velocity, dtype=float), **kw))  # fmt: skip
            self.sm.update()
            self.rk.keep_time()

    def wait(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.sm.update(timeout=0.02)

    @property
    def ee(self) -> np.ndarray:
        state = self.sm[topics.ROBOT_STATE]
        assert isinstance(state, RobotState)
        return state.ee_pos.copy()

    @property
    def status(self) -> RobotStatus:
        return self.sm[topics.ROBOT_STATUS]

    def close(self) -> str:
        self.proc.terminate()
        _, err = self.proc.communicate(timeout=20)
        self.bus.close()
        return err


UP = [0, 0, 0.15, 0, 0, 0]


def test_nan_and_inf_are_rejected_and_counted(zenoh_loopback, prefix):
    rig = Rig(zenoh_loopback, prefix)
    try:
        rig.wait(1.0)
        start = rig.ee
        rig.drive([np.nan, 0, 0, 0, 0, 0], 0.5)
        rig.drive(UP, 0.3, gripper=float("inf"))
        rig.wait(1.2)
        assert np.linalg.norm(rig.ee - start) < 0.005  # nothing moved
        # The 30 Hz loop takes the newest command each tick: most of the 24 sent are seen.
        assert rig.status.limit_hits.get("nonfinite", 0) >= 10
        assert rig.sm[topics.ROBOT_STATE].rejected_commands >= 10
    finally:
        err = rig.close()
    assert "NaN or Inf" in err


def test_watchdog_holds_when_commands_stop(zenoh_loopback, prefix):
    rig = Rig(zenoh_loopback, prefix, "sim_robot.command_timeout_s=0.2")
    try:
        rig.drive(UP, 0.6)
        t_last = time.monotonic()
        deadline = t_last + 2.0
        while not rig.status.watchdog_active:
            assert time.monotonic() < deadline, "the watchdog never tripped"
            rig.sm.update(timeout=0.01)
        assert time.monotonic() - t_last < 0.2 + 1.1  # timeout, plus one status period
        held = rig.ee
        rig.wait(0.6)
        assert np.linalg.norm(rig.ee - held) < 0.005
        assert rig.status.limit_hits["watchdog"] >= 1
    finally:
        rig.close()


def test_a_command_holds_once_its_valid_for_s_has_passed(zenoh_loopback, prefix):
    """One command at 0.3 m/s, valid for 0.1 s, then silence: the arm moves for 0.1 s
    (3 cm), not for the 0.2 s command timeout (6 cm), and then holds."""
    rig = Rig(zenoh_loopback, prefix, "sim_robot.command_timeout_s=0.2")
    try:
        rig.wait(1.0)
        start = rig.ee
        trips = rig.status.limit_hits.get("watchdog", 0)
        rig.pm.send(topics.ROBOT_COMMAND, RobotCommand(mode="ee_velocity", valid_for_s=0.1,
                    ee_velocity=np.array([0, 0, 0.3, 0, 0, 0])))  # fmt: skip
        deadline = time.monotonic() + 3.0
        while rig.status.limit_hits.get("watchdog", 0) == trips:
            assert time.monotonic() < deadline, "it never held"
            rig.sm.update(timeout=0.02)
        rig.wait(0.5)
        moved = rig.ee[2] - start[2]
        assert 0.01 < moved < 0.045, moved
    finally:
        rig.close()


def test_estop_freezes_until_cleared(zenoh_loopback, prefix):
    rig = Rig(zenoh_loopback, prefix)
    try:
        rig.drive(UP, 0.3)
        rig.pm.send(topics.ROBOT_ESTOP, EStop(engaged=True, reason="test"))
        rig.drive(UP, 0.3)  # the first commands may still land before the e-stop
        frozen = rig.ee
        rig.drive(UP, 0.8)
        assert np.linalg.norm(rig.ee - frozen) < 0.005
        assert rig.status.estop is True and rig.status.limit_hits["estop"] >= 5
        rig.pm.send(topics.ROBOT_ESTOP, EStop(engaged=False))
        rig.wait(0.2)
        rig.drive(UP, 0.8)
        assert rig.ee[2] - frozen[2] > 0.05  # moving again
        assert rig.status.estop is False
    finally:
        err = rig.close()
    assert "E-STOP ENGAGED by safety-test: test" in err and "E-STOP cleared" in err


def test_rejected_commands_do_not_feed_the_watchdog(zenoh_loopback, prefix):
    rig = Rig(zenoh_loopback, prefix, "sim_robot.command_timeout_s=0.2")
    try:
        rig.drive(UP, 0.5)
        rig.drive([np.nan, 0, 0, 0, 0, 0], 1.0)  # a stream of bad commands only
        held = rig.ee
        rig.drive([np.nan, 0, 0, 0, 0, 0], 0.6)
        assert np.linalg.norm(rig.ee - held) < 0.005
        assert rig.status.watchdog_active is True
    finally:
        rig.close()


def test_workspace_clamp_holds(zenoh_loopback, prefix):
    rig = Rig(zenoh_loopback, prefix, "sim_robot.workspace_max=[0.7, 0.45, 0.25]")
    try:
        rig.drive([0, 0, 0.3, 0, 0, 0], 2.0)
        rig.wait(0.5)
        assert rig.ee[2] < 0.255
        assert rig.status.limit_hits["workspace"] > 10
    finally:
        rig.close()


def test_episode_reset_command_and_estop_refusal(zenoh_loopback, prefix):
    import sys

    from .conftest import LAUNCH

    rig = Rig(zenoh_loopback, prefix)

    def reset() -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "teledemo.tools.cli", "episode", "reset", "--config",
             str(LAUNCH), "--set", f"rig.prefix={prefix}", "--set",
             zenoh_override(zenoh_loopback), "--timeout", "4"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip

    try:
        seed = rig.status.scene_seed
        out = reset()
        assert out.returncode == 0, out.stderr
        assert "reset: scene seed" in out.stdout and str(seed) not in out.stdout
        rig.pm.send(topics.ROBOT_ESTOP, EStop(engaged=True))
        rig.wait(0.5)
        out = reset()
        assert out.returncode == 1 and "did not reset" in out.stderr
    finally:
        err = rig.close()
    assert "reset refused: the e-stop is engaged" in err
