"""Safety enforced by the robot loop, on the real sim_robot process over a real bus."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from teledemo.common.bus import SubMaster
from teledemo.common.episode_client import EpisodeClient
from teledemo.common.rate import Ratekeeper
from teledemo.schemas import EStop, RobotCommand, RobotState, RobotStatus, topics

from .conftest import LAUNCH, process_cmd, zenoh_override
from .harness import RigUnderTest, set_args

pytestmark = pytest.mark.slow  # every test here starts processes


class Rig(RigUnderTest):
    """sim_robot alone on the test's prefix, and the test driving it as a mapper would."""

    def __init__(self, zenoh_section, prefix, *sets, wrapper: str = "", env=None):
        overrides = {"rig.prefix": prefix, "zenoh": zenoh_section}
        cmd = process_cmd(
            "sim_robot", *set_args(overrides), *[a for s in sets for a in ("--set", s)]
        )
        if wrapper:  # python WRAPPER MODULE ...: the wrapper runs the process's module
            cmd[1:3] = [wrapper, cmd[2]]
        log = Path(tempfile.mkdtemp(prefix="teledemo-safety-")) / "sim_robot.log"
        super().__init__(
            [cmd],
            log,
            prefix,
            zenoh_section,
            [topics.ROBOT_STATE, topics.ROBOT_STATUS],
            name="safety-test",
            env=env,
        )
        self.wait_until("sim_robot's first status", lambda: self.sm[topics.ROBOT_STATUS], 30)
        self.rk = Ratekeeper(30)

    def drive(self, velocity, seconds: float, **kw) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.pm.send(
                topics.ROBOT_COMMAND,
                RobotCommand(
                    mode="ee_velocity", ee_velocity=np.asarray(velocity, dtype=float), **kw
                ),
            )
            self.sm.update()
            self.rk.keep_time()

    @property
    def ee(self) -> np.ndarray:
        state = self.sm[topics.ROBOT_STATE]
        assert isinstance(state, RobotState)
        return state.ee_pos.copy()

    @property
    def status(self) -> RobotStatus:
        return self.sm[topics.ROBOT_STATUS]


UP = [0, 0, 0.15, 0, 0, 0]


def test_nan_and_inf_are_rejected_and_counted(zenoh_loopback, prefix):
    rig = Rig(zenoh_loopback, prefix)
    try:
        rig.pump_for(1.0)
        start = rig.ee
        rig.drive([np.nan, 0, 0, 0, 0, 0], 0.5)
        rig.drive(UP, 0.3, gripper=float("inf"))
        rig.pump_for(1.2)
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
        rig.pump_for(0.6)
        assert np.linalg.norm(rig.ee - held) < 0.005
        assert rig.status.limit_hits["watchdog"] >= 1
    finally:
        rig.close()


def test_a_wall_clock_step_back_does_not_extend_a_command(zenoh_loopback, prefix, tmp_path):
    """The wall clock steps back 60 s while the last command is in force: the arm still
    holds once the command timeout has passed."""
    flag = tmp_path / "step"
    env = {**os.environ, "WALL_STEP_FILE": str(flag)}
    rig = Rig(
        zenoh_loopback,
        prefix,
        "sim_robot.command_timeout_s=0.2",
        wrapper=str(Path(__file__).with_name("wall_step.py")),
        env=env,
    )
    try:
        rig.drive(UP, 0.6)
        flag.touch()  # within the last command's life
        t_last = time.monotonic()
        deadline = t_last + 3.0
        while not rig.status.watchdog_active:
            assert time.monotonic() < deadline, "the watchdog never tripped"
            rig.sm.update(timeout=0.01)
        held = rig.ee
        rig.pump_for(0.6)
        assert np.linalg.norm(rig.ee - held) < 0.005
    finally:
        rig.close()


