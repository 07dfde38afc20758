"""teledemo bench rig: run the default rig headless and measure what matters for data.
It launches `teledemo launch` with the scripted operator for N episodes of about
`--episode-s` seconds each, listens on the bus, then reports:
- the recorded frame ratio per camera: frames captured between the episode's start and
  stop and recorded, over camera rate x episode duration;
- the whole supervisor tree's CPU use (supervisor plus every process it started);
- the wait between episodes: from the stop request to the logger's reply (it then takes a
  start), both as recorded in the episode, paired by request id; also stop to "saved" (the
  logger's status, seen by a bystander on the bus), which includes the late-frame window,
  and the logger's own finalize time;
- a baseline in the same run: the same episode's frames written the way a typical
  tutorial recorder does it (`bench logger`'s HDF5 recorder: one group per frame, gzip-9
  images, all at stop)."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from teledemo.bench import logger as bench_logger
from teledemo.bench.harness import (
    MOTION_S,
    BenchError,
)
from teledemo.common.bus import SubMaster
from teledemo.common.config import LaunchConfig, load_launch
from teledemo.common.episode_file import EpisodeFile
from teledemo.common.node import open_bus
from teledemo.common.subcommands import add_rig_arguments
from teledemo.schemas import EpisodeStatus, topics
from teledemo.schemas.recorded import image_jpeg


def add_bench_rig_arguments(rig: argparse.ArgumentParser) -> None:
    add_rig_arguments(rig, positional=True)
    rig.add_argument("--episodes", type=int, default=3, help="episodes to record (default 3)")
    rig.add_argument(
        "--episode-s", type=float, default=20.0, help="length of each episode (default 20 s)"
    )
    rig.add_argument("--data", help="where episodes go (default: a temporary folder)")
    rig.add_argument("--no-baseline", action="store_true", help="skip the HDF5 baseline")


class Bystander:
    """Watches the logger's status on the bus from its own session: when each episode
    was saved."""

    def __init__(self, launch: LaunchConfig):
        self.bus = open_bus("bench", launch)
        self.sm = SubMaster(self.bus, [], queued=[topics.EPISODE_STATUS])
        self.saved: list[tuple[int, EpisodeStatus]] = []
        self.running = True
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while self.running:
            self.sm.update(timeout=0.05)
            for _topic, recv_ns, msg in self.sm.drain():
                if isinstance(msg, EpisodeStatus) and msg.state == "saved":
                    self.saved.append((recv_ns, msg))
                    sys.stderr.write(
                        f"\rbench: {len(self.saved)} episode(s) saved, last {msg.duration_s:.1f} s"
                    )
                    sys.stderr.flush()

    def close(self) -> None:
        self.running = False
        self.thread.join()
        self.sm.close()
        self.bus.close()


def episode_frames(path: Path) -> tuple[dict, dict[str, list[bytes]], dict[str, list[int]]]:
    """Metadata, JPEG bytes per camera topic, and capture stamps per camera topic (the
    sim state's stamps too, under /sim/state, with no bytes)."""
    frames: dict[str, list[bytes]] = {}
    stamps: dict[str, list[int]] = {}
    with EpisodeFile(path) as ep:
        meta = ep.require_episode()
        for _schema, channel, message in ep.messages([*ep.camera_topics, "/sim/state"]):
            stamps.setdefault(channel.topic, []).append(message.publish_time)
            if channel.topic in ep.camera_topics:
                frames.setdefault(channel.topic, []).append(image_jpeg(message.data))
    return meta, frames, stamps


def stop_exchange(path: Path) -> tuple[int, int] | None:
    """The stamps of the request that stopped this episode and of the logger's reply to
    it (both recorded in the episode, paired by request id), or None if it has none."""
    requests: dict[str, dict] = {}
    exchange = ["/episode/request", "/episode/reply"]
    with EpisodeFile(path) as ep:
        for _schema, channel, message in ep.messages(exchange, log_time_order=False):
            if channel.topic == "/episode/request":
                body = json.loads(message.data)
                requests[body["request_id"]] = body
            else:
                reply = json.loads(message.data)
                request = requests.get(reply["request_id"])
                stopped = reply["result"] == "ok" and reply["state"] == "idle"
                if request is not None and stopped:
                    return request["stamp_ns"], reply["stamp_ns"]
    return None


def hdf5_baseline(frames: dict[str, list[bytes]], stamps: dict[str, list[int]], out: Path) -> float:
    """Seconds the tutorial HDF5 recorder (bench_logger.tutorial_recorder) spends writing
    one episode at stop."""
    images = {t.rsplit("/", 1)[-1]: [cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR)
              for j in v] for t, v in frames.items()}  # fmt: skip
    first = sorted(frames)[0]
    return bench_logger.tutorial_recorder(out, 0, images, stamps[first])


