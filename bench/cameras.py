"""teledemo bench cameras: sim_robot and one camera process per MJCF camera (640x480,
30 Hz): render rate, CPU per camera process, the robot loop's jitter and real-time factor;
baseline, one camera with MuJoCo's default rendering (shadows, reflections, 4x MSAA): CPU
per frame. The two setups run by turns (--pairs), their samples pooled.

Headlines: our CPU per frame over the baseline's, goal <= 0.3 (shadows, reflections and
MSAA off are there so that three cameras cost less than one with the defaults); and the
slowest camera's render rate over its 30 Hz, goal >= 0.95 (three cameras fit on 2 cores
with the robot loop)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np

from teledemo.bench.harness import BenchError, Headline, Progress, interleaved
from teledemo.common.bus import SubMaster
from teledemo.common.config import load_launch
from teledemo.common.node import open_bus
from teledemo.common.subcommands import add_rig_arguments
from teledemo.schemas import topics

CAMERA_HZ = 30.0
BASELINE = "one camera with MuJoCo's default rendering (shadows, reflections, 4x MSAA)"


def add_cameras_arguments(cams: argparse.ArgumentParser) -> None:
    add_rig_arguments(cams, positional=True)
    cams.add_argument("--cameras", default="front,wrist,top", help="MJCF cameras, one process each")
    cams.add_argument(
        "--seconds",
        type=float,
        default=20.0,
        help="our cameras' time, split over --pairs runs; the baseline's is at most 10 s a run",
    )
    cams.add_argument(
        "--pairs", type=int, default=2, help="runs of ours and the baseline, by turns (default 2)"
    )


def _camera_phase(args, launch, names: list[str], extra: list[str], seconds: float) -> dict:
    """sim_robot plus one camera process per name; what a bystander sees over `seconds`:
    the samples of each figure, for `summary`."""
    from teledemo.schemas import CameraHealth, Heartbeat, RobotStatus

    sets = [a for s in args.set for a in ("--set", s)]
    tail = ["--config", args.config, *sets]
    procs = [subprocess.Popen([sys.executable, "-m", "teledemo.processes.sim_robot", *tail],
                              stderr=subprocess.DEVNULL)]  # fmt: skip
    for name in names:
        spec = json.dumps([{"name": name, "width": 640, "height": 480, "rate_hz": CAMERA_HZ}])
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
    return {"render_hz": health, "cpu": cpu, "robot_cpu": robot_cpu, "jitter": jitter, "rtf": rtf}


def summary(runs: list[dict]) -> dict:
    """The figures of the runs' samples together; CPU per frame is a camera process's CPU
    over its render rate."""
    health = {n: [hz for r in runs for hz in r["render_hz"][n]] for n in runs[0]["render_hz"]}
    cpu, robot_cpu, jitter, rtf = (
        [v for r in runs for v in r[k]] for k in ("cpu", "robot_cpu", "jitter", "rtf")
    )
    render_hz = {n: float(np.mean(v)) if v else 0.0 for n, v in health.items()}
    cpu_percent = float(np.mean(cpu)) if cpu else 0.0
    mean_hz = float(np.mean(list(render_hz.values())))
    return {
        "render_hz": render_hz,
        "camera_cpu_percent_each": cpu_percent,
        "camera_cpu_ms_per_frame": 10.0 * cpu_percent / mean_hz if mean_hz > 0 else None,
        "sim_robot_cpu_percent": float(np.mean(robot_cpu)) if robot_cpu else 0.0,
        "robot_loop_jitter_p99_ms": float(max(jitter)) if jitter else 0.0,
        "robot_loop_jitter_p99_ms_median_of_windows": float(np.median(jitter)) if jitter else 0.0,
        "robot_real_time_factor": float(np.mean(rtf)) if rtf else 0.0,
    }


def headlines(ours: dict, base: dict) -> list[Headline]:
    """CPU per frame over the baseline's; the slowest camera's rate over its own."""
    return [
        Headline(
            "camera CPU per frame",
            ours["camera_cpu_ms_per_frame"],
            base["camera_cpu_ms_per_frame"],
            BASELINE,
            "<= 0.3",
            "ms",
        ),
        Headline(
            f"slowest camera's render rate / {CAMERA_HZ:g} Hz",
            min(ours["render_hz"].values()) / CAMERA_HZ,
            None,
            "",
            ">= 0.95",
        ),
    ]


def run_cameras(args: argparse.Namespace) -> tuple[int, dict]:
    launch = load_launch(args.config, args.set)
    names = [n for n in args.cameras.split(",") if n]
    if not names or not 1 <= args.pairs <= 10 or args.seconds < args.pairs:
        raise BenchError("--cameras: at least one; --pairs: 1 to 10; --seconds: 1 a pair at least")
    from teledemo.common.rate import Ratekeeper

    print("bench: floor, a bare 30 Hz loop that does nothing, 10 s", file=sys.stderr)
    bare = Ratekeeper(30.0, window=300)
    for _ in range(300):
        bare.keep_time()
    floor_p99 = bare.jitter_p99_ms
    run_s = args.seconds / args.pairs
    default_rendering = [
        f"--set=camera_front.{key}" for key in ("shadows=true", "reflections=true", "multisample=4")
    ]

    def ours_run() -> dict:
        print(
            f"bench: {len(names)} sim cameras at 640x480, {CAMERA_HZ:g} Hz, with the robot "
            f"loop, {run_s:g} s ...",
            file=sys.stderr,
        )
        return _camera_phase(args, launch, names, [], run_s)

    def baseline_run() -> dict:
        print(f"bench: baseline, {BASELINE}", file=sys.stderr)
        return _camera_phase(args, launch, names[:1], default_rendering, min(run_s, 10.0))

    ours_runs, base_runs = interleaved(ours_run, baseline_run, args.pairs)
    ours, base = summary(ours_runs), summary(base_runs)
    result = {
        "bare_loop_jitter_p99_ms": floor_p99,
        "ours": ours,
        "baseline_default_rendering_one_camera": base,
        "pairs": args.pairs,
        "headlines": headlines(ours, base),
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
    ratio = result["headlines"][0].ratio
    result["cpu_per_frame_ratio_to_baseline"] = ratio
    print(f"  baseline ({names[0]} alone, default rendering): {b:.1f} Hz at "
          f"{base['camera_cpu_percent_each']:.0f}% CPU; our CPU per frame is "
          f"{'n/a' if ratio is None else f'{ratio:.2f}x'} the baseline's")  # fmt: skip
    return 0, result
