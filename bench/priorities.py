"""teledemo bench priorities: does a burst of camera frames delay a command on one link?

One bench process publishes, from one Zenoh session (so over one link and its transmit
queues), bursts of camera frames and, on a thread of its own, a stream of commands; a
listener process subscribes to both and times each command from its stamp to its
arrival. Three phases: commands alone; with frame bursts, the commands on a topic the bus
sends at DATA priority like the frames (what one transmit queue for everything gives);
and with frame bursts, the commands on robot/command, which the bus sends at REAL_TIME.
Frames and commands are the rig's own messages, sent through its PubMaster.

Headline: the command latency p99 behind the bursts at REAL_TIME over the same at DATA
priority (the baseline), the two phases run by turns (--pairs) and their samples pooled.
Priorities are there so that a command never waits behind a frame: the goal is that they
take at least half of the bursts' tail off (ratio <= 0.5).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time

import numpy as np

from teledemo.bench.harness import BenchError, Headline, Progress, interleaved, percentiles
from teledemo.common.bus import PubMaster, SubMaster
from teledemo.common.config import load_launch
from teledemo.common.node import open_bus
from teledemo.common.rate import Ratekeeper
from teledemo.common.subcommands import add_rig_arguments
from teledemo.schemas import CameraFrame, RobotCommand, topics

DATA_COMMAND = "bench/command"
"""Not a control topic: the bus sends it at DATA priority, the frames' own."""
FRAME_TOPIC = topics.camera_topic("bench")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_rig_arguments(parser, positional=True)
    parser.add_argument(
        "--seconds", type=float, default=10.0, help="per phase, over its --pairs runs (default 10)"
    )
    parser.add_argument(
        "--pairs", type=int, default=2, help="runs of the phases with bursts, by turns (default 2)"
    )
    parser.add_argument("--command-hz", type=float, default=200.0, help="default 200")
    parser.add_argument(
        "--burst", type=int, default=8, help="frames per burst, all at once (default 8)"
    )
    parser.add_argument("--frame-kb", type=int, default=500, help="frame size (default 500 kB)")
    parser.add_argument("--burst-hz", type=float, default=10.0, help="bursts a second (default 10)")


def command(seq: int) -> RobotCommand:
    return RobotCommand(mode="ee_velocity", valid_for_s=0.2, input_stamp_ns=seq)


def listen(config: str, sets: list[str], seconds: float) -> None:
    """The listener's process: each command's stamp-to-arrival time, as JSON on stdout.
    Frames are only counted, in Zenoh's callback: decoding them here would hold the GIL
    that the commands' callbacks wait for, and time this process instead of the link."""
    launch = load_launch(config, sets)
    bus = open_bus("bench-listener", launch)
    sm = SubMaster(bus, [], queued=[topics.ROBOT_COMMAND, DATA_COMMAND], queue_size=1 << 16)
    frames = [0]

    def count(_sample) -> None:
        frames[0] += 1

    frame_sub = bus.session.declare_subscriber(bus.key(FRAME_TOPIC), count)
    print("ready", flush=True)
    latencies: dict[str, list[int]] = {topics.ROBOT_COMMAND: [], DATA_COMMAND: []}
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        sm.update(timeout=0.1)
        for topic, recv_ns, msg in sm.drain():
            latencies[topic].append(recv_ns - msg.stamp_ns)
    print(json.dumps({"latency_ns": latencies, "frames": frames[0]}), flush=True)
    frame_sub.undeclare()
    sm.close()
    bus.close()


