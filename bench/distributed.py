"""teledemo bench distributed: the rig's latencies across two machines, against one host.

Two "machines" are two Linux network namespaces on one machine, joined by a veth pair
(common/netns.py; needs root and iproute2), with Zenoh's default config (peer mode,
multicast scouting: `network: lan`, `allow_unauthenticated: true`, as no one else is on
the bench's own veth) and no other route. A small real rig (logger, sim_robot,
camera_front at 640x480 JPEG 30 Hz, mapper, the scripted operator; no monitor, no
Foxglove bridge, no wrist camera) records --episodes episodes in each setup, the setups
alternating --rounds times in the same command:

  one host      every process in namespace a, under `teledemo launch` there;
  two machines  sim_robot and camera_front in namespace b, run by `teledemo agent
                --machine b` there; logger, mapper and input in a, with the launcher.

The figures come from the recorded MCAP files (log_time is when the logger's Zenoh
callback received a message, publish_time its source's stamp_ns) and, for the robot,
from what sim_robot records in robot/state (when its Zenoh callback received the
command it applied):

  camera stamp -> logger      /camera/front: log_time - publish_time. A sim frame is
                              stamped with the sim state it shows, so this is sim_robot
                              -> camera (same machine in both setups), render and JPEG
                              encode, then camera -> logger (across the veth when split).
  camera listener -> logger   the same frames: logger's receive minus that of a bare
                              subscriber in the camera's namespace (this bench's
                              `listen`): what the link adds to a frame, without the
                              render queue; about 0 on one host, where both are local.
  robot state -> logger       /robot/state: one bus hop, sim_robot -> logger.
  input -> mapper command     input stamp to the stamp of the first command made from
                              it (input -> mapper, in a in both setups: a control).
  input -> robot receives it  input stamp to sim_robot receiving that command (input ->
                              mapper -> sim_robot; the second hop crosses the veth).

The namespaces share the machine's clock, so the stamps compare with no clock offset; the
two namespaces also share its cores, so this measures the network stack and
Zenoh across a link, not a wire. Run as root.

Headlines, two machines over one host (the baseline, the setups run by turns): the p99 of
input -> robot receives it (the control path, its second hop across the link) and of
robot state -> logger (one hop, across), goal <= 2 each: a rig split over a link must
keep its latency tail within twice that of one host.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from teledemo.bench.harness import (
    MOTION_S,
    BenchError,
    Headline,
    Progress,
    command_latencies,
    percentiles,
)
from teledemo.common.config import load_launch
from teledemo.common.episode_file import EpisodeFile
from teledemo.common.netns import NetnsError, NetnsPair
from teledemo.common.subcommands import add_rig_arguments

SETUPS = ("one_host", "two_machines")
MIN_RATIO_MS = 0.5  # below this one-host p50, print no ratio
SETUP_LABEL = {"one_host": "one host", "two_machines": "two machines"}
REMOTE = ("sim_robot", "camera_front")  # run on machine b when split
CAMERA = "/camera/front"
LISTENED = "listener.json"  # {camera frame stamp_ns: receive ns} from `listen`
METRICS = {
    "camera_stamp_to_logger": "camera frame stamp -> logger receive",
    "camera_listener_to_logger": "camera frame: listener by camera -> logger",
    "robot_state_to_logger": "robot state stamp -> logger receive",
    "input_to_mapper_command": "input stamp -> mapper command stamp",
    "input_to_robot_receive": "input stamp -> command received by sim_robot",
}


HEADLINES = ("input_to_robot_receive", "robot_state_to_logger")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_rig_arguments(p, positional=True)
    p.add_argument("--episodes", type=int, default=1, help="episodes per run (default 1)")
    p.add_argument(
        "--episode-s", type=float, default=20.0, help="length of each episode (default 20 s)"
    )
    p.add_argument(
        "--rounds", type=int, default=3,
        help="run both setups this many times, alternating, so that a busy spell of the "
        "machine hits both alike; samples are pooled (default 3)",
    )  # fmt: skip
    p.add_argument("--data", help="keep the episodes and logs here (default: a temporary folder)")


def launch_file(config: str, sets: list[str], episodes: int, hold_s: float, split: bool) -> dict:
    """The rig for one setup, from the repo's launch file: no wrist camera, no monitor or
    bridge, the scripted operator; sim_robot and camera_front on machine b when split."""
    launch = load_launch(config, sets)  # checks the file and applies --set
    data = launch.raw
    data.update(network="lan", allow_unauthenticated=True)
    dropped = ("camera_wrist", "monitor", "bridge")
    keep = [p for p in data["processes"] if p["name"] not in dropped]
    for p in keep:
        p.pop("machine", None)
        if split and p["name"] in REMOTE:
            p["machine"] = "b"
    data["processes"] = keep
    for unused in dropped:
        data.pop(unused, None)
    scripted = data.setdefault("input", {}).setdefault("scripted", {})
    data["input"]["device"] = "scripted"
    scripted.update(
        episodes=episodes,
        hold_s=hold_s,
        phase_timeout_s=8,
        wait_for=["robot/state", "episode/status", "camera/front"],
    )
    return data


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "teledemo.tools.cli", *args]


def _stop(proc: subprocess.Popen, sig: int, timeout: float) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def run_setup(pair: NetnsPair, setup: str, cfg: Path, data: Path, args) -> tuple[int, Path]:
    """One rig run; (launcher exit code, its log). Progress on stderr."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.setdefault("MUJOCO_GL", "egl")
    data.mkdir(parents=True, exist_ok=True)
    log_path = data / "launch.log"
    procs: list[subprocess.Popen] = []
    label = SETUP_LABEL[setup]
    try:
        side = 1 if setup == "two_machines" else 0  # where the camera runs
        with open(data / "listener.log", "w") as log:
            listener = subprocess.Popen(
                pair.cmd(side, [sys.executable, "-m", "teledemo.bench.distributed",
                                "listen", str(cfg), str(data / LISTENED)]),
                stdout=log, stderr=subprocess.STDOUT, env=env,
            )  # fmt: skip
        procs.append(listener)
        if setup == "two_machines":
            with open(data / "agent-b.log", "w") as log:
                procs.append(subprocess.Popen(
                    pair.cmd(1, cli("agent", "--machine", "b", "--config", str(cfg))),
                    stdout=log, stderr=subprocess.STDOUT, env=env,
                ))  # fmt: skip
        with open(log_path, "w") as log:
            launcher = subprocess.Popen(
                pair.cmd(0, cli("launch", str(cfg), "--data", str(data), "--machine", "a",
                                "--episodes", str(args.episodes), "--agent-timeout", "60")),
                stdout=log, stderr=subprocess.STDOUT, env=env,
            )  # fmt: skip
        procs.insert(0, launcher)
        t0 = time.monotonic()
        limit = 90 + args.episodes * (args.episode_s + 60)
        bar = Progress(f"bench distributed, {label}", args.episodes, "episodes saved")
        while launcher.poll() is None:
            elapsed = time.monotonic() - t0
            bar.update(len(list(data.glob("episode_*.mcap"))), f"{elapsed:.0f} s")
            if elapsed > limit:
                bar.close()
                sys.stderr.write(f"bench: {label}: no end after {limit:.0f} s, stopping\n")
                _stop(launcher, signal.SIGINT, 60)
                break
            time.sleep(1.0)
        rc = launcher.wait()
        bar.update(
            len(list(data.glob("episode_*.mcap"))),
            f"{time.monotonic() - t0:.0f} s, launcher exit {rc}",
        )
        bar.close()
        return rc, log_path
    finally:
        for proc in procs:
            _stop(proc, signal.SIGTERM, 30)


