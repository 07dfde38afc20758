"""teledemo monitor: the rig's live dashboard on this terminal, with episode control keys.

    teledemo monitor [--config launch.yaml] [--set KEY=VALUE ...] [--task T]

It joins the rig of launch.yaml (its prefix and `zenoh:` section; `--set` overrides as for
`teledemo launch`) and shows, redrawn every second:
  - each topic's rate against the rate launch.yaml expects, its latency (receive time
    minus the message's capture stamp, smoothed), and messages dropped (gaps in seq);
  - each process: alive, STALLED (no heartbeat) or DIED, its machine, CPU and memory;
  - the recording: state, episode index, its duration and task, and the logger's disk;
  - in bold red what needs you: a camera below its rate, a stale stream, a stalled or
    dead process, a nearly full disk (thresholds: the `monitor:` section of launch.yaml).

Keys (the same events as `teledemo episode`; the logger's answer shows on the screen):
  s  start an episode         e  stop it as a success     f  stop it as a failure
  l  label the episode success, press again for failure (while or just after recording)
  d  discard it (press twice) t  type the task for the next episodes (Enter, Esc)
  r  reset the scene (sim)    q  quit (Ctrl-C too)

It runs next to the rig: the monitor that `teledemo launch` starts keeps logging and
serving Foxglove on port 8765, so this one starts no Foxglove server unless
--foxglove-port is given. Without a terminal it prints the plain-text table instead.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from teledemo.common import node as node_lib
from teledemo.common.config import ConfigError, LaunchConfig
from teledemo.processes import monitor

NAME = "monitor-cli"
"""Its process name on the bus (heartbeat, liveliness), apart from the rig's monitor."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", default="launch.yaml", help="launch file of the rig (default: %(default)s)"
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a setting by its dotted key, as for `teledemo launch` (repeatable)",
    )
    parser.add_argument(
        "--task", default="", help="task of the episodes started with `s` (default: rig.task)"
    )
    parser.add_argument(
        "--foxglove-port",
        type=int,
        default=0,
        help="also serve Foxglove's live view on this port (default: off; the launched "
        "monitor serves it on 8765)",
    )


def run(args: argparse.Namespace) -> int:
    node_lib.setup_logging()

    def monitor_section(launch: LaunchConfig) -> str:
        """The rig's monitor section (thresholds, intervals), if launch.yaml has a monitor."""
        return next((p.name for p in launch.processes if p.module == "monitor"), "monitor")

    try:
        node, cfg = node_lib.open_node(
            NAME, monitor.MonitorConfig, args.config, args.set, monitor_section
        )
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    cfg = dataclasses.replace(cfg, foxglove_port=args.foxglove_port)
    with node:
        monitor.run(node, cfg, task=args.task)
    return 0
