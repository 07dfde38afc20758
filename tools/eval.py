"""teledemo eval: a trained policy's success rate on the sim rig, over seeded trials.

It launches the policy rig (rigs/sim_policy.yaml, less its live views: web, monitor,
bridge) with the checkpoint as `policy.policy.path`, and runs each trial as one episode:
it asks the robot driver for the trial's scene (`robot/reset` with seed S, S+1, ...),
starts the episode (the policy is reset then), and stops it when the scene's success
predicate holds or at `--timeout`. `--scripted` runs the scripted operator in its trial
mode on the same seeds, on the rig the demonstrations are recorded on (launch.yaml), as
the ceiling to compare with; with no checkpoint it runs alone (`--record` then records
scripted demonstrations on those seeds).

The report: the success rate with its 95% Wilson interval, time to success p50/p90,
interventions (an operator device in the rig takes over), the policy's observation
ages, the driver's missed deadlines, one line per trial, and a contact sheet (PNG) of
each trial's last frame. `--json` prints it as one object. Without `--record`, the
trials' episodes are recorded to a temporary folder and deleted at the end.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from teledemo.common import policy_features
from teledemo.common.bus import SubMaster
from teledemo.common.config import ConfigError, load_launch
from teledemo.common.episode_client import EpisodeClient, NoAnswer
from teledemo.common.node import open_bus
from teledemo.schemas import (
    CameraFrame,
    ControlSource,
    EpisodeStatus,
    PolicyStep,
    RobotState,
    RobotStatus,
    topics,
)
from teledemo.tools.lib import eval_report
from teledemo.tools.lib.eval_report import Trial

LIVE_VIEWS = {"web", "monitor", "bridge"}
"""Processes eval leaves out of the rig: nobody watches, and their ports stay free."""
READY_TIMEOUT_S = 300.0
"""How long the rig may take to come up (the policy process imports torch and LeRobot)."""
SETTLE_S = 0.5
"""After success, how long the trial goes on, so its last frame shows the outcome."""


class EvalError(RuntimeError):
    """The rig did not come up, or stopped answering: the run ends with what it has."""


def rig_file(config: Path, out: Path) -> Path:
    """The rig file with its live views left out, written beside the report."""
    try:
        data = yaml.safe_load(config.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"{config}: {exc}") from exc
    if not isinstance(data, dict) or not isinstance(data.get("processes"), list):
        raise ConfigError(f"{config}: no processes: list")
    kept = []
    for spec in data["processes"]:
        if spec.get("module", spec.get("name")) in LIVE_VIEWS:
            data.pop(spec.get("name"), None)
        else:
            kept.append(spec)
    data["processes"] = kept
    path = out / f"rig-{config.stem}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


class TrialRig:
    """One launched rig and the bus view eval runs its trials through."""

    def __init__(self, operator: str, config: Path, sets: list[str], data: Path, out: Path):
        self.operator = operator
        self.launch = load_launch(config, sets)
        self.camera = self._first_camera()
        self.log_path = out / f"rig-{operator}.log"
        argv = [sys.executable, "-m", "teledemo.tools.cli", "launch", str(config)]
        argv += ["--data", str(data), *[a for s in sets for a in ("--set", s)]]
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(argv, stdout=self._log, stderr=subprocess.STDOUT)
        self.bus = open_bus("eval", self.launch)
        watched = [topics.ROBOT_STATUS, topics.EPISODE_STATUS, topics.CONTROL_SOURCE]
        watched += [topics.input_topic("scripted")]
        if self.camera:
            watched.append(topics.camera_topic(self.camera))
        queued = [topics.POLICY_STEP, topics.CONTROL_SOURCE, topics.ROBOT_STATE]
        self.sm = SubMaster(self.bus, watched, queued=queued + [topics.EPISODE_STATUS])
        self.episodes = EpisodeClient(self.bus)
        self.ages: dict[str, list[float]] = {}
        self.frames: list = []

    def _first_camera(self) -> str:
        """The camera of the contact sheet: the first the rig renders."""
        for spec in self.launch.processes:
            for camera in self.launch.section(spec.name).get("cameras", []) or []:
                if isinstance(camera, dict) and camera.get("name"):
                    return str(camera["name"])
        return ""

    def check_alive(self) -> None:
        if self.proc.poll() is not None:
            raise EvalError(
                f"the {self.operator} rig exited ({self.proc.returncode}): see {self.log_path}"
            )

    def pump(self, seconds: float) -> list[tuple[str, object]]:
        """Wait `seconds` for messages; the queued ones that came."""
        self.check_alive()
        self.sm.update(timeout=seconds)
        return [(topic, msg) for topic, _recv, msg in self.sm.drain()]

    def wait_ready(self) -> None:
        wanted = [topics.ROBOT_STATUS, topics.EPISODE_STATUS]
        wanted += [topics.camera_topic(self.camera)] if self.camera else []
        deadline = time.monotonic() + READY_TIMEOUT_S
        acting = False
        while time.monotonic() < deadline:
            for topic, _msg in self.pump(0.1):
                acting |= topic == topics.POLICY_STEP
            if self.operator == "scripted":
                acting = self.sm.fresh(topics.input_topic("scripted"), 1.0)
            missing = [t for t in wanted if not self.sm.fresh(t, 2.0)]
            if acting and not missing:
                return
        raise EvalError(
            f"the {self.operator} rig was not ready in {READY_TIMEOUT_S:g} s: see {self.log_path}"
        )

    def status(self) -> RobotStatus | None:
        msg = self.sm[topics.ROBOT_STATUS]
        return msg if isinstance(msg, RobotStatus) else None

    def last_frame(self):
        msg = self.sm[topics.camera_topic(self.camera)] if self.camera else None
        if not isinstance(msg, CameraFrame):
            return None
        return policy_features.jpeg_to_rgb(msg.jpeg)

    def trial(self, seed: int, timeout_s: float, task: str) -> Trial:
        """Reset to `seed`, start the episode, run to success or the timeout, stop."""
        try:
            reset = self.episodes.reset(timeout_s=10.0, seed=seed)
        except NoAnswer as exc:
            raise EvalError(f"seed {seed}: {exc}") from exc
        if not reset.ok:
            raise EvalError(f"seed {seed}: reset refused ({reset.reason}): {reset.message}")
        deadline = time.monotonic() + 10.0
        while getattr(self.status(), "scene_seed", None) != seed:
            if time.monotonic() > deadline:
                raise EvalError(f"seed {seed}: robot/status never showed the new scene")
            self.pump(0.05)
        try:
            started = self.episodes.request("start", task=task, timeout_s=10.0)
        except NoAnswer as exc:
            raise EvalError(f"seed {seed}: {exc}") from exc
        if not started.ok:
            raise EvalError(f"seed {seed}: start refused ({started.reason}): {started.message}")
        t0_ns, t0 = time.time_ns(), time.monotonic()
        self.pump(0.0)  # what came before the start is not the trial's
        trial = Trial(seed=seed, success=False, duration_s=0.0)
        sources: list[str] = []
        first_missed: int | None = None
        last_missed = 0
        settle_until = None
        while time.monotonic() - t0 < timeout_s:
            for topic, msg in self.pump(0.02):
                if isinstance(msg, ControlSource):
                    if msg.source == "human" and (not sources or sources[-1] != "human"):
                        trial.interventions += 1
                    sources.append(msg.source)
                elif isinstance(msg, PolicyStep):
                    for name, age in msg.observation_age_ms.items():
                        self.ages.setdefault(name, []).append(age)
                elif isinstance(msg, RobotState) and topic == topics.ROBOT_STATE:
                    trial.ticks += 1
                    first_missed = (
                        msg.loop_missed_deadlines if first_missed is None else first_missed
                    )
                    last_missed = msg.loop_missed_deadlines
            status = self.status()
            if not trial.success and status and status.scene_seed == seed and status.task_success:
                trial.success = True
                trial.time_to_success_s = max(0.0, (status.stamp_ns - t0_ns) / 1e9)
                settle_until = time.monotonic() + SETTLE_S
            if settle_until is not None and time.monotonic() >= settle_until:
                break
        trial.duration_s = time.monotonic() - t0
        trial.missed_deadlines = max(0, last_missed - (first_missed or 0))
        trial.human_share = sources.count("human") / len(sources) if sources else 0.0
        self.frames.append(self.last_frame())
        trial.episode = self.stop(seed, trial.success)
        return trial

    def stop(self, seed: int, success: bool) -> str:
        """Stop the episode with the trial's label; the saved file's path."""
        try:
            stopped = self.episodes.request("stop", success=success, timeout_s=10.0)
        except NoAnswer as exc:
            raise EvalError(f"seed {seed}: {exc}") from exc
        if not stopped.ok:
            raise EvalError(f"seed {seed}: stop refused ({stopped.reason}): {stopped.message}")
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            for _topic, msg in self.pump(0.05):
                if (
                    isinstance(msg, EpisodeStatus)
                    and msg.state == "saved"
                    and msg.episode_index == stopped.episode_index
                ):
                    return msg.path
        return stopped.path

    def close(self) -> None:
        """Stop the rig as Ctrl-C does (the logger last), then the session."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.sm.close()
        self.bus.close()
        self._log.close()