def _message(cls, raw: bytes):
    """A recorded JSON message back as its schema's dataclass (no checks: stamps only)."""
    body = json.loads(raw)
    return cls(**{f.name: body[f.name] for f in dataclasses.fields(cls) if f.name in body})


def episode_latencies(path: Path, listened: dict[int, int]) -> dict[str, list[int]]:
    """Nanosecond samples of every metric in one recorded episode; listened: when the
    listener by the camera received each frame, by its stamp."""
    from teledemo.schemas import RobotCommand, RobotState, topics

    out: dict[str, list[int]] = {k: [] for k in METRICS}
    commands = []  # (topic, recv_ns, msg), as command_latencies takes them
    inputs: dict[int, int] = {}
    wanted = [CAMERA, "/robot/state", "/robot/command", "/input/scripted"]
    with EpisodeFile(path) as ep:
        for _schema, channel, message in ep.messages(wanted):
            if channel.topic == CAMERA:
                out["camera_stamp_to_logger"].append(message.log_time - message.publish_time)
                if message.publish_time in listened:
                    near = listened[message.publish_time]
                    out["camera_listener_to_logger"].append(message.log_time - near)
            elif channel.topic == "/robot/state":
                out["robot_state_to_logger"].append(message.log_time - message.publish_time)
                commands.append((topics.ROBOT_STATE, message.log_time,
                                 _message(RobotState, message.data)))  # fmt: skip
            elif channel.topic == "/robot/command":
                commands.append((topics.ROBOT_COMMAND, message.log_time,
                                 _message(RobotCommand, message.data)))  # fmt: skip
            else:
                inputs[message.publish_time] = message.publish_time
    to_command, _to_logger, to_robot, _applied = command_latencies(commands, inputs)
    out["input_to_mapper_command"] = to_command
    out["input_to_robot_receive"] = to_robot
    return out


