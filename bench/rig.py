"""teledemo bench rig: run the default rig headless and measure what matters for data.
Each episode is one `teledemo launch` of the rig with the scripted operator (about
`--episode-s` seconds), with real time as launch.yaml asks (SCHED_FIFO for the control
path; the bench reports whether the OS granted it) and two CPU hogs running through it
(`--no-hogs` for none). By turns with each episode (interleaved), the baseline: LeRobot
0.7.1's recorder (in .venv312, Python 3.12) fed the same frames at 30 fps with streaming
encoding, timed in `save_episode()` (bench/lerobot_recorder.py), under the same hogs.
Headlines:
- the wait from an episode's stop to the next start (the stop request to the logger's
  reply, both as recorded in the episode, paired by request id), our max, against the
  median wait in LeRobot's `save_episode`: the wait lerobot-record imposes between
  episodes. Goal: ratio <= 0.02;
- frames recorded / expected, the worst camera (frames captured between the episode's
  start and stop and recorded, over camera rate x episode duration). Goal: >= 0.999.
Also reported: each camera's ratio, the frames recorded per sim state, the whole
supervisor tree's CPU use (supervisor plus every process it started), stop to "saved"
(the logger's status, seen by a bystander on the bus; includes the late-frame window) and
the logger's own finalize time; and the old baseline: the first episode's frames written
the way a typical tutorial recorder does it (`bench logger`'s HDF5 recorder: one group per
frame, gzip-9 images, all at stop), with no hogs."""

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
from teledemo.bench.harness import MOTION_S, BenchError, Headline, camera_rates, interleaved
from teledemo.bench.realtime import DRIVER_MODULES, start_hogs
from teledemo.common.bus import SubMaster
from teledemo.common.config import LaunchConfig, load_launch
from teledemo.common.episode_file import EpisodeFile
from teledemo.common.node import open_bus
from teledemo.common.subcommands import add_rig_arguments
from teledemo.schemas import EpisodeStatus, Heartbeat, topics
from teledemo.schemas.recorded import image_jpeg

HOGS = 2
"""Busy loops through the episodes and the baseline's: one per core of the 2-core VM."""
LEROBOT_HINT = "LeRobot 0.7.1 is in .venv312 (Python 3.12): `make test-deps` installs it"


def add_bench_rig_arguments(rig: argparse.ArgumentParser) -> None:
    add_rig_arguments(rig, positional=True)
    rig.add_argument("--episodes", type=int, default=3, help="episodes to record (default 3)")
    rig.add_argument(
        "--episode-s", type=float, default=20.0, help="length of each episode (default 20 s)"
    )
    rig.add_argument("--data", help="where episodes go (default: a temporary folder)")
    rig.add_argument(
        "--no-baseline", action="store_true", help="skip the HDF5 tutorial-recorder baseline"
    )
    rig.add_argument(
        "--no-hogs", action="store_true", help="no CPU hogs through the episodes (default 2)"
    )
    rig.add_argument(
        "--lerobot-python",
        default=str(default_lerobot_python()),
        help="the Python with LeRobot 0.6+ for the baseline (default: .venv312/bin/python "
        "beside the checkout)",
    )


def default_lerobot_python() -> Path:
    """.venv312/bin/python beside this checkout (the venv's own path, not resolved: a
    venv's interpreter finds its packages from where it is called)."""
    return Path(__file__).resolve().parents[1] / ".venv312" / "bin" / "python"