@pytest.mark.parametrize(
    ("command_timeout_s", "valid_for_s", "least_m", "most_m"),
    [
        # Valid for 0.2 s with a 0.6 s command timeout: the arm moves for about 0.2 s (6 cm),
        # not for the timeout (18 cm); a resend still in flight may add a period.
        (0.6, 0.2, 0.03, 0.11),
        # Valid for 5 s with a 0.2 s timeout: it holds after the timeout (6 cm), not after 5 s.
        (0.2, 5.0, 0.02, 0.09),
    ],
)
def test_a_command_holds_at_its_valid_for_s_or_the_command_timeout_if_sooner(
    zenoh_loopback, prefix, command_timeout_s, valid_for_s, least_m, most_m
):
    """A command at 0.3 m/s, sent until robot/state shows it applied, then silence: the arm
    moves until the sooner of its valid_for_s and the driver's command timeout, then holds."""
    rig = Rig(zenoh_loopback, prefix, f"sim_robot.command_timeout_s={command_timeout_s}")
    try:
        rig.pump_for(1.0)
        start = rig.ee
        trips = rig.status.limit_hits.get("watchdog", 0)
        before = rig.sm[topics.ROBOT_STATE].command_recv_ns
        deadline = time.monotonic() + 3.0
        up = RobotCommand(
            mode="ee_velocity", valid_for_s=valid_for_s, ee_velocity=np.array([0, 0, 0.3, 0, 0, 0])
        )
        while rig.sm[topics.ROBOT_STATE].command_recv_ns == before:
            assert time.monotonic() < deadline, "the command was never applied"
            rig.pm.send(topics.ROBOT_COMMAND, up)
            rig.sm.update()
            rig.rk.keep_time()
        while rig.status.limit_hits.get("watchdog", 0) == trips:
            assert time.monotonic() < deadline, "it never held"
            rig.sm.update(timeout=0.02)
        rig.pump_for(0.5)
        moved = rig.ee[2] - start[2]
        assert least_m < moved < most_m, moved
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
        rig.pump_for(0.2)
        rig.drive(UP, 0.8)
        assert rig.ee[2] - frozen[2] > 0.05  # moving again
        assert rig.status.estop is False
    finally:
        err = rig.close()
    assert "E-STOP ENGAGED by safety-test: test" in err and "E-STOP cleared" in err


