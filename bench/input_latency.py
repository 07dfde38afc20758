"""teledemo bench input-latency: real input (a gamepad read from a FIFO), mapper and
sim_robot processes; the bench writes evdev reports and times each from the write to the
input state, the mapper's command, and sim_robot receiving it: p50, p99, max."""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from teledemo.bench.harness import (
    BenchError,
    GamepadFifo,
    Progress,
    command_latencies,
    input_latencies,
    percentiles,
)
from teledemo.common.bus import SubMaster
from teledemo.common.config import load_launch
from teledemo.common.node import open_bus
from teledemo.common.subcommands import add_rig_arguments
from teledemo.schemas import topics


def add_input_latency_arguments(lat: argparse.ArgumentParser) -> None:
    add_rig_arguments(lat, positional=True)
    lat.add_argument("--events", type=int, default=2000, help="gamepad reports (default 2000)")
    lat.add_argument("--rate", type=float, default=100.0, help="reports a second (default 100)")


def run_input_latency(args: argparse.Namespace) -> tuple[int, dict]:
    """Real processes (input with a gamepad on a FIFO, mapper, sim_robot) on the rig's
    bus; the bench writes evdev reports and times them through to the robot."""
    from teledemo.common.rate import Ratekeeper
    from teledemo.processes.input_devices.gamepad import LAYOUTS, apply_deadzone, normalize

    if not 0 < args.events <= 20000:
        raise BenchError("--events: 1 to 20000 (each report has a stick value of its own)")
    launch = load_launch(args.config, args.set)
    work = Path(tempfile.mkdtemp(prefix="teledemo-latency-"))
    fifo = work / "event0"
    sets = [a for s in args.set for a in ("--set", s)]
    common = [sys.executable, "-m"]
    tail = ["--config", args.config, *sets]
    procs = [
        subprocess.Popen([*common, "teledemo.processes.sim_robot", *tail], stderr=subprocess.DEVNULL),
        subprocess.Popen([*common, "teledemo.processes.mapper", *tail,
                          "--set", "mapper.smoothing=none"], stderr=subprocess.DEVNULL),
        subprocess.Popen([*common, "teledemo.processes.input", *tail,
                          "--set", "input.device=gamepad", "--set", f"input.gamepad.path={fifo}",
                          "--set", "input.gamepad.layout=xbox"], stderr=subprocess.DEVNULL),
    ]  # fmt: skip
    bus = open_bus("bench", launch)
    queued = ["input/gamepad", topics.ROBOT_COMMAND, topics.ROBOT_STATE]
    sm = SubMaster(bus, [], queued=queued, queue_size=65536)
    deadzone = float(launch.section("input").get("gamepad", {}).get("deadzone", 0.1))
    _code, lo, hi, flip = LAYOUTS["xbox"]["lx"]
    try:
        gamepad = GamepadFifo(fifo, procs)
        report = gamepad.report
        report((1, 0x136, 1))  # hold LB, the dead-man button
        time.sleep(2.0)  # everyone subscribed, the sim running
        sm.update()
        sm.drain()
        writes: dict[float, int] = {}
        rk = Ratekeeper(args.rate)
        bar = Progress("bench input-latency", args.events, "reports")
        for i in range(args.events):
            raw = 10000 + i  # a stick value of its own, past the deadzone: known downstream
            lx = apply_deadzone(normalize(raw, lo, hi, flip, False), deadzone)
            writes[lx] = report((3, 0, raw))
            rk.keep_time()
            if i % 200 == 0:
                bar.update(i)
        time.sleep(1.0)
        bar.update(args.events)
        bar.close()
        sm.update()
        messages = sm.drain()
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=20)
        sm.close()
        bus.close()
    write_of_input, to_input = input_latencies(messages, writes)
    to_command, to_bystander, to_robot, _applied = command_latencies(messages, write_of_input)
    result = {
        "events": args.events,
        "rate_hz": args.rate,
        "event_to_input_state": percentiles(to_input),
        "event_to_mapper_command": percentiles(to_command),
        "event_to_command_at_a_bystander": percentiles(to_bystander),
        "event_to_command_received_by_sim_robot": percentiles(to_robot),
    }
    print(f"{args.events} gamepad reports at {args.rate:g} Hz; latency from the FIFO write:")
    for key in ("event_to_input_state", "event_to_mapper_command",
                "event_to_command_at_a_bystander", "event_to_command_received_by_sim_robot"):  # fmt: skip
        r = result[key]
        if r["n"]:
            print(f"  {key.replace('_', ' ')}: p50 {r['p50_ms']:.2f} ms, "
                  f"p99 {r['p99_ms']:.2f} ms, max {r['max_ms']:.2f} ms (n={r['n']})")  # fmt: skip
        else:
            print(f"  {key.replace('_', ' ')}: no samples")
    return (0 if to_command else 1), result