def run_row(
    operator: str, config: Path, sets: list[str], args: argparse.Namespace, out: Path
) -> dict:
    """All the trials of one operator on its own launch of the rig."""
    keep = out / f"episodes-{operator}" if args.record else None
    with tempfile.TemporaryDirectory(prefix="teledemo-eval-") as scratch:
        data = keep or Path(scratch)
        rig = TrialRig(operator, rig_file(config, out), sets, data, out)
        trials: list[Trial] = []
        error = ""
        try:
            print(f"{operator}: starting the rig ({rig.log_path})", file=sys.stderr)
            rig.wait_ready()
            task = rig.launch.rig.task
            for i in range(args.trials):
                trials.append(rig.trial(args.seed + i, args.timeout, task))
                print(eval_report.trial_line(i + 1, trials[-1]), file=sys.stderr)
        except EvalError as exc:
            error = str(exc)
            print(f"error: {operator}: {exc}", file=sys.stderr)
        finally:
            rig.close()
        row = eval_report.summarize(operator, trials, rig.ages if operator == "policy" else {})
        if trials:
            sheet = out / f"contact_sheet_{operator}.png"
            row["contact_sheet"] = str(eval_report.contact_sheet(rig.frames, trials, sheet))
        if not keep:
            for t in row["per_trial"]:
                t["episode"] = ""
        row["error"] = error
        return row


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "checkpoint",
        nargs="?",
        help="a LeRobot checkpoint folder (.../checkpoints/last/pretrained_model); "
        "none with --scripted runs the scripted operator alone",
    )
    parser.add_argument("--trials", type=int, default=10, help="trials (default 10)")
    parser.add_argument(
        "--seed", type=int, default=1000, help="the first trial's scene seed (default 1000)"
    )
    parser.add_argument(
        "--timeout", type=float, default=20.0, help="seconds a trial may take (default 20)"
    )
    parser.add_argument(
        "--record", action="store_true", help="keep the trials as episodes in OUT/episodes-*"
    )
    parser.add_argument(
        "--scripted",
        action="store_true",
        help="also run the scripted operator on the same seeds, as the ceiling",
    )
    parser.add_argument(
        "--config",
        default="rigs/sim_policy.yaml",
        help="the policy rig's launch file (default: %(default)s)",
    )
    parser.add_argument(
        "--scripted-config",
        default="launch.yaml",
        help="the scripted operator's rig (default: %(default)s, the demonstrations' rig)",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a key of both rigs, e.g. --set rig.prefix=teledemo/eval (repeatable)",
    )
    parser.add_argument("--out", help="report folder (default: outputs/eval/<time>)")
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object")


