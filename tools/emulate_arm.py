"""Emulate an SO-101 arm's Feetech servo bus on a pty: a leader, a follower or both.

Each arm is served on a pseudo-terminal behind a stable symlink in --dir (`follower`,
`leader`), so LeRobot's own Feetech bus opens it as it would a USB adapter at 1 Mbaud. The
leader's hand moves by --script. With --calibration-dir, LeRobot calibration files that
match the emulated servos are written there (use it as HF_LEROBOT_CALIBRATION). The
emulator itself: common/servo_emulator/.
"""

from __future__ import annotations

import argparse
import signal
import threading
from pathlib import Path

from teledemo.common.servo_emulator.arm import EmulatedArm
from teledemo.common.servo_emulator.calibration import write_lerobot_calibration
from teledemo.common.servo_emulator.process import run_as_hardware
from teledemo.common.servo_emulator.scripts import SCRIPTS, leader_arm


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--arm", choices=["so101", "so100"], default="so101", help="arm to emulate (six STS3215)"
    )
    parser.add_argument(
        "--role",
        choices=["follower", "leader", "pair"],
        default="pair",
        help="a follower, a leader, or both (default: %(default)s)",
    )
    parser.add_argument(
        "--dir", default=".", help="folder for the port symlinks `follower` and `leader`"
    )
    parser.add_argument(
        "--script",
        choices=sorted(SCRIPTS),
        default="wave",
        help="how the emulated hand moves the leader (default: %(default)s)",
    )
    parser.add_argument(
        "--calibration-dir",
        help="also write LeRobot calibration files matching the emulated servos here (use it as "
        "HF_LEROBOT_CALIBRATION): robots/so_follower/ID.json and teleoperators/so_leader/ID.json",
    )
    parser.add_argument("--robot-id", default="emulated_follower", help="follower calibration id")
    parser.add_argument("--teleop-id", default="emulated_leader", help="leader calibration id")


def run(args: argparse.Namespace) -> int:
    run_as_hardware()
    folder = Path(args.dir)
    folder.mkdir(parents=True, exist_ok=True)
    roles = ["follower", "leader"] if args.role == "pair" else [args.role]
    arms = []
    for role in roles:
        path = folder / role
        arm = leader_arm(path, args.script) if role == "leader" else EmulatedArm(path)
        arms.append((role, arm.start()))
    if args.calibration_dir:
        root = Path(args.calibration_dir)
        for role in roles:
            kind, name, ident = (
                ("robots", "so_follower", args.robot_id)
                if role == "follower"
                else ("teleoperators", "so_leader", args.teleop_id)
            )
            written = write_lerobot_calibration(root / kind / name / f"{ident}.json")
            print(f"calibration: {written}", flush=True)
    for role, arm in arms:
        print(f"{role}: {arm.path.absolute()} -> {arm.device}", flush=True)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(0.5):
        pass
    for _, arm in arms:
        arm.stop()
    return 0
