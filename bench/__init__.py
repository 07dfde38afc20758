"""teledemo bench: measure the rig, each bench against a baseline where it has one.

    teledemo bench rig             the default rig: frame ratio, CPU, wait between episodes
    teledemo bench cameras         sim camera render rate and CPU, robot loop jitter
    teledemo bench logger          logger CPU, frames lost, bytes/s; HDF5 recorder baseline
    teledemo bench export          export time per codec; LeRobot's recorder baseline
    teledemo bench distributed     latencies across two network namespaces vs one host
    teledemo bench leader-follower emulated SO-101 leader read to follower goal write, rate
    teledemo bench realtime        the control path under two CPU hogs, real time off vs on
    teledemo bench priorities      commands behind frame bursts on one link: Zenoh priorities
    teledemo bench web             phone page to command, frame to console, web CPU per client
    teledemo bench policy          demonstrations, training, then a policy's success vs scripted

Each bench prints a report on stdout and its progress on stderr. The report ends with its
headline figures, each ours against a baseline run in the same command (interleaved), as a
ratio with its goal (bench/harness.py: Headline), then the machine's speed through the run
(bench/speed.py: a virtual machine's CPU can run at half speed for minutes). With --json it
prints on stdout one JSON object and nothing else: the bench, date, machine (CPU model,
cores, that speed), versions (Python, teledemo and its key packages), the arguments, the
raw figures and the headlines (`ours`, `baseline`, `ratio`, `goal`, `met`); the report then
goes to stderr with the progress. The benches are not part of the product:
only `teledemo bench` imports this package, and each bench's module only when it runs.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

import numpy as np

from teledemo.bench.harness import BenchError, envelope, report_on_stderr
from teledemo.bench.speed import SpeedProbe
from teledemo.common.config import ConfigError
from teledemo.common.subcommands import Command, add_commands

BENCHES = {
    "rig": Command(
        "teledemo.bench.rig",
        "the default rig: frame ratio, CPU, wait between episodes",
        add_arguments="add_bench_rig_arguments",
        run="run_rig",
    ),
    "cameras": Command(
        "teledemo.bench.cameras",
        "sim camera render rate and CPU with the robot loop; jitter p99",
        add_arguments="add_cameras_arguments",
        run="run_cameras",
    ),
    "logger": Command(
        "teledemo.bench.logger", "logger CPU, frames lost, bytes/s, stop-to-start; HDF5 baseline"
    ),
    "export": Command(
        "teledemo.bench.export",
        "export time / episode duration per codec; LeRobot's recorder as baseline",
    ),
    "leader-follower": Command(
        "teledemo.bench.leader_follower",
        "emulated SO-101 arms: leader read to follower goal write p50/p99, control rate; "
        "LeRobot's own loop as baseline",
    ),
    "realtime": Command(
        "teledemo.bench.realtime",
        "gamepad event to command and to the robot, robot loop lateness, camera frames, "
        "with two CPU hogs: real-time scheduling off vs on, at 30 and 200 Hz",
    ),
    "priorities": Command(
        "teledemo.bench.priorities",
        "command latency behind camera frame bursts on one Zenoh link: same priority vs REAL_TIME",
    ),
    "web": Command(
        "teledemo.bench.web",
        "phone page event to robot command, camera frame to console screen, web process CPU "
        "per console, in Chromium",
    ),
    "policy": Command(
        "teledemo.bench.policy",
        "record scripted demonstrations, train a small ACT, evaluate it against the scripted "
        "operator on the same seeds (stages)",
    ),
    "distributed": Command(
        "teledemo.bench.distributed",
        "camera-to-logger and input-to-robot latency across two network namespaces "
        "vs one host (root)",
    ),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = add_commands(parser, BENCHES, dest="bench", metavar="BENCH", run_dest="run_bench")
    for bench_parser in sub.choices.values():
        bench_parser.add_argument(
            "--json",
            action="store_true",
            help="print the result as one JSON object on stdout, the report on stderr",
        )


def run(args: argparse.Namespace) -> int:
    """Run the picked bench; with --json, print its result, wrapped, as the only stdout."""
    with report_on_stderr(args.json):
        try:
            with SpeedProbe() as speed:
                code, figures = args.run_bench(args)
        except (BenchError, ConfigError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return getattr(exc, "code", 2)
        headlines = figures.pop("headlines", [])
        for headline in headlines:
            print(headline.line())
        print(speed.result.line())
    if args.json:
        arguments = {k: v for k, v in vars(args).items() if not callable(v)}
        result = envelope(args.bench, arguments, figures, speed.result.figures())
        result["headlines"] = [h.as_dict() for h in headlines]
        print(json.dumps(json_ready(result), indent=2, allow_nan=False))
    return code


def json_ready(value: Any) -> Any:
    """The value as plain JSON data: numpy scalars and arrays as Python numbers and lists
    (json.dumps refuses np.int64 and np.bool_), NaN and infinities as null (JSON has no
    such numbers)."""
    if isinstance(value, np.generic | np.ndarray):
        value = value.tolist()  # .item() for a scalar, nested lists for an array
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    return value
