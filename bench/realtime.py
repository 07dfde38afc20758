"""teledemo bench realtime: the control path under load, real-time scheduling off and on.

Each phase runs the whole rig of launch.yaml (`teledemo launch`: two cameras rendering,
the logger recording, monitor and bridge) with a gamepad on a FIFO as its input, and two
CPU hogs (busy loops the bench starts, bounded in time) on every core. The bench writes
gamepad reports at a fixed rate through one recorded episode and measures:
- device event (the FIFO write) -> the input process's state, -> the mapper's command,
  and -> that command received by the bench (a bystander on the bus): p50, p99, max;
- device event -> the command received by the driver, and applied (the first robot state
  that reports it, stamped at the tick that applied it);
- the baseline of event -> command: the same chain with no teledemo code, in the same
  phase. bench/bare_input.py reads its own FIFO, which the bench writes the same reports
  into, and publishes each report's bytes on Zenoh; bench/bare_republish.py puts each again
  on receipt, stamped. Both run at the input's and the mapper's scheduling (SCHED_FIFO 50
  and 55 with real time on), with the rig's Zenoh config and the same hogs. The bench writes
  the two FIFOs by turns, half a report period apart: ours, the bare chain, ours, ...;
- the robot loop's lateness (each tick against its absolute deadline) and its missed
  deadlines, from the episode's own sync report;
- each camera's recorded frame rate, frames recorded and frames lost (seq gaps);
- the garbage collector in the control processes: collections and the longest pause,
  from their heartbeats;
- the baseline: bare loops that do nothing but keep the robot loop's rate, scheduled as
  the robot driver is (SCHED_FIFO with real time on), beside the rig through the same
  episode (bench/bare_loop.py): one placed as the driver is (any CPU, on 2 CPUs), and one
  pinned to each CPU. Their lateness is what the machine itself allows a loop scheduled
  like the robot's. The robot loop's lateness p99.9 is taken from its states' own
  lateness (as the episode's report is), over the bare loops' window.

Headlines (real time on, --hogs CPU hogs): event -> mapper command p99 against the bare
chain's (all rates' phases together), and the robot loop's lateness p99.9 at each rate
against the bare loop placed as the driver (a pinned one waits out the driver's own tick
whenever it holds that CPU at the same priority); goal: ratio <= 2 each. `--hogs 0` gives the chain's latencies
without load (what `bench input-latency` measured before it was folded in here).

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
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from teledemo.bench.harness import (
    BenchError,
    GamepadFifo,
    Headline,
    Progress,
    camera_rates,
    command_latencies,
    input_latencies,
    percentiles,
    wait_for_frames,
)
from teledemo.common.bus import SubMaster, zenoh_config
from teledemo.common.config import LaunchConfig, load_launch
from teledemo.common.episode_client import EpisodeClient, NoAnswer
from teledemo.common.episode_file import EpisodeFile
from teledemo.common.network import meeting_candidates
from teledemo.common.node import open_bus
from teledemo.common.rate import Ratekeeper
from teledemo.common.realtime import RealtimeConfig, resolve_cpus
from teledemo.common.servo_emulator import run_as_hardware
from teledemo.common.subcommands import add_rig_arguments
from teledemo.schemas import EpisodeStatus, Heartbeat, RobotState, topics

LB = (1, 0x136, 1)  # EV_KEY BTN_TL down: the mapper's dead-man button on an xbox layout
PROBE = (3, 0, 1)  # an ABS_X report outside the measured values: the bare chain is up
BARE_INPUT = Path(__file__).with_name("bare_input.py")
BARE_REPUBLISH = Path(__file__).with_name("bare_republish.py")
HEADLINE_GOAL = "<= 2"
AS_DRIVER = "as_driver"  # the bare loop placed as the driver is: the headline's baseline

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


def process_realtime(launch: LaunchConfig, modules: tuple[str, ...]) -> RealtimeConfig:
    """The `realtime:` section of the rig's first process of one of `modules`: the robot
    driver's is what the baseline loops get, the input's and the mapper's the bare chain's."""
    for spec in launch.processes:
        if spec.module in modules:
            return spec.realtime
    return RealtimeConfig()


def bare_zenoh_configs(launch: LaunchConfig) -> list[dict[str, str]]:
    """The Zenoh configs the rig's sessions try in turn (common/bus.py: open_session), for
    the bare chain, which imports no teledemo code: each as its keys' JSON, as zenoh_config
    makes them (with the transmit queue the rig's sessions get)."""
    out = []
    for section in meeting_candidates(launch.zenoh):
        cfg = zenoh_config(section)
        out.append({key: cfg.get_json(key) for key in {*section, "transport"}})
    return out


def start_bare_chain(
    launch: LaunchConfig, realtime: bool, fifo: Path, event_key: str, republished_key: str
) -> list[subprocess.Popen]:
    """The baseline of event -> command: bench/bare_input.py reading `fifo` and publishing
    on event_key, bench/bare_republish.py putting each message again on republished_key,
    scheduled as the input and the mapper are in this phase."""
    zenoh = bare_zenoh_configs(launch)
    allowed = sorted(os.sched_getaffinity(0))
    procs = []
    for script, modules, setup in (
        (BARE_REPUBLISH, ("mapper",), {"key": event_key, "out_key": republished_key}),
        (BARE_INPUT, ("input",), {"fifo": str(fifo), "key": event_key}),
    ):
        rt = process_realtime(launch, modules) if realtime else RealtimeConfig()
        setup |= {"priority": rt.priority, "cpus": resolve_cpus(rt.cpus, allowed), "zenoh": zenoh}
        procs.append(subprocess.Popen([sys.executable, str(script), json.dumps(setup)]))
    return procs


def start_bare_loops(rate_hz: float, driver: RealtimeConfig, seconds: float, data: Path) -> dict:
    """The baseline: one bare loop pinned to each CPU the bench may use (a host that
    pauses one vCPU shows on that CPU's loop only), and one on the driver's CPUs (any, on
    2 CPUs), scheduled as the driver is: pinned loops wait whenever the driver's own tick
    holds their CPU at the same priority, that one does not. Its name ("as_driver", or
    the CPU number) -> (process, its output)."""
    cpus = resolve_cpus(driver.cpus, sorted(os.sched_getaffinity(0)))
    placements = {str(cpu): str(cpu) for cpu in sorted(os.sched_getaffinity(0))}
    placements[AS_DRIVER] = ",".join(map(str, cpus)) or "any"
    loops = {}
    for name, where in placements.items():
        out = data / f"bare_loop_{name}.json"
        cmd = [sys.executable, "-m", "teledemo.bench.bare_loop",
               f"{rate_hz:g}", str(driver.priority), where, f"{seconds:g}", str(out)]  # fmt: skip
        loops[name] = (subprocess.Popen(cmd), out)
    return loops


def p_ms(values_ns: list[int], q: float) -> float | None:
    """The q-th percentile in ms, as percentiles() takes it; None with no samples."""
    return float(np.percentile(np.asarray(values_ns, dtype=float) / 1e6, q)) if values_ns else None


def tail_percentiles(values_ns: list[int]) -> dict[str, float]:
    """percentiles() and the p99.9, where a loop's rare late ticks show."""
    out = percentiles(values_ns)
    if values_ns:
        out["p99.9_ms"] = p_ms(values_ns, 99.9)
    return out


def bare_loop_ticks(loops: dict) -> dict[str, dict]:
    """What each bare loop wrote: its ticks' lateness and its window."""
    return {name: json.loads(out.read_text()) for name, (_proc, out) in loops.items()}


def bare_loop_figures(per_cpu: dict[str, dict]) -> dict:
    """Each CPU's bare loop lateness, and all of them together."""
    return {
        **tail_percentiles([ns for ticks in per_cpu.values() for ns in ticks["lateness_ns"]]),
        "per_cpu": {cpu: percentiles(ticks["lateness_ns"]) for cpu, ticks in per_cpu.items()},
    }


def robot_lateness_in_window(messages: list, start_ns: int, end_ns: int) -> list[int]:
    """The lateness (ns) each robot state stamped in [start_ns, end_ns] carries: the robot
    loop's ticks beside the bare loops, taken as the episode's sync report takes them."""
    return [
        int(msg.loop_lateness_ms * 1e6)
        for _topic, _recv, msg in messages
        if isinstance(msg, RobotState) and start_ns <= msg.stamp_ns <= end_ns
    ]


def bare_chain_latencies(republished: list[bytes], writes: dict[int, int]) -> list[int]:
    """Nanoseconds from each report the bench wrote to the bare chain (writes: its ABS_X
    value -> when it was written) to its republished stamp, each report once."""
    seen: set[int] = set()
    out = []
    for payload in republished:
        stamp_ns = int.from_bytes(payload[:8], "little")
        _sec, _usec, _type, _code, value = struct.unpack_from("llHHi", payload, 8)
        if value in writes and value not in seen:
            seen.add(value)
            out.append(stamp_ns - writes[value])
    return out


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


def run_phase(
    args, launch: LaunchConfig, rate_hz: float, realtime: bool, data: Path
) -> tuple[dict, dict[str, list[int]]]:
    """One rig, one episode, gamepad reports all through it, the bare chain's between
    them; the figures of the phase, and the samples its headlines are taken from."""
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
    bare_keys = (f"teledemo_bench_bare/{os.getpid()}/event",  # outside the rig's prefix
                 f"teledemo_bench_bare/{os.getpid()}/republished")  # fmt: skip
    bare_chain = start_bare_chain(launch, realtime, data / "bare_event0", *bare_keys)
    bus = open_bus("bench", launch)
    republished: list[bytes] = []
    bare_sub = bus.session.declare_subscriber(
        bare_keys[1], lambda sample: republished.append(sample.payload.to_bytes())
    )
    queued = ["input/gamepad", topics.ROBOT_COMMAND, topics.ROBOT_STATE, topics.EPISODE_STATUS,
              "heartbeat/*"]  # fmt: skip
    sm = SubMaster(bus, [], queued=queued, queue_size=1 << 17)
    messages: list = []
    deadzone = float(launch.section("input").get("gamepad", {}).get("deadzone", 0.1))
    _code, lo, hi, flip = LAYOUTS["xbox"]["lx"]
    writes: dict[float, int] = {}
    bare_writes: dict[int, int] = {}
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
        bare_pad = GamepadFifo(data / "bare_event0", bare_chain, timeout_s=60)
        deadline = time.monotonic() + 30
        while not republished:
            if time.monotonic() > deadline or any(p.poll() is not None for p in bare_chain):
                raise BenchError("the bare chain (bench/bare_input.py, bare_republish.py) "
                                 "republished nothing in 30 s", code=1)  # fmt: skip
            bare_pad.report(PROBE)
            time.sleep(0.1)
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
        driver = process_realtime(launch, DRIVER_MODULES) if realtime else RealtimeConfig()
        bare = start_bare_loops(rate_hz, driver, args.seconds, data)
        # Ours and the bare chain by turns, half a report period apart, so each report of
        # one lands between two of the other's, under the same hogs and the same rig.
        rk = Ratekeeper(2 * args.event_hz)
        bar = Progress(label, events, "reports")
        for i in range(events):
            raw = 10000 + (i % 20000)  # a stick value of its own, past the deadzone
            lx = apply_deadzone(normalize(raw, lo, hi, flip, False), deadzone)
            writes[lx] = gamepad.report((3, 0, raw))
            rk.keep_time()
            bare_writes[raw] = bare_pad.report((3, 0, raw))
            rk.keep_time()
            if i % 100 == 0:
                bar.update(i)  # messages wait in the queue: decoding them here at
                # HARDWARE_PRIORITY would take CPU from the rig being measured
        bar.update(events)
        bar.close()
        for name, (proc, _out) in bare.items():
            if proc.wait(timeout=30) != 0:
                raise BenchError(f"the baseline loop {name} failed (exit {proc.returncode})")
        time.sleep(0.5)  # the last commands on their way
        reply = client.request("stop", timeout_s=10)
        if reply.result != "ok":
            raise BenchError(f"the logger refused to stop: {reply.message}", code=1)
        wait_status(sm, "saved", 60, messages)
        gamepad.close()
        bare_pad.close()
    except NoAnswer as exc:
        raise BenchError(f"the logger did not answer ({exc}), see {log_path}", code=1) from exc
    finally:
        if writer_rt:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        for hog in hogs:
            hog.kill()
        for proc in [*(p for p, _out in bare.values()), *bare_chain]:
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
        bare_sub.undeclare()
        sm.close()
        bus.close()
        for hog in hogs:
            hog.wait()
    ticks = bare_loop_ticks(bare)
    start_ns = max(t["first_tick_ns"] for t in ticks.values())
    end_ns = min(t["last_tick_ns"] for t in ticks.values())
    samples = {
        "robot_lateness_ns": robot_lateness_in_window(messages, start_ns, end_ns),
        "bare_loop_lateness_ns": ticks[AS_DRIVER]["lateness_ns"],
        "bare_chain_ns": bare_chain_latencies(republished, bare_writes),
    }
    figures, samples["command_ns"] = phase_figures(messages, writes, data, events, writer_rt)
    figures["robot_loop_beside_baseline"] = tail_percentiles(samples["robot_lateness_ns"])
    figures["bare_loop_as_driver"] = tail_percentiles(samples["bare_loop_lateness_ns"])
    figures["bare_loop"] = bare_loop_figures({k: t for k, t in ticks.items() if k != AS_DRIVER})
    figures["bare_chain_reports_written"] = len(bare_writes)
    figures["bare_chain_event_to_republished"] = percentiles(samples["bare_chain_ns"])
    return figures, samples


def phase_figures(
    messages: list, writes: dict, data: Path, events: int, writer_rt: bool
) -> tuple[dict, list[int]]:
    """The phase's figures from what the bench received and the episode's own report; and
    each event -> mapper command latency (ns), for the headline."""
    write_of_input, to_input = input_latencies(messages, writes)
    to_command, to_bystander, to_received, applied = command_latencies(messages, write_of_input)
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
        "event_to_command_at_a_bystander": percentiles(to_bystander),
        "event_to_command_received_by_driver": percentiles(to_received),
        "event_to_command_applied": percentiles(applied),
        "robot_loop": loop,
        "cameras": cameras,
        "frames_lost": sum(c["lost"] for c in cameras.values()),
        "gc_in_control_processes": gc,
    }, to_command


