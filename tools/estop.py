"""teledemo estop: engage or clear the robot's emergency stop from a terminal.

    teledemo estop                  # hold the robot where it is
    teledemo estop --clear          # let it move again

publishes an EStop message on robot/estop and waits for the driver's answer: its next
robot/status with `estop` set as asked. The driver holds (a LeRobot arm with
`estop_disables_torque` also frees its motors) until the e-stop is cleared, whatever any
input or mapper sends. Exit status 0 once the driver confirms, 1 if no driver answers.
"""

from __future__ import annotations

import argparse
import getpass
import sys
import time

from teledemo.common.bus import PubMaster, SubMaster
from teledemo.common.config import load_launch
from teledemo.common.node import open_bus
from teledemo.common.subcommands import add_rig_arguments
from teledemo.schemas import EStop, RobotStatus, topics

RESEND_S = 0.5
"""How often the request goes out again until the driver's status shows it (a driver that
is starting may not have subscribed yet)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--clear", action="store_true", help="clear the e-stop instead")
    parser.add_argument(
        "--reason", default=f"teledemo estop ({getpass.getuser()})", help="logged by the driver"
    )
    add_rig_arguments(parser)
    parser.add_argument(
        "--timeout", type=float, default=5.0, help="seconds to wait for the driver to confirm"
    )


def run(args: argparse.Namespace) -> int:
    engaged = not args.clear
    bus = open_bus("estop", load_launch(args.config, args.set))
    try:
        pm = PubMaster(bus)
        sm = SubMaster(bus, [], queued=[topics.ROBOT_STATUS])
        deadline = time.monotonic() + args.timeout
        sent_at = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() - sent_at > RESEND_S:
                pm.send(topics.ROBOT_ESTOP, EStop(engaged=engaged, reason=args.reason))
                sent_at = time.monotonic()
            sm.update(timeout=0.05)
            for _topic, _recv, msg in sm.drain():
                if isinstance(msg, RobotStatus) and msg.estop == engaged:
                    print("e-stop ENGAGED: the robot holds" if engaged else "e-stop cleared")
                    return 0
        print(
            f"error: no robot driver confirmed the e-stop on {bus.key(topics.ROBOT_STATUS)} "
            f"within {args.timeout:g} s (is the rig running, with this --config?)",
            file=sys.stderr,
        )
        return 1
    finally:
        bus.close()
