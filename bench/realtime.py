"""teledemo bench realtime: the control path under load, real-time scheduling off and on.

Each phase runs the whole rig of launch.yaml (`teledemo launch`: two cameras rendering,
the logger recording, monitor and bridge) with a gamepad on a FIFO as its input, and two
CPU hogs (busy loops the bench starts, bounded in time) on every core. The bench writes
gamepad reports at a fixed rate through one recorded episode and measures:
- device event (the FIFO write) -> the input process's state, and -> the mapper's
  command: p50, p99, max;
- device event -> the command received by the driver, and applied (the first robot state
  that reports it, stamped at the tick that applied it);
- the robot loop's lateness (each tick against its absolute deadline) and its missed
  deadlines, from the episode's own sync report;
- each camera's recorded frame rate, frames recorded and frames lost (seq gaps);
- the garbage collector in the control processes: collections and the longest pause,
  from their heartbeats;
- the baseline: on each CPU, a bare loop that does nothing but keep the robot loop's
  rate, scheduled as the robot driver is (SCHED_FIFO with real time on), beside the rig
  through the same episode (bench/bare_loop.py). Its lateness is what the machine itself
  allows a loop scheduled like the robot's.

It runs each robot rate twice, with launch.yaml's `realtime:` sections off (every process
normal) and on (as the file says), and reports the off/on ratio of every figure. The bench
writes the reports at the servo emulator's HARDWARE_PRIORITY (SCHED_FIFO 70) where it may,
in both phases, like a kernel's input path: a report is stamped when it was written, not
when a hog let the bench run.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from teledemo.bench.harness import (
    BenchError,
    GamepadFifo,
    Progress,
    camera_rates,
    command_latencies,
    input_latencies,
    percentiles,
    wait_for_frames,
)
from teledemo.common.bus import SubMaster
from teledemo.common.config import LaunchConfig, load_launch
from teledemo.common.episode_client import EpisodeClient, NoAnswer
from teledemo.common.episode_file import EpisodeFile
from teledemo.common.node import open_bus
from teledemo.common.rate import Ratekeeper
from teledemo.common.realtime import RealtimeConfig
from teledemo.common.servo_emulator import run_as_hardware
from teledemo.common.subcommands import add_rig_arguments
from teledemo.schemas import EpisodeStatus, Heartbeat, RobotState, topics

LB = (1, 0x136, 1)  # EV_KEY BTN_TL down: the mapper's dead-man button on an xbox layout

CONTROL_PROCESSES = ("input", "mapper", "sim_robot")
DRIVER_MODULES = ("sim_robot", "lerobot_robot")
GOALS = {
    "event_to_mapper_command_p99_ms": 1.0,
    "robot_loop_lateness_p99_ms": 0.5,
    "robot_loop_lateness_max_ms": 2.0,
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_rig_arguments(parser, positional=True)
    parser.add_argument("--rates", default="30,200", help="robot loop rates in Hz (default 30,200)")
    parser.add_argument(
        "--seconds", type=float, default=20.0, help="recorded seconds per phase (default 20)"
    )
    parser.add_argument(
        "--event-hz", type=float, default=100.0, help="gamepad reports a second (default 100)"
    )
    parser.add_argument("--hogs", type=int, default=2, help="busy loops to run (default 2)")
    parser.add_argument(
        "--data", help="where the phases' episodes go (default: a temporary folder)"
    )


def realtime_off(launch: LaunchConfig) -> list[str]:
    """--set overrides that clear every process's `realtime:` section, and the web
    process's real-time server thread (web.server_priority)."""
    sections = [
        a
        for i, spec in enumerate(launch.processes)
        if spec.realtime.priority or spec.realtime.nice or spec.realtime.cpus
        for a in ("--set", f"processes.{i}.realtime={{}}")
    ]
    web = [
        a for spec in launch.processes if spec.module == "web"
        for a in ("--set", f"{spec.name}.server_priority=0")
    ]  # fmt: skip
    return sections + web


def start_hogs(count: int, seconds: float) -> list[subprocess.Popen]:
    """Busy loops, each ending on its own after `seconds` should the bench die first."""
    loop = f"import time\nend = time.monotonic() + {seconds}\nwhile time.monotonic() < end: pass"
    return [subprocess.Popen([sys.executable, "-c", loop]) for _ in range(count)]