def run_rig(args: argparse.Namespace) -> tuple[int, dict]:
    launch = load_launch(args.config, args.set)
    data = Path(args.data or tempfile.mkdtemp(prefix="teledemo-bench-"))
    data.mkdir(parents=True, exist_ok=True)
    hold = max(0.3, args.episode_s - MOTION_S)
    cmd = [
        sys.executable, "-m", "teledemo.tools.cli", "launch", args.config,
        "--data", str(data), "--episodes", str(args.episodes),
        "--set", "input.device=scripted",
        "--set", f"input.scripted.hold_s={hold}",
        "--set", "input.scripted.phase_timeout_s=8",
        *[a for s in args.set for a in ("--set", s)],
    ]  # fmt: skip
    watcher = Bystander(launch)
    t0 = time.monotonic()
    log_path = data / "bench-launch.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        _pid, status, usage = os.wait4(proc.pid, 0)
    wall = time.monotonic() - t0
    time.sleep(0.3)
    watcher.close()
    sys.stderr.write("\n")
    if os.waitstatus_to_exitcode(status) != 0:
        raise BenchError(f"the rig failed, see {log_path}", code=1)
    cpu_s = usage.ru_utime + usage.ru_stime

    camera_rates = {
        cam.get("name"): float(cam.get("rate_hz", 30.0))
        for spec in launch.processes
        if spec.module == "cameras"
        for cam in launch.section(spec.name).get("cameras", [])
    }
    files = sorted(data.glob("episode_*.mcap"))
    per_episode = []
    baseline_s = None
    stops: dict[int, tuple[int, int]] = {}  # episode index: stop request and reply stamps
    for i, path in enumerate(files):
        meta, frames, stamps = episode_frames(path)
        if exchange := stop_exchange(path):
            stops[int(meta["index"])] = exchange
        start, end = int(meta["start_time_ns"]), int(meta["end_time_ns"])
        duration = (end - start) / 1e9
        cams = json.loads(meta["cameras"])
        # Frames captured between start and stop, against what the camera's rate promises.
        ratios = {
            name: sum(start <= t <= end for t in stamps[cam["topic"]])
            / (camera_rates.get(name, 30.0) * duration)
            for name, cam in cams.items()
        }
        # Against the sim states in the window: did the cameras miss any state they had?
        sim = set(t for t in stamps.get("/sim/state", []) if start <= t <= end)
        per_state = {
            name: len(sim & set(stamps[cam["topic"]])) / max(len(sim), 1)
            for name, cam in cams.items()
        }
        per_episode.append({"path": str(path), "duration_s": duration, "frame_ratio": ratios,
                            "frames_per_sim_state": per_state})  # fmt: skip
        if i == 0 and not args.no_baseline:
            baseline_s = hdf5_baseline(frames, stamps, data / "baseline.h5")
            baseline_s_per_episode_s = baseline_s / duration

    saved_ns = {st.episode_index: recv for recv, st in watcher.saved}
    waits, saved_after, saved_unseen = stop_delays(stops, saved_ns)
    waits_unseen = len(files) - len(stops)
    finalize = [st.finalize_ms for _, st in watcher.saved]
    all_ratios = [r for ep in per_episode for r in ep["frame_ratio"].values()]
    per_state_all = [r for ep in per_episode for r in ep["frames_per_sim_state"].values()]
    result = {
        "episodes": per_episode,
        "frame_ratio_min": min(all_ratios) if all_ratios else 0.0,
        "frame_ratio_mean": float(np.mean(all_ratios)) if all_ratios else 0.0,
        "frames_per_sim_state_min": min(per_state_all) if per_state_all else 0.0,
        "cpu_percent_of_one_core": 100.0 * cpu_s / wall,
        "cpu_percent_of_machine": 100.0 * cpu_s / wall / (os.cpu_count() or 1),
        "stop_to_ready_ms": waits,
        "stop_to_saved_ms": saved_after,
        "episodes_without_a_stop_reply": waits_unseen,
        "stops_without_a_saved_answer_seen": saved_unseen,
        "logger_finalize_ms": finalize,
        "wall_s": wall,
        "stop_request_and_reply_ns": {str(i): list(ex) for i, ex in sorted(stops.items())},
    }
    print(f"episodes: {len(per_episode)} in {data}")
    for ep in per_episode:
        ratios = ", ".join(f"{k} {v:.3f}" for k, v in ep["frame_ratio"].items())
        print(f"  {Path(ep['path']).name}: {ep['duration_s']:.1f} s, frame ratio {ratios}")
    print(f"recorded frame ratio: min {result['frame_ratio_min']:.4f}, "
          f"mean {result['frame_ratio_mean']:.4f}; frames per sim state recorded: min "
          f"{result['frames_per_sim_state_min']:.4f}")  # fmt: skip
    print(f"supervisor tree CPU: {result['cpu_percent_of_one_core']:.0f}% of one core "
          f"({result['cpu_percent_of_machine']:.0f}% of the machine)")  # fmt: skip
    if waits:
        print(f"stop request -> the logger's reply, ready for the next start: "
              f"max {max(waits):.1f} ms, mean {np.mean(waits):.1f} ms")  # fmt: skip
    if saved_after:
        print(f"stop -> episode saved (includes the {launch.section('logger').get('late_window_s', 0.3)} s "
              f"late-frame window): max {max(saved_after):.1f} ms; "
              f"logger finalize max {max(finalize):.1f} ms")  # fmt: skip
    if waits_unseen:
        print(f"episodes with no stop request and reply recorded: {waits_unseen}")
    if saved_unseen:
        print(f"stops whose saved status this bystander never saw: {saved_unseen} "
              f"(a lost status message; left out above)")  # fmt: skip
    if baseline_s is not None:
        result["baseline_hdf5_s"] = baseline_s
        result["baseline_hdf5_s_per_episode_s"] = baseline_s_per_episode_s
        ours = max(waits) / 1000 if waits else float("nan")
        result["stop_wait_ratio_to_baseline"] = ours / baseline_s
        print(f"baseline (HDF5, group per frame, gzip-9), first episode: {baseline_s:.1f} s "
              f"({baseline_s_per_episode_s:.2f}x its duration); ours is "
              f"{result['stop_wait_ratio_to_baseline']:.5f}x that")  # fmt: skip
    return 0, result


def stop_delays(
    stops: dict[int, tuple[int, int]], saved_ns: dict[int, int]
) -> tuple[list[float], list[float], int]:
    """Per episode, by index: milliseconds from the stop request to the logger's reply,
    and from the stop request to the "saved" status seen on the bus; and how many
    stopped episodes had no "saved" status seen (a lost status message)."""
    ready = [(reply - request) / 1e6 for _i, (request, reply) in sorted(stops.items())]
    saved = [(saved_ns[i] - request) / 1e6 for i, (request, _) in sorted(stops.items())
             if i in saved_ns]  # fmt: skip
    return ready, saved, len(stops) - len(saved)
