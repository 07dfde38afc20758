"""A gamepad drives an emulated SO-101 in joint-delta mode, on real processes:
`teledemo launch rigs/so101_gamepad.yaml`, the pad a FIFO of real evdev events, LeRobot's
own SOFollower on an emulated Feetech bus."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from teledemo.common.bus import Bus, SubMaster
from teledemo.common.servo_emulator import ArmProcess
from teledemo.schemas import InputState, RobotState, topics

from .conftest import REPO, zenoh_override
from .evdev_fifo import EventFifo
from .servo_rig import CALIBRATION, FOLLOWER_ID
from .test_leader_follower import write_video

pytestmark = pytest.mark.slow  # every test here starts processes

RIG = REPO / "rigs" / "so101_gamepad.yaml"
JOINT_SCALE = 45.0  # deg/s at full deflection, the rig file's
PAN, GRIPPER = 0, 5


@pytest.mark.lerobot
def test_sticks_and_triggers_move_the_joints_only_with_the_deadman(
    tmp_path, zenoh_loopback, prefix, calibration_dir
):
    follower = ArmProcess(tmp_path / "follower", calibration=CALIBRATION).start()
    fifo = EventFifo(tmp_path / "event0")
    video = tmp_path / "front.avi"
    write_video(video)
    camera = f"{{name: front, source: '{video}', width: 320, height: 240, rate_hz: 30, loop: true}}"
    launch = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "teledemo.tools.cli",
            "launch",
            str(RIG),
            "--data",
            str(tmp_path / "data"),
            "--set",
            f"rig.prefix={prefix}",
            "--set",
            zenoh_override(zenoh_loopback),
            "--set",
            f"lerobot_robot.port={follower.path}",
            "--set",
            f"lerobot_robot.id={FOLLOWER_ID}",
            "--set",
            f"input.gamepad.path={fifo.path}",
            "--set",
            "mapper.smoothing=none",
            "--set",
            f"camera_front.cameras=[{camera}]",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    bus = Bus("test", prefix, zenoh_loopback)
    sm = SubMaster(bus, [], queued=[topics.ROBOT_STATE, "input/gamepad"])
    states: list[RobotState] = []
    pads: list[InputState] = []

    def pump(seconds: float) -> None:
        end = time.monotonic() + seconds
        while True:
            sm.update(timeout=0.02)
            for _t, _r, msg in sm.drain():
                (states if isinstance(msg, RobotState) else pads).append(msg)
            if time.monotonic() >= end:
                return

    def until(condition, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not condition():
            assert time.monotonic() < deadline, f"timed out after {timeout} s: {what}"
            pump(0.0)

    try:
        until(lambda: states, 60.0, "the follower's first state")
        fifo.plug()
        fifo.abs(X=32767, RZ=1023)  # stick right, RT pressed; LB not held: nothing moves
        until(lambda: pads and pads[-1].axes.get("lx") == 1.0, 10.0, "the stick on input/gamepad")
        pump(0.5)
        still = states[-1].joint_target
        assert np.abs(np.array([s.joint_target for s in states[-20:]]) - still).max() < 1e-6
        fifo.key("TL", True)  # hold LB: the pan turns at joint_scale, the gripper opens
        until(lambda: states[-1].joint_target[PAN] - still[PAN] > 1.0, 10.0, "the pan to move")
        t0, pan0 = states[-1].stamp_ns, states[-1].joint_target.copy()
        pump(1.0)
        moved = states[-1]
        speed = (moved.joint_target - pan0) / ((moved.stamp_ns - t0) / 1e9)
        assert speed[PAN] == pytest.approx(JOINT_SCALE, rel=0.15), speed
        assert speed[GRIPPER] == pytest.approx(JOINT_SCALE, rel=0.15), speed  # RT: gripper.pos up
        assert np.abs(speed[1:GRIPPER]).max() < 0.5  # the other joints stay
        assert moved.joint_pos[PAN] - still[PAN] > 20  # the servo follows its goal
        fifo.key("TL", False)  # release: it stops, stick still pushed
        until(lambda: pads[-1].buttons.get("lb") is False, 10.0, "LB released on input/gamepad")
        pump(0.3)
        stopped = states[-1].joint_target.copy()
        pump(0.5)
        assert np.abs(states[-1].joint_target - stopped).max() < 1e-6
    finally:
        fifo.unplug()
        launch.send_signal(signal.SIGINT)
        out, _ = launch.communicate(timeout=60)
        bus.close()
        follower.stop()
    assert launch.returncode == 0, out[-4000:]