def driver_realtime(launch: LaunchConfig) -> RealtimeConfig:
    """The `realtime:` section of the rig's first robot driver (sim_robot or
    lerobot_robot); its priority is what the baseline loops get."""
    for spec in launch.processes:
        if spec.module in DRIVER_MODULES:
            return spec.realtime
    return RealtimeConfig()


def start_bare_loops(rate_hz: float, priority: int, seconds: float, data: Path) -> dict:
    """The baseline: one bare loop pinned to each CPU the bench may use (a host that
    pauses one vCPU shows on that CPU's loop only); CPU number -> (process, its output)."""
    loops = {}
    for cpu in sorted(os.sched_getaffinity(0)):
        out = data / f"bare_loop_cpu{cpu}.json"
        cmd = [sys.executable, "-m", "teledemo.bench.bare_loop",
               f"{rate_hz:g}", str(priority), str(cpu), f"{seconds:g}", str(out)]  # fmt: skip
        loops[cpu] = (subprocess.Popen(cmd), out)
    return loops


def bare_loop_figures(loops: dict) -> dict:
    """Each CPU's bare loop lateness, and all of them together."""
    per_cpu = {str(cpu): json.loads(out.read_text()) for cpu, (_proc, out) in loops.items()}
    return {
        **percentiles([ns for lateness in per_cpu.values() for ns in lateness]),
        "per_cpu": {cpu: percentiles(lateness) for cpu, lateness in per_cpu.items()},
    }


