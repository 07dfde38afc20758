"""The `teledemo` command."""

from __future__ import annotations

import argparse
import sys

from teledemo.common.node import dump_stacks_on_sigusr1
from teledemo.tools import (
    agent,
    bench,
    cameras_list,
    dashboard,
    episode,
    export_lerobot,
    inspect_episodes,
    launch,
    recover,
    router,
    tune,
)

COMMANDS = {
    "launch": (
        launch,
        "run every process of launch.yaml, restart them by policy, stop them in order",
    ),
    "agent": (
        agent,
        "run, on this machine, the processes a launch on any machine asks for (allow-listed)",
    ),
    "bench": (
        bench,
        "measure the rig: recorded frame ratio, CPU, wait between episodes, with a baseline",
    ),
    "router": (router, "a Zenoh router, for networks without multicast (client mode)"),
    "cameras": (cameras_list, "list the cameras (video devices) this machine has"),
    "episode": (episode, "start, stop, discard or label an episode; relabel a saved one"),
    "monitor": (
        dashboard,
        "live dashboard of the rig on this terminal; keys start, stop, label, discard episodes",
    ),
    "tune": (tune, "change the mapper's scales live (pos_scale, rot_scale, ...)"),
    "recover": (
        recover,
        "turn unfinished episodes (killed logger, power cut, full disk) into valid ones",
    ),
    "export": (
        export_lerobot,
        "export recorded episodes as a LeRobot dataset, resampled onto the fps grid",
    ),
    "inspect": (
        inspect_episodes,
        "show an episode's topics, counts, rates, camera gaps and metadata",
    ),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="teledemo",
        description="Teleoperate a robot and record synchronized demonstration episodes.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=(module.__doc__ or help_text).strip())
        p.formatter_class = argparse.RawDescriptionHelpFormatter
        module.add_arguments(p)
        p.set_defaults(run=module.run)
    args = parser.parse_args(argv)
    dump_stacks_on_sigusr1()
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
