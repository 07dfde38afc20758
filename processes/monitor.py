"""monitor: says what needs the operator, as plain text every `log_interval_s`.

It runs the watch (common/watch.py: per-topic rate, latency and drops, every process's
state, the recording and the logger's free disk) with no view, so its figures go to its
log; it logs at once each process that comes, stops or dies. `teledemo monitor` draws the
same watch as a terminal dashboard and the web process as the console's figures; the
Foxglove live view is the bridge process (processes/bridge.py).
"""

from __future__ import annotations

from teledemo.common import node as node_lib
from teledemo.common import watch
from teledemo.processes.configs.monitor import MonitorConfig

CONFIG_CLASS = MonitorConfig


def main(argv: list[str] | None = None) -> None:
    node, cfg = node_lib.start("monitor", MonitorConfig, argv)
    with node:  # closes the bus on any exit, exceptions included
        watch.run(node, cfg)


if __name__ == "__main__":
    main()