def wait_status(sm: SubMaster, state: str, timeout_s: float, messages: list) -> EpisodeStatus:
    """The logger's next status in `state`; every message drained meanwhile is kept."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        sm.update(timeout=0.05)
        for item in sm.drain():
            messages.append(item)
            msg = item[2]
            if isinstance(msg, EpisodeStatus) and msg.state == state:
                return msg
    raise BenchError(f"the logger did not report {state!r} within {timeout_s:g} s", code=1)


def run_phase(args, launch: LaunchConfig, rate_hz: float, realtime: bool, data: Path) -> dict:
    """One rig, one episode, gamepad reports all through it; the figures of the phase."""
    from teledemo.processes.input_devices.gamepad import LAYOUTS, apply_deadzone, normalize

    data.mkdir(parents=True, exist_ok=True)
    fifo = data / "event0"
    sets = [a for s in args.set for a in ("--set", s)]
    cmd = [
        sys.executable, "-m", "teledemo.tools.cli", "launch", args.config, "--data", str(data),
        *sets,
        "--set", "input.device=gamepad", "--set", f"input.gamepad.path={fifo}",
        "--set", "input.gamepad.layout=xbox", "--set", "mapper.smoothing=none",
        "--set", f"sim_robot.rate_hz={rate_hz:g}",
        *([] if realtime else realtime_off(launch)),
    ]  # fmt: skip
    events = int(args.seconds * args.event_hz)
    hogs = start_hogs(args.hogs, args.seconds + 120)
    log_path = data / "launch.log"
    log = open(log_path, "w")  # noqa: SIM115 (the rig's, until it ends)
    rig = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    bus = open_bus("bench", launch)
    queued = ["input/gamepad", topics.ROBOT_COMMAND, topics.ROBOT_STATE, topics.EPISODE_STATUS,
              "heartbeat/*"]  # fmt: skip
    sm = SubMaster(bus, [], queued=queued, queue_size=1 << 17)
    messages: list = []
    deadzone = float(launch.section("input").get("gamepad", {}).get("deadzone", 0.1))
    _code, lo, hi, flip = LAYOUTS["xbox"]["lx"]
    writes: dict[float, int] = {}
    writer_rt = False
    bare: dict = {}
    label = f"bench realtime {rate_hz:g} Hz, real time {'on' if realtime else 'off'}"
    try:
        gamepad = GamepadFifo(fifo, [rig], timeout_s=90)
        deadline = time.monotonic() + 60
        while not any(isinstance(m, RobotState) for _t, _r, m in messages):
            if time.monotonic() > deadline or rig.poll() is not None:
                raise BenchError(f"the rig did not come up, see {log_path}", code=1)
            sm.update(timeout=0.1)
            messages += sm.drain()
        # After open_bus, so Zenoh's threads stay normal; the baseline loops started below
        # begin normal too and set their own scheduling.
        writer_rt = run_as_hardware(reset_on_fork=True)
        gamepad.report(LB)
        wait_for_frames(bus, list(camera_rates(launch)), [rig], timeout_s=60)
        time.sleep(0.5)  # the logger has the cameras' first frames too
        messages.clear()
        sm.update()
        sm.drain()
        client = EpisodeClient(bus)
        reply = client.request("start", task=f"bench realtime {rate_hz:g} Hz", timeout_s=10)
        if reply.result != "ok":
            raise BenchError(f"the logger refused to start: {reply.message}", code=1)
        priority = driver_realtime(launch).priority if realtime else 0
        bare = start_bare_loops(rate_hz, priority, args.seconds, data)
        rk = Ratekeeper(args.event_hz)
        bar = Progress(label, events, "reports")
        for i in range(events):
            raw = 10000 + (i % 20000)  # a stick value of its own, past the deadzone
            lx = apply_deadzone(normalize(raw, lo, hi, flip, False), deadzone)
            writes[lx] = gamepad.report((3, 0, raw))
            rk.keep_time()
            if i % 100 == 0:
                bar.update(i)  # messages wait in the queue: decoding them here at
                # HARDWARE_PRIORITY would take CPU from the rig being measured
        bar.update(events)
        bar.close()
        for cpu, (proc, _out) in bare.items():
            if proc.wait(timeout=30) != 0:
                raise BenchError(f"the baseline loop on CPU {cpu} failed (exit {proc.returncode})")
        time.sleep(0.5)  # the last commands on their way
        reply = client.request("stop", timeout_s=10)
        if reply.result != "ok":
            raise BenchError(f"the logger refused to stop: {reply.message}", code=1)
        wait_status(sm, "saved", 60, messages)
        gamepad.close()
    except NoAnswer as exc:
        raise BenchError(f"the logger did not answer ({exc}), see {log_path}", code=1) from exc
    finally:
        if writer_rt:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        for hog in hogs:
            hog.kill()
        for proc, _out in bare.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        if rig.poll() is None:
            rig.send_signal(signal.SIGINT)
        try:
            rig.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(rig.pid, signal.SIGKILL)
            rig.wait()
        log.close()
        sm.close()
        bus.close()
        for hog in hogs:
            hog.wait()
    figures = phase_figures(messages, writes, data, events, writer_rt)
    figures["bare_loop"] = bare_loop_figures(bare)
    return figures


def phase_figures(messages: list, writes: dict, data: Path, events: int, writer_rt: bool) -> dict:
    write_of_input, to_input = input_latencies(messages, writes)
    to_command, _to_bystander, to_received, applied = command_latencies(messages, write_of_input)
    gc: dict[str, dict] = {}
    for _topic, _recv, msg in messages:
        if isinstance(msg, Heartbeat) and msg.process in CONTROL_PROCESSES:
            entry = gc.setdefault(msg.process, {"collections": 0, "pause_max_ms": 0.0})
            entry["collections"] += msg.gc_collections
            entry["pause_max_ms"] = max(entry["pause_max_ms"], msg.gc_pause_max_ms)
    [episode] = sorted(data.glob("episode_*.mcap"))
    with EpisodeFile(episode) as ep:
        meta = ep.require_episode()
    sync = json.loads(meta["sync"])
    duration = float(meta["duration_s"])
    cameras = {
        topic: {
            "frames": entry["frames"],
            "rate_hz": entry["rate_hz"],
            "lost": entry["dropped"],
        }
        for topic, entry in sync.items()
        if topic != topics.ROBOT_STATE
    }
    loop = sync.get(topics.ROBOT_STATE, {}).get("loop", {})
    return {
        "episode": str(episode),
        "episode_s": duration,
        "reports_written": events,
        "writer_sched_fifo": writer_rt,
        "event_to_input_state": percentiles(to_input),
        "event_to_mapper_command": percentiles(to_command),
        "event_to_command_received_by_driver": percentiles(to_received),
        "event_to_command_applied": percentiles(applied),
        "robot_loop": loop,
        "cameras": cameras,
        "frames_lost": sum(c["lost"] for c in cameras.values()),
        "gc_in_control_processes": gc,
    }


def ratio(off: float | None, on: float | None) -> float | None:
    return off / on if off is not None and on else None


def compare(off: dict, on: dict) -> dict:
    """The figures side by side, each with its off/on ratio."""
    rows = {}
    for key in ("event_to_input_state", "event_to_mapper_command",
                "event_to_command_received_by_driver",
                "event_to_command_applied"):  # fmt: skip
        for q in ("p50_ms", "p99_ms", "max_ms"):
            a, b = off[key].get(q), on[key].get(q)
            rows[f"{key}_{q}"] = {"off": a, "on": b, "off_on": ratio(a, b)}
    for q in ("lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms", "missed_deadlines"):
        a, b = off["robot_loop"].get(q), on["robot_loop"].get(q)
        rows[f"robot_loop_{q}"] = {"off": a, "on": b, "off_on": ratio(a, b)}
    for q in ("p50_ms", "p99_ms", "max_ms"):
        a, b = off["bare_loop"].get(q), on["bare_loop"].get(q)
        rows[f"baseline_bare_loop_lateness_{q}"] = {"off": a, "on": b, "off_on": ratio(a, b)}
    for topic in sorted(set(off["cameras"]) & set(on["cameras"])):
        for q in ("rate_hz", "frames", "lost"):
            a, b = off["cameras"][topic][q], on["cameras"][topic][q]
            rows[f"{topic}_{q}"] = {"off": a, "on": b, "off_on": ratio(a, b)}
    return rows


def goals_met(on: dict) -> dict[str, bool]:
    loop = on["robot_loop"]
    return {
        "event_to_mapper_command_p99_ms": on["event_to_mapper_command"].get("p99_ms", 1e9)
        <= GOALS["event_to_mapper_command_p99_ms"],
        "robot_loop_lateness_p99_ms": loop.get("lateness_p99_ms", 1e9)
        <= GOALS["robot_loop_lateness_p99_ms"],
        "robot_loop_lateness_max_ms": loop.get("lateness_max_ms", 1e9)
        <= GOALS["robot_loop_lateness_max_ms"],
        "no_recorded_frame_lost": on["frames_lost"] == 0,
    }


def fmt(value: float | int | None) -> str:
    if value is None:
        return "-"
    return f"{value:.2f}" if isinstance(value, float) else str(value)


def run(args: argparse.Namespace) -> tuple[int, dict]:
    try:
        rates = [float(r) for r in args.rates.split(",") if r]
    except ValueError:
        raise BenchError(f"--rates {args.rates!r}: expected Hz values like 30,200") from None
    if not rates or any(not 0 < r <= 1000 for r in rates):
        raise BenchError(f"--rates {args.rates!r}: each rate must be 1 to 1000 Hz")
    if not 1 <= args.seconds <= 600 or not 1 <= args.event_hz <= 1000:
        raise BenchError("--seconds must be 1 to 600 and --event-hz 1 to 1000")
    launch = load_launch(args.config, args.set)
    root = Path(args.data or tempfile.mkdtemp(prefix="teledemo-bench-realtime-"))
    result: dict = {"goals": GOALS, "rates": {}}
    code = 0
    for rate in rates:
        phases = {}
        for realtime in (False, True):
            name = "on" if realtime else "off"
            phases[name] = run_phase(args, launch, rate, realtime, root / f"{rate:g}hz_{name}")
        met = goals_met(phases["on"])
        result["rates"][f"{rate:g}"] = {**phases, "compare": compare(phases["off"], phases["on"]),
                                        "goals_met": met}  # fmt: skip
        print(f"robot loop at {rate:g} Hz, {args.hogs} CPU hogs, two cameras recording:")
        print(f"  {'figure':<46}{'off':>10}{'on':>10}{'off/on':>8}")
        for key, row in result["rates"][f"{rate:g}"]["compare"].items():
            print(f"  {key:<46}{fmt(row['off']):>10}{fmt(row['on']):>10}{fmt(row['off_on']):>8}")
        print("  goals (real time on): " + ", ".join(
            f"{k} {'met' if v else 'NOT met'}" for k, v in met.items()))  # fmt: skip
        for name, phase in phases.items():
            per_cpu = phase["bare_loop"]["per_cpu"]
            print(f"  baseline bare loops, real time {name}, lateness p99/max: " + ", ".join(
                f"CPU {cpu} {fmt(p.get('p99_ms'))}/{fmt(p.get('max_ms'))} ms"
                for cpu, p in per_cpu.items()))  # fmt: skip
        for name, phase in phases.items():
            gc = phase["gc_in_control_processes"]
            print(f"  garbage collector, real time {name}: " + ", ".join(
                f"{p} {g['collections']} collections, longest {g['pause_max_ms']:.2f} ms"
                for p, g in sorted(gc.items())))  # fmt: skip
        if not phases["on"]["event_to_mapper_command"].get("n"):
            code = 1
    return code, result