def load_listened(path: Path) -> dict[int, int]:
    try:
        return {int(k): v for k, v in json.loads(path.read_text()).items()}
    except (OSError, ValueError):
        return {}


def listen(config: str, out: Path) -> int:
    """A bare subscriber to camera/front: the receive time of every frame, by its stamp,
    written to `out` (JSON) on SIGTERM. Run next to the camera."""
    from teledemo.common.bus import SubMaster
    from teledemo.common.node import open_bus
    from teledemo.schemas import topics

    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    bus = open_bus("bench-listen", load_launch(config))
    topic = topics.camera_topic("front")
    sm = SubMaster(bus, [], queued=[topic], queue_size=65536)
    got: dict[int, int] = {}
    while not stop:
        sm.update(timeout=0.2)
        for _topic, recv_ns, msg in sm.drain():
            got.setdefault(msg.stamp_ns, recv_ns)
    sm.close()
    bus.close()
    out.write_text(json.dumps(got))
    return 0


def headlines(figures: dict[str, dict[str, dict]]) -> list[Headline]:
    """The p99 of the control path and of one crossing hop, two machines over one host."""
    return [
        Headline(
            f"{METRICS[key]}, p99",
            figures["two_machines"][key].get("p99_ms"),
            figures["one_host"][key].get("p99_ms"),
            "the same rig on one host",
            "<= 2",
            "ms",
        )
        for key in HEADLINES
    ]