def ratio(off: float | None, on: float | None) -> float | None:
    return off / on if off is not None and on else None


def compare(off: dict, on: dict) -> dict:
    """The figures side by side, each with its off/on ratio."""
    rows = {}
    for key in ("event_to_input_state", "event_to_mapper_command",
                "event_to_command_at_a_bystander", "event_to_command_received_by_driver",
                "event_to_command_applied", "bare_chain_event_to_republished"):  # fmt: skip
        for q in ("p50_ms", "p99_ms", "max_ms"):
            a, b = off[key].get(q), on[key].get(q)
            rows[f"{key}_{q}"] = {"off": a, "on": b, "off_on": ratio(a, b)}
    for q in ("lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms", "missed_deadlines"):
        a, b = off["robot_loop"].get(q), on["robot_loop"].get(q)
        rows[f"robot_loop_{q}"] = {"off": a, "on": b, "off_on": ratio(a, b)}
    a, b = (p["robot_loop_beside_baseline"].get("p99.9_ms") for p in (off, on))
    rows["robot_loop_lateness_p99.9_ms"] = {"off": a, "on": b, "off_on": ratio(a, b)}
    for q in ("p50_ms", "p99_ms", "p99.9_ms", "max_ms"):
        a, b = off["bare_loop_as_driver"].get(q), on["bare_loop_as_driver"].get(q)
        rows[f"baseline_bare_loop_as_driver_lateness_{q}"] = {
            "off": a,
            "on": b,
            "off_on": ratio(a, b),
        }
    for q in ("p50_ms", "p99_ms", "p99.9_ms", "max_ms"):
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


