"""teledemo bench cameras: sim_robot and one camera process per MJCF camera (640x480,
30 Hz): render rate, CPU per camera process, the robot loop's jitter and real-time factor;
baseline, one camera with MuJoCo's default rendering (shadows, reflections, 4x MSAA): CPU
per frame."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np

from teledemo.bench.harness import (
    Progress,
)
from teledemo.common.bus import SubMaster
from teledemo.common.config import load_launch
from teledemo.common.node import open_bus
from teledemo.common.subcommands import add_rig_arguments
from teledemo.schemas import topics


def add_cameras_arguments(cams: argparse.ArgumentParser) -> None:
    add_rig_arguments(cams, positional=True)
    cams.add_argument("--cameras", default="front,wrist,top", help="MJCF cameras, one process each")
    cams.add_argument("--seconds", type=float, default=20.0)


def _camera_phase(args, launch, names: list[str], extra: list[str], seconds: float) -> dict:
    """sim_robot plus one camera process per name; what a bystander sees over `seconds`."""
    from teledemo.schemas import CameraHealth, Heartbeat, RobotStatus

    sets = [a for s in args.set for a in ("--set", s)]
    tail = ["--config", args.config, *sets]
    procs = [subprocess.Popen([sys.executable, "-m", "teledemo.processes.sim_robot", *tail],
                              stderr=subprocess.DEVNULL)]  # fmt: skip
    for name in names:
        spec = json.dumps([{"name": name, "width": 640, "height": 480, "rate_hz": 30}])
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "teledemo.processes.cameras", "--name", "camera_front",
             *tail, "--set", f"camera_front.cameras={spec}", *extra],
            stderr=subprocess.DEVNULL,
        ))  # fmt: skip
    bus = open_bus("bench", launch)
    sm = SubMaster(bus, [], queued=["camera/*/health", topics.ROBOT_STATUS, "heartbeat/*"])
    health: dict[str, list[float]] = {n: [] for n in names}
    cpu: list[float] = []
    robot_cpu: list[float] = []
    jitter: list[float] = []
    rtf: list[float] = []
    bar = Progress("bench cameras", seconds, "s")
    try:
        time.sleep(5.0)  # start-up, and llvmpipe compiling its shaders
        sm.update()
        sm.drain()
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            bar.update(round(seconds - (end - time.monotonic())))
            sm.update(timeout=0.2)
            for _t, _r, msg in sm.drain():
                if isinstance(msg, CameraHealth) and msg.camera in health:
                    health[msg.camera].append(msg.rate_hz)
                elif isinstance(msg, RobotStatus):
                    jitter.append(msg.loop_jitter_p99_ms)
                    rtf.append(msg.real_time_factor)
                elif isinstance(msg, Heartbeat):
                    (robot_cpu if msg.process == "sim_robot" else cpu).append(msg.cpu_percent)
    finally:
        bar.close()
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=20)
        bus.close()
    return {
        "render_hz": {n: float(np.mean(v)) if v else 0.0 for n, v in health.items()},
        "camera_cpu_percent_each": float(np.mean(cpu)) if cpu else 0.0,
        "sim_robot_cpu_percent": float(np.mean(robot_cpu)) if robot_cpu else 0.0,
        "robot_loop_jitter_p99_ms": float(max(jitter)) if jitter else 0.0,
        "robot_loop_jitter_p99_ms_median_of_windows": float(np.median(jitter)) if jitter else 0.0,
        "robot_real_time_factor": float(np.mean(rtf)) if rtf else 0.0,
    }


def run_cameras(args: argparse.Namespace) -> tuple[int, dict]:
    launch = load_launch(args.config, args.set)
    names = [n for n in args.cameras.split(",") if n]
    from teledemo.common.rate import Ratekeeper

    print("bench: floor, a bare 30 Hz loop that does nothing, 10 s", file=sys.stderr)
    bare = Ratekeeper(30.0, window=300)
    for _ in range(300):
        bare.keep_time()
    floor_p99 = bare.jitter_p99_ms
    print(f"bench: {len(names)} sim cameras at 640x480, 30 Hz, with the robot loop, "
          f"{args.seconds:g} s ...", file=sys.stderr)  # fmt: skip
    ours = _camera_phase(args, launch, names, [], args.seconds)
    print("bench: baseline, one camera with MuJoCo's default shadows, reflections, 4x MSAA",
          file=sys.stderr)  # fmt: skip
    base = _camera_phase(
        args, launch, names[:1],
        ["--set", "camera_front.shadows=true", "--set", "camera_front.reflections=true",
         "--set", "camera_front.multisample=4"],
        min(args.seconds, 10.0),
    )  # fmt: skip
    result = {
        "bare_loop_jitter_p99_ms": floor_p99,
        "ours": ours,
        "baseline_default_rendering_one_camera": base,
    }
    for name, hz in ours["render_hz"].items():
        print(f"  {name}: {hz:.1f} Hz")
    print(f"  CPU: {ours['camera_cpu_percent_each']:.0f}% of a core per camera process, "
          f"sim_robot {ours['sim_robot_cpu_percent']:.0f}%")  # fmt: skip
    print(f"  robot loop: p99 jitter {ours['robot_loop_jitter_p99_ms']:.2f} ms (worst "
          f"window; median window {ours['robot_loop_jitter_p99_ms_median_of_windows']:.2f} ms), "
          f"real-time factor {ours['robot_real_time_factor']:.3f}); a bare loop here: p99 "
          f"{floor_p99:.2f} ms")  # fmt: skip
    b = base["render_hz"][names[0]]
    ratio = (ours["camera_cpu_percent_each"] / max(ours["render_hz"][names[0]], 1e-9)) / (
        base["camera_cpu_percent_each"] / max(b, 1e-9)
    )
    result["cpu_per_frame_ratio_to_baseline"] = ratio
    print(f"  baseline ({names[0]} alone, default rendering): {b:.1f} Hz at "
          f"{base['camera_cpu_percent_each']:.0f}% CPU; our CPU per frame is {ratio:.2f}x "
          "the baseline's")  # fmt: skip
    return 0, result
