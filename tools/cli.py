"""The `teledemo` command."""

from __future__ import annotations

import argparse
import sys

from teledemo.common.config import ConfigError
from teledemo.common.subcommands import Command, add_commands

# Each command's module is imported only when it is the one run (common/subcommands.py).
COMMANDS = {
    "launch": Command(
        "teledemo.tools.launch",
        "run every process of launch.yaml, restart them by policy, stop them in order",
    ),
    "agent": Command(
        "teledemo.tools.agent",
        "run, on this machine, the processes a launch on any machine asks for (allow-listed)",
    ),
    "bench": Command(
        "teledemo.bench",
        "measure the rig: recorded frame ratio, CPU, wait between episodes, with a baseline",
    ),
    "router": Command(
        "teledemo.tools.router", "a Zenoh router, for networks without multicast (client mode)"
    ),
    "cameras": Command(
        "teledemo.tools.cameras", "list the cameras (video devices) this machine has"
    ),
    "episode": Command(
        "teledemo.tools.episode", "start, stop, discard or label an episode; relabel a saved one"
    ),
    "monitor": Command(
        "teledemo.tools.monitor",
        "live dashboard of the rig on this terminal; keys start, stop, label, discard episodes",
    ),
    "tune": Command(
        "teledemo.tools.tune", "change the mapper's scales live (pos_scale, rot_scale, ...)"
    ),
    "recover": Command(
        "teledemo.tools.recover",
        "turn unfinished episodes (killed logger, power cut, full disk) into valid ones",
    ),
    "export": Command(
        "teledemo.tools.export",
        "export recorded episodes as a LeRobot dataset, resampled onto the fps grid",
    ),
    "train": Command(
        "teledemo.tools.train",
        "train a small ACT on an exported dataset with LeRobot's lerobot-train, on the CPU",
    ),
    "eval": Command(
        "teledemo.tools.eval",
        "a policy's success rate on the sim rig over seeded trials, against the scripted operator",
    ),
    "serve": Command(
        "teledemo.tools.serve",
        "serve a checkpoint with LeRobot's lerobot-policy-server, for a rig's policy.server",
    ),
    "replay": Command(
        "teledemo.tools.replay",
        "play an episode's recorded actions on the running rig's robot; how closely it followed",
    ),
    "estop": Command(
        "teledemo.tools.estop",
        "engage (or --clear) the robot's emergency stop; waits for the driver",
    ),
    "emulate-arm": Command(
        "teledemo.tools.emulate_arm",
        "emulate an SO-101 arm's Feetech servo bus on a pty (leader, follower or both)",
    ),
    "calibrate": Command(
        "teledemo.tools.calibrate",
        "calibrate a LeRobot robot or leader arm with LeRobot's own flow, in this terminal",
    ),
    "inspect": Command(
        "teledemo.tools.inspect",
        "show an episode's topics, counts, rates, camera gaps and metadata",
    ),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="teledemo",
        description="Teleoperate a robot and record synchronized demonstration episodes.",
    )
    add_commands(parser, COMMANDS, dest="command", metavar="COMMAND")
    args = parser.parse_args(argv)
    from teledemo.common.node import dump_stacks_on_sigusr1

    dump_stacks_on_sigusr1()
    try:
        return args.run(args)
    except ConfigError as exc:  # every command's bad config ends here, named and with status 2
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
