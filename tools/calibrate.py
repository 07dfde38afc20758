"""Calibrate a LeRobot robot or teleoperator (leader arm) with LeRobot's own flow, here in the
terminal, and say where the calibration file went.

  teledemo calibrate --robot so101_follower --port /dev/ttyACM0 --id my_follower
  teledemo calibrate --teleop so101_leader --port /dev/ttyACM1 --id my_leader

It connects to the arm without calibrating and runs the type's own calibrate(), as
`lerobot-calibrate` does. For an SO-101: move the arm to the middle of its range and press
ENTER, then move every joint but the wrist roll through its whole range and press ENTER.
If a file for this id exists already, LeRobot first asks whether to keep it (ENTER: it is
written to the motors) or to calibrate anew ('c').

The file is LeRobot's: <calibration-dir>/<id>.json, by default under LeRobot's calibration
folder ($HF_LEROBOT_CALIBRATION, else ~/.cache/huggingface/lerobot/calibration) as
robots/<name>/<id>.json or teleoperators/<name>/<id>.json. A rig finds it through the same
type, id and calibration_dir in its lerobot_robot or leader input section; a file made by
`lerobot-calibrate` works as it is.
"""

from __future__ import annotations

import argparse
import sys

from teledemo.processes.drivers import lerobot_devices


def add_arguments(parser: argparse.ArgumentParser) -> None:
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--robot", metavar="TYPE", help="a LeRobot robot type: so101_follower, ...")
    which.add_argument("--teleop", metavar="TYPE", help="a LeRobot teleoperator: so101_leader, ...")
    parser.add_argument("--port", required=True, help="the arm's serial port, e.g. /dev/ttyACM0")
    parser.add_argument("--id", required=True, help="the arm's name: the file is <id>.json")
    parser.add_argument(
        "--calibration-dir", help="where the file goes (default: LeRobot's calibration folder)"
    )


def run(args: argparse.Namespace) -> int:
    kind, type_name = ("robot", args.robot) if args.robot else ("teleop", args.teleop)
    options = {"port": args.port, "id": args.id}
    if args.calibration_dir:
        options["calibration_dir"] = args.calibration_dir
    config = lerobot_devices.lerobot_config(kind, type_name, options, "calibrate")
    device = lerobot_devices.make_device(kind, type_name, config, "calibrate")
    try:
        device.connect(calibrate=False)
    except (OSError, RuntimeError) as exc:
        print(f"error: {type_name} on {args.port}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    try:
        device.calibrate()
    except KeyboardInterrupt:
        print(f"\ncalibration of {type_name} {args.id!r} interrupted: no file written")
        return 130
    finally:
        device.disconnect()
    print(f"calibration of {type_name} {args.id!r}: {device.calibration_fpath}")
    return 0
