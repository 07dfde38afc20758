"""teledemo launch: the supervisor that runs every process of launch.yaml on this machine.

Processes start in list order, each as `python -m teledemo.processes.<module>` with the
resolved config, and their output is prefixed with their name. A process that exits is
restarted by its policy (always / on-failure / never) with exponential backoff. On Ctrl-C,
SIGTERM, `--duration` or `--episodes`, processes are stopped one by one in reverse order,
so inputs stop first and the logger last, closing any open episode cleanly.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import yaml

from teledemo.common.bus import SubMaster
from teledemo.common.config import ConfigError, LaunchConfig, ProcessSpec, build, load_launch
from teledemo.common.node import open_bus
from teledemo.schemas import EpisodeStatus, topics

BACKOFF_MAX_S = 30.0
HEALTHY_AFTER_S = 10.0  # a process that ran this long starts its backoff afresh


def validate_sections(launch: LaunchConfig) -> None:
    """Build every process's config now, so a bad key fails before anything starts."""
    for i, spec in enumerate(launch.processes):
        try:
            module = importlib.import_module(f"teledemo.processes.{spec.module}")
        except ModuleNotFoundError as exc:
            if exc.name != f"teledemo.processes.{spec.module}":
                raise
            raise ConfigError(
                f"{launch.path}: processes[{i}].module: no process named {spec.module!r}"
            ) from None
        config_cls = getattr(module, "CONFIG_CLASS", None)
        if config_cls is None or not hasattr(module, "main"):
            raise ConfigError(
                f"{launch.path}: processes[{i}].module: {spec.module!r} is not a teledemo process"
            )
        build(config_cls, launch.section(spec.name), f"{launch.path}: {spec.name}")


@dataclasses.dataclass
class Child:
    spec: ProcessSpec
    proc: subprocess.Popen | None = None
    state: str = "stopped"
    started_at: float = 0.0
    restarts: int = 0
    next_start: float = 0.0
    reader: threading.Thread | None = None


class Supervisor:
    def __init__(self, launch: LaunchConfig, config_path: Path, out=sys.stdout):
        self.launch = launch
        self.config_path = config_path
        self.children = [Child(spec) for spec in launch.processes]
        self.out = out
        self._out_lock = threading.Lock()
        self.width = max(len(c.spec.name) for c in self.children)
        self.stop_requested = ""

    def say(self, name: str, line: str) -> None:
        with self._out_lock:
            self.out.write(f"{name:<{self.width}} | {line}\n")
            self.out.flush()

    def _pump(self, child: Child, proc: subprocess.Popen) -> None:
        for raw in proc.stdout:
            self.say(child.spec.name, raw.decode(errors="replace").rstrip("\n"))

    def start(self, child: Child) -> None:
        cmd = [
            sys.executable,
            "-m",
            f"teledemo.processes.{child.spec.module}",
            "--config",
            str(self.config_path),
            "--name",
            child.spec.name,
        ]
        # The child asks for SIGTERM when we die (node.start), so none outlives us.
        env = dict(os.environ, PYTHONUNBUFFERED="1", TELEDEMO_SUPERVISOR_PID=str(os.getpid()))
        if sys.stdin.isatty():  # the terminal input backend reads the operator's terminal
            env["TELEDEMO_TTY"] = os.ttyname(sys.stdin.fileno())
        child.proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            start_new_session=True,  # Ctrl-C reaches only us; we stop children in order
        )
        child.state = "running"
        child.started_at = time.monotonic()
        child.reader = threading.Thread(target=self._pump, args=(child, child.proc), daemon=True)
        child.reader.start()
        self.say("launch", f"started {child.spec.name} (pid {child.proc.pid})")

    def poll(self) -> None:
        now = time.monotonic()
        for child in self.children:
            if child.state == "waiting" and now >= child.next_start:
                self.start(child)
                continue
            if child.state != "running" or child.proc.poll() is None:
                continue
            rc = child.proc.returncode
            child.reader.join(timeout=1.0)
            policy = child.spec.restart
            restart = policy == "always" or (policy == "on-failure" and rc != 0)
            if child.spec.shutdown_on_exit and not (restart and rc != 0):
                self.say("launch", f"{child.spec.name} exited ({rc}): stopping the rig")
                child.state = "stopped"
                self.stop_requested = f"{child.spec.name} exited"
                return
            if not restart:
                child.state = "failed" if rc != 0 else "stopped"
                self.say(
                    "launch", f"{child.spec.name} exited with {rc}; policy {policy}: not restarted"
                )
                continue
            if now - child.started_at > HEALTHY_AFTER_S:
                child.restarts = 0
            delay = min(BACKOFF_MAX_S, 0.5 * 2**child.restarts)
            child.restarts += 1
            child.state = "waiting"
            child.next_start = now + delay
            self.say("launch", f"{child.spec.name} exited with {rc}; restarting in {delay:.1f} s")

    def stop_all(self, timeout_s: float) -> None:
        for child in reversed(self.children):
            proc = child.proc
            if child.state != "running" or proc is None or proc.poll() is not None:
                child.state = "stopped" if child.state != "failed" else child.state
                continue
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.say("launch", f"{child.spec.name} did not stop in {timeout_s:g} s: killed")
                proc.kill()
                proc.wait()
            if child.reader:
                child.reader.join(timeout=1.0)
            child.state = "stopped"
            self.say("launch", f"stopped {child.spec.name} ({proc.returncode})")

    def failed(self) -> list[str]:
        return [c.spec.name for c in self.children if c.state == "failed"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", nargs="?", default="launch.yaml", help="launch file")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override any setting by its dotted key, e.g. input.device=scripted (repeatable)",
    )
    parser.add_argument("--data", help="folder for episodes (overrides data_dir)")
    parser.add_argument(
        "--episodes",
        type=int,
        default=0,
        help="stop after this many episodes are saved (the logger refuses more)",
    )
    parser.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds")
    parser.add_argument(
        "--stop-timeout",
        type=float,
        default=10.0,
        help="seconds each process gets to exit on SIGTERM before it is killed",
    )