def lerobot_version(python: str) -> str:
    """The LeRobot version `python` has; BenchError when it has none, or one without
    streaming encoding (0.6 and later)."""
    if not Path(python).exists():
        raise BenchError(f"no {python} for the LeRobot baseline; {LEROBOT_HINT}")
    probe = subprocess.run(
        [python, "-c", "import importlib.metadata as m; print(m.version('lerobot'))"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    version = probe.stdout.strip()
    if probe.returncode != 0 or not version:
        raise BenchError(f"{python} has no lerobot package; {LEROBOT_HINT}")
    if tuple(int(p) for p in version.split(".")[:2] if p.isdigit()) < (0, 6):
        raise BenchError(
            f"{python} has LeRobot {version}, without streaming encoding; {LEROBOT_HINT}"
        )
    return version


class Bystander:
    """Watches the bus from its own session: when each episode was saved (the logger's
    status), and how each process is scheduled (their heartbeats)."""

    def __init__(self, launch: LaunchConfig):
        self.bus = open_bus("bench", launch)
        self.sm = SubMaster(self.bus, [], queued=[topics.EPISODE_STATUS, "heartbeat/*"])
        self.saved: list[tuple[int, EpisodeStatus]] = []
        self.scheduling: dict[str, set[tuple[bool, str, str]]] = {}
        """Process -> every (SCHED_FIFO in force, what it runs with, what was refused)
        its heartbeats said."""
        self.running = True
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while self.running:
            self.sm.update(timeout=0.05)
            for _topic, recv_ns, msg in self.sm.drain():
                if isinstance(msg, Heartbeat):
                    self.scheduling.setdefault(msg.process, set()).add(
                        (msg.realtime, msg.scheduling, msg.scheduling_refused)
                    )
                elif isinstance(msg, EpisodeStatus) and msg.state == "saved":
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


def realtime_granted(launch: LaunchConfig, scheduling: dict[str, set]) -> dict[str, bool | None]:
    """Each process launch.yaml gives a SCHED_FIFO priority: True when every heartbeat
    it sent said SCHED_FIFO was in force, False when one did not, None when none was seen."""
    granted: dict[str, bool | None] = {}
    for spec in launch.processes:
        if spec.realtime.priority:
            seen = scheduling.get(spec.name)
            granted[spec.name] = all(rt for rt, _what, _refused in seen) if seen else None
    return granted


def robot_rate_hz(launch: LaunchConfig) -> float:
    """The rate of the rig's first robot driver (sim_robot or lerobot_robot)."""
    for spec in launch.processes:
        if spec.module in DRIVER_MODULES:
            return float(launch.section(spec.name).get("rate_hz", 30.0))
    return float("nan")


class Episodes:
    """Our side of the interleaved pairs: one `teledemo launch` of the rig for one
    episode with the scripted operator; and the baseline's: LeRobot's recorder on the
    frames of the episode just recorded."""

    def __init__(self, args: argparse.Namespace, data: Path):
        self.args, self.data = args, data
        hold = max(0.3, args.episode_s - MOTION_S)
        scripted = [
            "input.device=scripted",
            f"input.scripted.hold_s={hold}",
            "input.scripted.phase_timeout_s=8",
            *args.set,
        ]
        self.cmd = [
            sys.executable,
            "-m",
            "teledemo.tools.cli",
            "launch",
            args.config,
            "--data",
            str(data),
            "--episodes",
            "1",
            *[a for s in scripted for a in ("--set", s)],
        ]
        self.files: list[Path] = []
        self.wall_s = self.cpu_s = 0.0
        self.lerobot: list[dict] = []

    def record(self) -> float:
        """Record one episode; milliseconds from its stop request to the logger's reply
        (NaN when the episode has no such exchange)."""
        n = len(self.files)
        log_path = self.data / f"bench-launch-{n}.log"
        t0 = time.monotonic()
        with open(log_path, "w") as log:
            proc = subprocess.Popen(self.cmd, stdout=log, stderr=subprocess.STDOUT)
            _pid, status, usage = os.wait4(proc.pid, 0)
        self.wall_s += time.monotonic() - t0
        self.cpu_s += usage.ru_utime + usage.ru_stime
        if os.waitstatus_to_exitcode(status) != 0:
            raise BenchError(f"the rig failed, see {log_path}", code=1)
        new = sorted(set(self.data.glob("episode_*.mcap")) - set(self.files))
        if len(new) != 1:
            raise BenchError(f"the rig recorded {len(new)} episodes, not 1: see {log_path}", code=1)
        self.files += new
        exchange = stop_exchange(new[0])
        return (exchange[1] - exchange[0]) / 1e6 if exchange else float("nan")

    def lerobot_save(self) -> float:
        """LeRobot's recorder on the last episode's frames, in the LeRobot 0.7.1
        interpreter; milliseconds its save_episode() took."""
        n = len(self.lerobot)
        out = self.data / f"lerobot-{n}.json"
        log_path = self.data / f"lerobot-{n}.log"
        recorder = [self.args.lerobot_python, "-m", "teledemo.bench.lerobot_recorder"]
        cmd = [*recorder, str(self.files[-1]), str(self.data / f"lerobot-{n}"), str(out)]
        with open(log_path, "w") as log:
            code = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT).returncode
        if code != 0:
            raise BenchError(f"LeRobot's recorder failed (exit {code}), see {log_path}", code=1)
        self.lerobot.append(json.loads(out.read_text()))
        sys.stderr.write(
            f"bench: LeRobot save_episode {self.lerobot[-1]['save_episode_s']:.2f} s\n"
        )
        return 1000.0 * self.lerobot[-1]["save_episode_s"]


def run_rig(args: argparse.Namespace) -> tuple[int, dict]:
    launch = load_launch(args.config, args.set)
    if args.episodes < 1 or args.episode_s <= 0:
        raise BenchError("--episodes must be 1 or more and --episode-s above 0")
    lerobot = lerobot_version(args.lerobot_python)
    data = Path(args.data or tempfile.mkdtemp(prefix="teledemo-bench-"))
    data.mkdir(parents=True, exist_ok=True)
    hogs = 0 if args.no_hogs else HOGS
    episodes = Episodes(args, data)
    watcher = Bystander(launch)
    hog_procs = start_hogs(hogs, args.episodes * (2 * args.episode_s + 300))
    try:
        waits_by_turn, lerobot_ms = interleaved(
            episodes.record, episodes.lerobot_save, args.episodes
        )
    finally:
        for hog in hog_procs:
            hog.kill()
            hog.wait()
        time.sleep(0.3)
        watcher.close()
        sys.stderr.write("\n")
    cpu_s, wall = episodes.cpu_s, episodes.wall_s
    rates = camera_rates(launch)
    granted = realtime_granted(launch, watcher.scheduling)

    files = episodes.files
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
            / (rates.get(name, 30.0) * duration)
            for name, cam in cams.items()
        }
        # Against the sim states in the window: did the cameras miss any state they had?
        sim = set(t for t in stamps.get("/sim/state", []) if start <= t <= end)
        per_state = {
            name: len(sim & set(stamps[cam["topic"]])) / max(len(sim), 1)
            for name, cam in cams.items()
        }
        per_episode.append(
            {
                "path": str(path),
                "duration_s": duration,
                "frame_ratio": ratios,
                "frames_per_sim_state": per_state,
                "lerobot_baseline": episodes.lerobot[i],
            }
        )
        if i == 0 and not args.no_baseline:
            baseline_s = hdf5_baseline(frames, stamps, data / "baseline.h5")
            baseline_s_per_episode_s = baseline_s / duration

    saved_ns = {st.episode_index: recv for recv, st in watcher.saved}
    waits, saved_after, saved_unseen = stop_delays(stops, saved_ns)
    waits_unseen = len(files) - len(stops)
    finalize = [st.finalize_ms for _, st in watcher.saved]
    all_ratios = [r for ep in per_episode for r in ep["frame_ratio"].values()]
    per_state_all = [r for ep in per_episode for r in ep["frames_per_sim_state"].values()]
    lerobot_median_ms = float(np.median(lerobot_ms))
    encoder = episodes.lerobot[0]["encoder"]
    realtime_on = bool(granted) and all(granted.values())
    result = {
        "episodes": per_episode,
        "cpu_hogs": hogs,
        "realtime_granted": granted,
        "scheduling_seen": {
            p: sorted(what for _rt, what, _ref in seen)
            for p, seen in sorted(watcher.scheduling.items())
        },
        "frame_ratio_min": min(all_ratios) if all_ratios else 0.0,
        "frame_ratio_mean": float(np.mean(all_ratios)) if all_ratios else 0.0,
        "frame_ratio_min_per_camera": {
            name: min(ep["frame_ratio"][name] for ep in per_episode if name in ep["frame_ratio"])
            for name in sorted({n for ep in per_episode for n in ep["frame_ratio"]})
        },
        "frames_per_sim_state_min": min(per_state_all) if per_state_all else 0.0,
        "cpu_percent_of_one_core": 100.0 * cpu_s / wall,
        "cpu_percent_of_machine": 100.0 * cpu_s / wall / (os.cpu_count() or 1),
        "stop_to_ready_ms": waits,
        "stop_to_ready_ms_by_turn": waits_by_turn,
        "lerobot_save_episode_ms_by_turn": lerobot_ms,
        "lerobot_save_episode_ms_median": lerobot_median_ms,
        "lerobot_version": lerobot,
        "lerobot_encoder": encoder,
        "stop_to_saved_ms": saved_after,
        "episodes_without_a_stop_reply": waits_unseen,
        "stops_without_a_saved_answer_seen": saved_unseen,
        "logger_finalize_ms": finalize,
        "wall_s": wall,
        "stop_request_and_reply_ns": {str(i): list(ex) for i, ex in sorted(stops.items())},
    }
    print(f"episodes: {len(per_episode)} in {data}, {hogs} CPU hogs through them and LeRobot's")
    for ep in per_episode:
        ratios = ", ".join(f"{k} {v:.3f}" for k, v in ep["frame_ratio"].items())
        saved = ep["lerobot_baseline"]["save_episode_s"]
        print(
            f"  {Path(ep['path']).name}: {ep['duration_s']:.1f} s, frame ratio {ratios}; "
            f"LeRobot save_episode {saved:.2f} s"
        )
    verdicts = {True: "granted", False: "REFUSED", None: "not seen"}
    control = ", ".join(f"{p} {verdicts[ok]}" for p, ok in granted.items()) or "none asked"
    print(f"real time (SCHED_FIFO) for the control path: {control}")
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
    short = [s for ep in episodes.lerobot for s in ep["short_videos"]]
    print(
        f"baseline, LeRobot {lerobot} streaming ({encoder}): save_episode median "
        f"{lerobot_median_ms / 1000:.2f} s; its encoder dropped frames in {len(short)} video(s)"
    )
    if baseline_s is not None:
        result["baseline_hdf5_s"] = baseline_s
        result["baseline_hdf5_s_per_episode_s"] = baseline_s_per_episode_s
        ours = max(waits) / 1000 if waits else float("nan")
        result["stop_wait_ratio_to_baseline"] = ours / baseline_s
        print(f"old baseline (HDF5, group per frame, gzip-9, no hogs), first episode: "
              f"{baseline_s:.1f} s ({baseline_s_per_episode_s:.2f}x its duration); ours is "
              f"{result['stop_wait_ratio_to_baseline']:.5f}x that")  # fmt: skip
    cams = ", ".join(f"{r:g}" for r in sorted(set(rates.values())))
    result["headlines"] = [
        Headline(
            "wait from an episode's stop to the next start, our max",
            max(waits) if waits else None,
            lerobot_median_ms,
            f"LeRobot {lerobot}'s recorder, streaming {encoder}, fed the same frames at "
            f"30 fps: save_episode, median",
            "<= 0.02",
            "ms",
        ),
        Headline(
            f"frames recorded / expected, worst camera: {len(rates)} cameras at {cams} Hz, "
            f"robot at {robot_rate_hz(launch):g} Hz, real time "
            f"{'on' if realtime_on else 'NOT granted'}, {hogs} CPU hogs",
            result["frame_ratio_min"] if all_ratios else None,
            None,
            "",
            ">= 0.999",
        ),
    ]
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