def run(args: argparse.Namespace) -> int:
    if not args.checkpoint and not args.scripted:
        print("error: name a checkpoint, or --scripted for the scripted operator", file=sys.stderr)
        return 2
    if args.trials < 1 or not args.timeout > 0:
        print("error: --trials and --timeout must be positive", file=sys.stderr)
        return 2
    if args.checkpoint and not (Path(args.checkpoint) / "config.json").exists():
        print(f"error: {args.checkpoint}: not a checkpoint (no config.json)", file=sys.stderr)
        return 2
    out = Path(args.out or Path("outputs/eval") / time.strftime("%Y%m%d-%H%M%S"))
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    try:
        if args.checkpoint:
            path = Path(args.checkpoint).resolve()
            sets = [*args.set, f"policy.policy.path={path}"]
            rows.append(run_row("policy", Path(args.config), sets, args, out))
            rows[-1]["checkpoint"] = str(path)
        if args.scripted:
            sets = [*args.set, "input.device=scripted", "input.scripted.trials=true"]
            rows.append(run_row("scripted", Path(args.scripted_config), sets, args, out))
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    report = {"seeds": [args.seed, args.seed + args.trials - 1], "rows": rows}
    rates = {r["operator"]: r["success_rate"] for r in rows}
    if rates.get("scripted") and rates.get("policy") is not None:
        report["policy_vs_scripted"] = rates["policy"] / rates["scripted"]
    (out / "report.json").write_text(json.dumps(report, indent=2))
    for row in rows:
        for line in eval_report.row_lines(row):
            print(line, file=sys.stderr if args.json else sys.stdout)
    if "policy_vs_scripted" in report:
        line = f"policy / scripted success rate: {report['policy_vs_scripted']:.2f}"
        print(line, file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps(report))
    return 1 if any(r["error"] for r in rows) else 0