def headlines(on_samples: dict[float, dict[str, list[int]]], hogs: int) -> list[Headline]:
    """The headlines from the real-time-on phases (rate -> its samples): event -> command
    p99 of all of them against the bare chain's, and each rate's robot loop lateness
    p99.9 against its bare loops'."""
    load = f"real time on, {hogs} CPU hogs"
    command = [ns for s in on_samples.values() for ns in s["command_ns"]]
    bare_chain = [ns for s in on_samples.values() for ns in s["bare_chain_ns"]]
    out = [
        Headline(
            f"input event -> mapper command p99 ({load})",
            p_ms(command, 99),
            p_ms(bare_chain, 99),
            "a bare reader of the same FIFO publishing on Zenoh and a bare republisher, "
            "SCHED_FIFO as input and mapper (bench/bare_input.py, bare_republish.py)",
            HEADLINE_GOAL,
            "ms",
        )
    ]
    for rate, samples in on_samples.items():
        out.append(
            Headline(
                f"robot loop lateness p99.9 at {rate:g} Hz ({load})",
                p_ms(samples["robot_lateness_ns"], 99.9),
                p_ms(samples["bare_loop_lateness_ns"], 99.9),
                f"a bare loop at {rate:g} Hz scheduled and placed as the driver "
                "(bench/bare_loop.py)",
                HEADLINE_GOAL,
                "ms",
            )
        )
    return out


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
    on_samples: dict[float, dict[str, list[int]]] = {}
    for rate in rates:
        phases = {}
        for realtime in (False, True):
            name = "on" if realtime else "off"
            phases[name], samples = run_phase(
                args, launch, rate, realtime, root / f"{rate:g}hz_{name}"
            )
            if realtime:
                on_samples[rate] = samples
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
    result["headlines"] = headlines(on_samples, args.hogs)
    return code, result