def run_phase(args, launch, frames: bool, topic: str, label: str, seconds: float) -> dict:
    """One run of `seconds`: each command's latency (ns) and the frames the listener got."""
    listener = subprocess.Popen(
        [sys.executable, "-c",
         "import sys, json; from teledemo.bench.priorities import listen; "
         "listen(sys.argv[1], json.loads(sys.argv[2]), float(sys.argv[3]))",
         args.config, json.dumps(args.set), str(seconds + 3.0)],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    if listener.stdout.readline().strip() != "ready":
        raise BenchError("the listener did not start", code=1)
    bus = open_bus("bench", launch)
    pm = PubMaster(bus)
    pm.declare(FRAME_TOPIC, bulk=True)
    pm.declare(topic)
    time.sleep(1.0)  # the listener's subscriptions reach us
    jpeg = np.random.default_rng(0).integers(0, 256, args.frame_kb * 1000, np.uint8).tobytes()
    running = True
    lock = threading.Lock()  # PubMaster's seq counters are not for two threads at once

    def send_frames() -> None:
        rk = Ratekeeper(args.burst_hz)
        while running:
            for i in range(args.burst):
                frame = CameraFrame(camera="bench", width=640, height=480, jpeg=jpeg,
                                    intrinsics=np.ones(4), frame_index=i)  # fmt: skip
                with lock:
                    pm.send(FRAME_TOPIC, frame)
            rk.keep_time()

    thread = threading.Thread(target=send_frames, daemon=True)
    if frames:
        thread.start()
    rk = Ratekeeper(args.command_hz)
    count = int(seconds * args.command_hz)
    bar = Progress(f"bench priorities: {label}", count, "commands")
    for i in range(count):
        with lock:
            pm.send(topic, command(i))
        rk.keep_time()
        if i % 200 == 0:
            bar.update(i)
    bar.update(count)
    bar.close()
    running = False
    if frames:
        thread.join()
    out, _ = listener.communicate(timeout=seconds + 30)
    bus.close()
    got = json.loads(out.strip().splitlines()[-1])
    return {"latency_ns": got["latency_ns"][topic], "sent": count, "frames": got["frames"]}


def pooled(runs: list[dict]) -> dict:
    """The percentiles of the runs' latencies together, what they sent and got."""
    result = percentiles([v for r in runs for v in r["latency_ns"]])
    result["sent"] = sum(r["sent"] for r in runs)
    result["frames_received"] = sum(r["frames"] for r in runs)
    return result


def headlines(same: dict, real_time: dict) -> list[Headline]:
    """REAL_TIME's p99 behind the bursts over the same priority's (the baseline)."""
    return [
        Headline(
            "command latency behind frame bursts, p99",
            real_time.get("p99_ms"),
            same.get("p99_ms"),
            "the same commands at DATA priority, like the frames",
            "<= 0.5",
            "ms",
        )
    ]


def run(args: argparse.Namespace) -> tuple[int, dict]:
    if not 1 <= args.seconds <= 600 or not 1 <= args.command_hz <= 2000:
        raise BenchError("--seconds must be 1 to 600 and --command-hz 1 to 2000")
    if not 1 <= args.pairs <= 20:
        raise BenchError("--pairs must be 1 to 20")
    if not 0 < args.burst <= 100 or not 1 <= args.frame_kb <= 10_000:
        raise BenchError("--burst must be 1 to 100 and --frame-kb 1 to 10000")
    launch = load_launch(args.config, args.set)
    run_s = args.seconds / args.pairs
    alone = run_phase(args, launch, False, topics.ROBOT_COMMAND, "alone", args.seconds)
    real_time_runs, same_runs = interleaved(
        lambda: run_phase(args, launch, True, topics.ROBOT_COMMAND, "REAL_TIME", run_s),
        lambda: run_phase(args, launch, True, DATA_COMMAND, "DATA", run_s),
        args.pairs,
    )
    phases = {
        "commands_alone": pooled([alone]),
        "with_frames_same_priority": pooled(same_runs),
        "with_frames_real_time": pooled(real_time_runs),
    }
    same, ours = phases["with_frames_same_priority"], phases["with_frames_real_time"]
    result = {
        **phases,
        "headlines": headlines(same, ours),
        "p99_ratio_same_to_real_time": same["p99_ms"] / ours["p99_ms"] if ours.get("n") else None,
        "max_ratio_same_to_real_time": same["max_ms"] / ours["max_ms"] if ours.get("n") else None,
    }
    print(f"commands at {args.command_hz:g} Hz; frame bursts of {args.burst} x "
          f"{args.frame_kb} kB at {args.burst_hz:g} Hz from the same session; "
          f"{args.pairs} runs of each phase with bursts, by turns:")  # fmt: skip
    for name, r in phases.items():
        if r.get("n"):
            print(f"  {name.replace('_', ' ')}: p50 {r['p50_ms']:.3f} ms, p99 {r['p99_ms']:.3f} "
                  f"ms, max {r['max_ms']:.3f} ms ({r['n']} of {r['sent']} arrived)")  # fmt: skip
        else:
            print(f"  {name.replace('_', ' ')}: no command arrived")
    if result["p99_ratio_same_to_real_time"]:
        print(f"  same priority / REAL_TIME: p99 {result['p99_ratio_same_to_real_time']:.2f}x, "
              f"max {result['max_ratio_same_to_real_time']:.2f}x")  # fmt: skip
    return (0 if ours.get("n") else 1), result