def run(args: argparse.Namespace) -> int:
    overrides = list(args.set)
    if args.data:
        overrides.append(f"data_dir={args.data}")
    try:
        launch = load_launch(args.config, overrides)
        if args.episodes:
            logger = next((p.name for p in launch.processes if p.module == "logger"), None)
            if logger is None:
                raise ConfigError(f"{launch.path}: --episodes needs a logger process")
            overrides.append(f"{logger}.max_episodes={args.episodes}")
            launch = load_launch(args.config, overrides)
        validate_sections(launch)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    data_dir = Path(launch.data_dir).expanduser().resolve()
    data_dir.mkdir(parents=True, exist_ok=True)
    launch.raw["data_dir"] = str(data_dir)
    run_dir = Path(tempfile.mkdtemp(prefix="teledemo-launch-"))
    resolved = run_dir / "launch.resolved.yaml"
    resolved.write_text(yaml.safe_dump(launch.raw, sort_keys=False))

    try:
        bus = open_bus("launch", launch)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    status_sm = SubMaster(bus, [], queued=[topics.EPISODE_STATUS])
    sup = Supervisor(launch, resolved)

    def on_signal(signum: int, _frame: object) -> None:
        if sup.stop_requested:
            return
        sup.stop_requested = signal.Signals(signum).name

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    for child in sup.children:
        sup.start(child)
    t0 = time.monotonic()
    saved: dict[int, str] = {}
    existing = set(data_dir.glob("episode_*.mcap"))
    next_scan = 0.0
    while not sup.stop_requested:
        status_sm.update(timeout=0.1)
        for _t, _r, msg in status_sm.drain():
            if isinstance(msg, EpisodeStatus) and msg.state == "saved":
                saved[msg.episode_index] = msg.path
        sup.poll()
        if args.episodes and time.monotonic() >= next_scan:
            # Status messages are best effort: the files themselves are the ground truth.
            next_scan = time.monotonic() + 1.0
            for path in set(data_dir.glob("episode_*.mcap")) - existing:
                saved.setdefault(int(path.name[8:14]), str(path))
        if args.episodes and len(saved) >= args.episodes:
            sup.stop_requested = f"{len(saved)} episodes saved"
        elif args.duration and time.monotonic() - t0 >= args.duration:
            sup.stop_requested = f"{args.duration:g} s elapsed"
    sup.say("launch", f"stopping ({sup.stop_requested})")
    sup.stop_all(args.stop_timeout)
    status_sm.update()
    for _t, _r, msg in status_sm.drain():
        if isinstance(msg, EpisodeStatus) and msg.state == "saved":
            saved[msg.episode_index] = msg.path
    status_sm.close()
    bus.close()
    shutil.rmtree(run_dir, ignore_errors=True)
    print(f"\n{len(saved)} episode(s) saved this run in {data_dir}:")
    for index in sorted(saved):
        print(f"  {saved[index]}")
    exe = sys.argv[0] if Path(sys.argv[0]).name == "teledemo" else "teledemo"
    print(f"inspect with: {exe} inspect {data_dir}")
    failed = sup.failed()
    if failed:
        print(f"failed processes: {', '.join(failed)}", file=sys.stderr)
        return 1
    if args.episodes and len(saved) < args.episodes:
        print(f"only {len(saved)} of {args.episodes} episodes were saved", file=sys.stderr)
        return 1
    return 0