def run(args: argparse.Namespace) -> tuple[int, dict]:
    if args.episodes < 1 or args.rounds < 1:
        raise BenchError("--episodes and --rounds: at least 1")
    hold = max(0.3, args.episode_s - MOTION_S)
    rigs = {s: launch_file(args.config, args.set, args.episodes, hold, s == "two_machines")
            for s in SETUPS}  # fmt: skip
    try:
        pair = NetnsPair(f"tdbench{os.getpid() % 100000}")
    except NetnsError as exc:
        raise BenchError(f"bench distributed needs two network namespaces: {exc}") from None
    samples: dict[str, dict[str, list[int]]] = {s: {k: [] for k in METRICS} for s in SETUPS}
    episodes: dict[str, list[dict]] = {s: [] for s in SETUPS}
    loads: dict[str, list[tuple[float, float]]] = {s: [] for s in SETUPS}
    failed = []
    t0 = time.monotonic()
    try:
        work = Path(args.data or tempfile.mkdtemp(prefix="teledemo-distributed-"))
        work.mkdir(parents=True, exist_ok=True)
        cfgs = {}
        for setup, rig in rigs.items():
            cfgs[setup] = work / f"{setup}.yaml"
            cfgs[setup].write_text(yaml.safe_dump(rig, sort_keys=False))
        for r in range(args.rounds):
            for setup in SETUPS:
                data = work / f"{setup}-{r}"
                load0 = os.getloadavg()[0]
                rc, log = run_setup(pair, setup, cfgs[setup], data, args)
                loads[setup].append((load0, os.getloadavg()[0]))
                files = sorted(data.glob("episode_*.mcap"))
                if rc != 0 or len(files) < args.episodes:
                    failed.append(f"{SETUP_LABEL[setup]} round {r + 1} (exit {rc}, see {log})")
                listened = load_listened(data / LISTENED)
                for path in files:
                    got = episode_latencies(path, listened)
                    for k, v in got.items():
                        samples[setup][k] += v
                    episodes[setup].append({"path": str(path),
                                            **{k: len(v) for k, v in got.items()}})  # fmt: skip
    finally:
        pair.close()
    wall = time.monotonic() - t0
    figures = {s: {k: percentiles(v) for k, v in samples[s].items()} for s in SETUPS}
    ratios = {
        k: {q: figures["two_machines"][k][q] / figures["one_host"][k][q] for q in ("p50_ms", "p99_ms")}
        for k in METRICS
        if figures["one_host"][k]["n"] and figures["two_machines"][k]["n"]
        and figures["one_host"][k]["p50_ms"] > MIN_RATIO_MS
    }  # fmt: skip
    result = {
        "episodes_per_setup": args.episodes * args.rounds,
        "episode_s": args.episode_s,
        "rounds": args.rounds,
        "wall_s": wall,
        "figures": figures,
        "ratio_two_machines_to_one_host": ratios,
        "episodes": episodes,
        "load_average_1min_before_after": loads,
        "failed": failed,
        "headlines": headlines(figures),
    }
    print(f"\n{args.episodes * args.rounds} episode(s) of about {args.episode_s:g} s per setup "
          f"({wall:.0f} s in all); data in {work}")  # fmt: skip
    head = (f"{'metric':<46} {'one host p50 / p99':>20} {'two machines p50 / p99':>24} "
            f"{'ratio':>13} {'samples':>11}")  # fmt: skip
    print(head)
    print("-" * len(head))
    for key, name in METRICS.items():
        one, two = figures["one_host"][key], figures["two_machines"][key]
        count = f"{one['n']}/{two['n']}"
        if not one["n"] or not two["n"]:
            print(f"{name:<46} {'no samples':>20} {'':>24} {'':>13} {count:>11}")
            continue
        cells = [f"{f['p50_ms']:.2f} / {f['p99_ms']:.2f} ms" for f in (one, two)]
        ratio = "n/a (~0)"  # a ratio to about nothing says nothing
        if one["p50_ms"] > MIN_RATIO_MS:
            ratio = f"{two['p50_ms'] / one['p50_ms']:.2f} / {two['p99_ms'] / one['p99_ms']:.2f}"
        print(f"{name:<46} {cells[0]:>20} {cells[1]:>24} {ratio:>13} {count:>11}")
    print("ratio: two machines / one host; samples: one host / two machines")
    print("load average (1 min) before/after each run: " + "; ".join(
        f"{SETUP_LABEL[s]} " + ", ".join(f"{a:.1f}/{b:.1f}" for a, b in loads[s]) for s in SETUPS
    ))  # fmt: skip
    if not args.data:
        # keep the logs of a failed run for a look; the episodes are not needed
        if not failed:
            shutil.rmtree(work, ignore_errors=True)
    if failed:
        print(f"error: some runs failed: {'; '.join(failed)}", file=sys.stderr)
        return 1, result
    return 0, result


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "listen":
        sys.exit(listen(sys.argv[2], Path(sys.argv[3])))
    sys.exit("usage: python -m teledemo.bench.distributed listen CONFIG OUT.json")