def estop_cli(zenoh_section, prefix: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "teledemo.tools.cli",
            "estop",
            *args,
            "--config",
            str(LAUNCH),
            "--set",
            f"rig.prefix={prefix}",
            "--set",
            zenoh_override(zenoh_section),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_teledemo_estop_holds_the_robot_until_cleared_and_waits_for_the_driver(
    zenoh_loopback, prefix
):
    rig = Rig(zenoh_loopback, prefix)
    try:
        engage = estop_cli(zenoh_loopback, prefix, "--reason", "cli test")
        assert engage.returncode == 0, engage.stderr
        assert "e-stop ENGAGED" in engage.stdout
        rig.pump_for(0.2)
        assert rig.status.estop is True
        frozen = rig.ee
        rig.drive(UP, 0.6)
        assert np.linalg.norm(rig.ee - frozen) < 0.005
        clear = estop_cli(zenoh_loopback, prefix, "--clear")
        assert clear.returncode == 0, clear.stderr
        assert "e-stop cleared" in clear.stdout
        rig.pump_for(0.2)
        rig.drive(UP, 0.8)
        assert rig.ee[2] - frozen[2] > 0.05
    finally:
        err = rig.close()
    assert "E-STOP ENGAGED by estop: cli test" in err


def test_teledemo_estop_with_no_driver_says_so_and_exits_1(zenoh_loopback, prefix):
    run = estop_cli(zenoh_loopback, prefix, "--timeout", "1")
    assert run.returncode == 1
    assert f"no robot driver confirmed the e-stop on {prefix}/robot/status" in run.stderr


def test_a_rejected_command_holds_and_leaves_nothing_for_the_watchdog(zenoh_loopback, prefix):
    """A stream of bad commands after good ones: the first holds the arm, none keeps it
    moving, and the watchdog has no command left in force to expire (no spurious hit)."""
    rig = Rig(zenoh_loopback, prefix, "sim_robot.command_timeout_s=0.2")
    try:
        rig.drive(UP, 0.5)
        rig.drive([np.nan, 0, 0, 0, 0, 0], 1.0)  # a stream of bad commands only
        held = rig.ee
        rig.drive([np.nan, 0, 0, 0, 0, 0], 0.6)
        rig.pump_for(1.2)  # a status period
        assert np.linalg.norm(rig.ee - held) < 0.005
        assert rig.status.limit_hits.get("nonfinite", 0) > 10
        assert rig.status.limit_hits.get("watchdog", 0) == 0
        assert rig.status.watchdog_active is False
    finally:
        rig.close()


def test_a_command_that_arrives_expired_is_dropped_and_counted(zenoh_loopback, prefix):
    """valid_for_s=0.1 ms: each command has expired before the loop (which checks new
    commands once a control period) sees it."""
    rig = Rig(zenoh_loopback, prefix)
    try:
        rig.pump_for(1.0)
        start = rig.ee
        rig.drive(UP, 1.0, valid_for_s=1e-4)
        deadline = time.monotonic() + 3.0
        while rig.status.limit_hits.get("expired", 0) < 10:
            assert time.monotonic() < deadline, rig.status.limit_hits
            rig.sm.update(timeout=0.05)
        assert rig.ee[2] - start[2] < 0.05  # 1 s at 0.15 m/s would be 0.15 m
    finally:
        rig.close()


def test_workspace_clamp_holds(zenoh_loopback, prefix):
    rig = Rig(zenoh_loopback, prefix, "sim_robot.workspace_max=[0.7, 0.45, 0.25]")
    try:
        rig.drive([0, 0, 0.3, 0, 0, 0], 2.0)
        rig.pump_for(0.5)
        assert rig.ee[2] < 0.255
        assert rig.status.limit_hits["workspace"] > 10
    finally:
        rig.close()


def test_reset_replies_with_the_new_seed_and_is_refused_under_estop(zenoh_loopback, prefix):
    import sys

    from .conftest import LAUNCH

    rig = Rig(zenoh_loopback, prefix)
    client = EpisodeClient(rig.bus)

    def reset() -> subprocess.CompletedProcess:
        return subprocess.run(
            [
                sys.executable,
                "-m",
                "teledemo.tools.cli",
                "episode",
                "reset",
                "--config",
                str(LAUNCH),
                "--set",
                f"rig.prefix={prefix}",
                "--set",
                zenoh_override(zenoh_loopback),
                "--timeout",
                "4",
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )

    try:
        seed = rig.status.scene_seed
        reply = client.reset(timeout_s=4.0)
        assert (reply.result, reply.action) == ("ok", "reset")
        assert reply.scene_seed >= 0 and reply.scene_seed != seed
        deadline = time.monotonic() + 3
        while rig.status.scene_seed != reply.scene_seed:  # the scene the reply promised
            assert time.monotonic() < deadline, "robot/status never showed the new seed"
            rig.sm.update(timeout=0.05)
        out = reset()
        assert out.returncode == 0, out.stderr
        new_seed = int(out.stdout.split("reset: scene seed")[1])
        assert new_seed not in (seed, reply.scene_seed)
        rig.pm.send(topics.ROBOT_ESTOP, EStop(engaged=True))
        deadline = time.monotonic() + 3
        while not rig.status.estop:
            assert time.monotonic() < deadline, "the e-stop was not engaged"
            rig.sm.update(timeout=0.05)
        refused = client.reset(timeout_s=4.0)
        assert (refused.result, refused.reason) == ("refused", "estop")
        assert refused.scene_seed == new_seed  # the scene stays as it is
        out = reset()
        assert out.returncode == 1 and "e-stop is engaged" in out.stderr
    finally:
        err = rig.close()
    assert "refused: the e-stop is engaged" in err


def test_a_reset_with_a_seed_sets_up_that_scene_again(zenoh_loopback, prefix):
    """A recorded episode's seed puts the cube where it was; a negative one is refused."""
    rig = Rig(zenoh_loopback, prefix)
    client = EpisodeClient(rig.bus)

    def cube_after_reset(seed: int | None) -> tuple[int, list[float]]:
        reply = client.reset(timeout_s=4.0, seed=seed)
        assert reply.ok, reply.message
        deadline = time.monotonic() + 3
        while rig.status.scene_seed != reply.scene_seed:
            assert time.monotonic() < deadline, "robot/status never showed the new seed"
            rig.sm.update(timeout=0.05)
        return reply.scene_seed, rig.status.objects["cube"]

    try:
        seed, cube = cube_after_reset(1234)
        assert seed == 1234
        other_seed, other_cube = cube_after_reset(None)
        assert other_seed != 1234 and other_cube != cube
        assert cube_after_reset(1234) == (1234, cube)
        refused = client.reset(timeout_s=4.0, seed=-5)
        assert (refused.result, refused.reason) == ("refused", "bad_request")
        assert refused.scene_seed == 1234 and "negative" in refused.message
    finally:
        rig.close()


def test_a_restarted_driver_starts_with_its_estop_cleared(zenoh_loopback, prefix):
    """The e-stop is held in the driver process: a driver killed while engaged and started
    again comes up cleared and moves, whatever the e-stop topic last carried."""
    rig = Rig(zenoh_loopback, prefix)
    try:
        rig.pm.send(topics.ROBOT_ESTOP, EStop(engaged=True, reason="test"))
        deadline = time.monotonic() + 10
        while not rig.status.estop:
            assert time.monotonic() < deadline, "the e-stop was never engaged"
            rig.pump_for(0.05)
        rig.proc.kill()
        rig.proc.wait(timeout=10)
    finally:
        rig.close()
    again = Rig(zenoh_loopback, prefix)
    try:
        assert again.status.estop is False  # its first status
        deadline = time.monotonic() + 10
        while again.sm[topics.ROBOT_STATE] is None:
            assert time.monotonic() < deadline, "no robot state from the new driver"
            again.sm.update(timeout=0.05)
        start = again.ee
        again.drive(UP, 0.8)
        assert again.ee[2] - start[2] > 0.05
        assert again.status.estop is False and not again.status.limit_hits.get("estop")
    finally:
        again.close()


def test_status_real_time_factor_and_jitter_match_the_published_states(zenoh_loopback, prefix):
    """robot/status's real-time factor and p99 loop jitter, checked against what the
    driver's own sim/state and robot/state stamps show, before and after the test stalls
    the driver (SIGSTOP) five times for 0.3 s."""
    import os
    import signal

    from teledemo.schemas import SimState

    rig = Rig(zenoh_loopback, prefix)
    log = SubMaster(rig.bus, [], queued=[topics.SIM_STATE, topics.ROBOT_STATE, topics.ROBOT_STATUS])
    try:
        rig.pump_for(3.5)
        first_stall_ns = time.time_ns()
        for _ in range(5):
            os.kill(rig.proc.pid, signal.SIGSTOP)
            time.sleep(0.3)
            os.kill(rig.proc.pid, signal.SIGCONT)
            rig.pump_for(0.3)
        rig.pump_for(6.0)  # until the last 300 periods are all after the test subscribed
        log.update()
        msgs = [m for _t, _r, m in log.drain()]
    finally:
        rig.close()
    sim_time = {m.stamp_ns: m.sim_time for m in msgs if isinstance(m, SimState)}
    states = [m for m in msgs if isinstance(m, RobotState)]
    statuses = [m for m in msgs if isinstance(m, RobotStatus)]
    assert all(b.seq == a.seq + 1 for a, b in zip(states, states[1:], strict=False))

    # Real-time factor: sim time gained over wall time between the statuses that close
    # a window (a status more than 0.5 s after the last such one; others repeat it). The
    # driver reads its clock just after the stamp: a window with an end whose tick was
    # itself stalled (the next state over 0.1 s later) is not compared.
    following = {a.stamp_ns: b.stamp_ns for a, b in zip(states, states[1:], strict=False)}

    def clean(status: RobotStatus) -> bool:
        return following.get(status.stamp_ns, 0) - status.stamp_ns < 100_000_000

    mark, checked, slowest = statuses[0], 0, 1.0
    for status in statuses[1:]:
        wall = (status.stamp_ns - mark.stamp_ns) / 1e9
        if wall <= 0.5:
            continue
        want = (sim_time[status.stamp_ns] - sim_time[mark.stamp_ns]) / wall
        if clean(mark) and clean(status):
            assert status.real_time_factor == pytest.approx(want, abs=0.03), (status, wall)
            checked, slowest = checked + 1, min(slowest, want)
        mark = status
    assert checked >= 5 and slowest < 0.85  # the stalls show

    # p99 jitter: how far each of the last 300 periods between robot states strayed from
    # 1/30 s, its 99th percentile, at each status. Compared before the stalls (all small)
    # and once the test has seen a whole window of 300 (then it is the driver's window).
    stamp_index = {s.stamp_ns: k for k, s in enumerate(states)}
    before, after = [], []
    for status in statuses:
        k = stamp_index[status.stamp_ns]
        if k < 30 or (status.stamp_ns > first_stall_ns and k < 300):
            continue
        stamps = np.array([s.stamp_ns for s in states[k - min(k, 300) : k + 1]]) / 1e9
        errors = np.sort(np.abs(np.diff(stamps) - 1 / 30))
        want = 1000 * errors[min(len(errors) - 1, int(0.99 * len(errors)))]
        assert status.loop_jitter_p99_ms == pytest.approx(want, abs=10), (k, want)
        (before if status.stamp_ns < first_stall_ns else after).append(want)
    assert before and max(before) < 20  # steady
    assert after and min(after) > 200  # the 0.3 s stalls, in every full window since
    assert 29 < statuses[2].loop_hz < 31


def test_robot_type_in_sim_robot_says_where_it_moved():
    out = subprocess.run(
        process_cmd("sim_robot", "--set", "sim_robot.robot_type=x"),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode != 0
    assert "sim_robot.robot_type: no longer set here: set rig.robot_type" in out.stderr


def test_the_rigs_robot_type_reaches_robot_state_and_status(zenoh_loopback, prefix):
    rig = Rig(zenoh_loopback, prefix, "rig.robot_type=test_bot")
    try:
        deadline = time.monotonic() + 10
        while rig.sm[topics.ROBOT_STATE] is None:
            assert time.monotonic() < deadline, "no robot/state"
            rig.sm.update(timeout=0.1)
        assert rig.sm[topics.ROBOT_STATE].robot_type == "test_bot"
        assert rig.status.robot_type == "test_bot"
    finally:
        rig.close()
