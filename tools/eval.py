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
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import yaml

from teledemo.common import policy_features
from teledemo.common.bus import PubMaster, SubMaster
from teledemo.common.config import ConfigError, LaunchConfig, load_launch
from teledemo.common.episode_client import EpisodeClient, NoAnswer, describe
from teledemo.common.node import open_bus
from teledemo.schemas import (
    CameraFrame,
    ControlRequest,
    ControlSource,
    EpisodeReply,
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


def answered(seed: int, ask: Callable[[], EpisodeReply]) -> EpisodeReply:
    """The reply to a request that was done; an EvalError naming the trial's seed when
    it was refused or nobody answered."""
    try:
        reply = ask()
    except NoAnswer as exc:
        raise EvalError(f"seed {seed}: {exc}") from exc
    if not reply.ok:
        raise EvalError(f"seed {seed}: {describe(reply)}")
    return reply


class Counter:
    """The growth of a counter published since its process started (missed deadlines,
    takeovers), over a trial: a process restarted mid-trial starts again from 0, and
    what it counts from then on is added."""

    def __init__(self) -> None:
        self.last: int | None = None
        self.total = 0

    def add(self, value: int) -> None:
        if self.last is not None:
            self.total += value - self.last if value >= self.last else value
        self.last = value


class TrialRig:
    """One launched rig and the bus view eval runs its trials through."""

    def __init__(
        self, operator: str, rig: Path, launch: LaunchConfig, sets: list[str], data: Path, out: Path
    ):
        self.operator = operator
        self.launch = launch
        self.camera = self._first_camera()
        self.log_path = out / f"rig-{operator}.log"
        self.bus = open_bus("eval", self.launch)
        self.pm = PubMaster(self.bus)
        watched = [topics.ROBOT_STATUS, topics.EPISODE_STATUS, topics.CONTROL_SOURCE]
        watched += [topics.input_topic("scripted")]
        if self.camera:
            watched.append(topics.camera_topic(self.camera))
        queued = [topics.POLICY_STEP, topics.CONTROL_SOURCE, topics.ROBOT_STATE]
        self.sm = SubMaster(self.bus, watched, queued=queued + [topics.EPISODE_STATUS])
        self.ages: dict[str, list[float]] = {}
        self.frames: list[np.ndarray | None] = []
        # Last: the launch, which stops (SIGTERM) if eval dies, even by SIGKILL.
        argv = [sys.executable, "-m", "teledemo.common.deathsig", sys.executable, "-m"]
        argv += ["teledemo.tools.cli", "launch", str(rig), "--data", str(data)]
        argv += [a for s in sets for a in ("--set", s)]
        env = dict(os.environ, TELEDEMO_SUPERVISOR_PID=str(os.getpid()))
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(argv, stdout=self._log, stderr=subprocess.STDOUT, env=env)
        self.episodes = EpisodeClient(self.bus)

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

    def last_frame(self) -> np.ndarray | None:
        msg = self.sm[topics.camera_topic(self.camera)] if self.camera else None
        if not isinstance(msg, CameraFrame):
            return None
        return policy_features.jpeg_to_rgb(msg.jpeg)

    def control(self, action: str) -> None:
        """Ask the mapper to pause the policy or resume it (control/request)."""
        if self.operator == "policy":
            self.pm.send(topics.CONTROL_REQUEST, ControlRequest(action=action, device="eval"))

    def trial(self, seed: int, timeout_s: float, task: str) -> Trial:
        """Reset to `seed`, start the episode, run to success or the timeout, stop. The
        policy is paused from the reset to the start, so each trial begins at the seed's
        home pose, and resumes (reset, its queue dropped) as the episode starts."""
        self.control("pause")
        answered(seed, lambda: self.episodes.reset(timeout_s=10.0, seed=seed))
        deadline = time.monotonic() + 10.0
        while getattr(self.status(), "scene_seed", None) != seed:
            if time.monotonic() > deadline:
                raise EvalError(f"seed {seed}: robot/status never showed the new scene")
            self.pump(0.05)
        answered(seed, lambda: self.episodes.request("start", task=task, timeout_s=10.0))
        self.control("resume")
        t0_ns, t0 = time.time_ns(), time.monotonic()
        self.pump(0.0)  # what came before the start is not the trial's
        trial = Trial(seed=seed, success=False, duration_s=0.0)
        sources: list[str] = []
        takeovers = Counter()
        missed = Counter()
        first_success_ns = None
        settle_until = None
        while time.monotonic() - t0 < timeout_s:
            for topic, msg in self.pump(0.02):
                if isinstance(msg, ControlSource):
                    sources.append(msg.source)
                    takeovers.add(msg.interventions)
                elif isinstance(msg, PolicyStep):
                    for name, age in msg.observation_age_ms.items():
                        self.ages.setdefault(name, []).append(age)
                elif isinstance(msg, RobotState) and topic == topics.ROBOT_STATE:
                    trial.ticks += 1
                    missed.add(msg.loop_missed_deadlines)
            status = self.status()
            ours = status is not None and status.scene_seed == seed
            if first_success_ns is None and ours and status.task_success:
                first_success_ns = status.stamp_ns
                settle_until = time.monotonic() + SETTLE_S
            if settle_until is not None and time.monotonic() >= settle_until:
                break
        status = self.status()
        # The verdict is the scene's at the end: a cube that fell out again is a failure.
        trial.success = bool(status and status.scene_seed == seed and status.task_success)
        if trial.success and first_success_ns is not None:
            trial.time_to_success_s = max(0.0, (first_success_ns - t0_ns) / 1e9)
        trial.duration_s = time.monotonic() - t0
        trial.missed_deadlines, trial.interventions = missed.total, takeovers.total
        trial.human_share = sources.count("human") / len(sources) if sources else 0.0
        frame = self.last_frame()
        trial.episode = self.stop(seed, trial.success)
        self.frames.append(frame)
        return trial

    def stop(self, seed: int, success: bool) -> str:
        """Stop the episode with the trial's label; the saved file's path ("" if the
        logger did not say it was saved)."""
        stopped = answered(
            seed, lambda: self.episodes.request("stop", success=success, timeout_s=10.0)
        )
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            for _topic, msg in self.pump(0.05):
                if (
                    isinstance(msg, EpisodeStatus)
                    and msg.state == "saved"
                    and msg.episode_index == stopped.episode_index
                ):
                    return msg.path
        print(f"warning: seed {seed}: episode {stopped.episode_index} not saved in 10 s",
              file=sys.stderr)  # fmt: skip
        return ""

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
    operator: str,
    rig: tuple[Path, LaunchConfig],
    sets: list[str],
    args: argparse.Namespace,
    out: Path,
) -> dict:
    """All the trials of one operator on its own launch of the rig."""
    keep = out / f"episodes-{operator}" if args.record else None
    trials: list[Trial] = []
    error = ""
    trial_rig = None
    with tempfile.TemporaryDirectory(prefix="teledemo-eval-") as scratch:
        print(f"{operator}: starting the rig ({out / f'rig-{operator}.log'})", file=sys.stderr)
        try:
            trial_rig = TrialRig(operator, *rig, sets, keep or Path(scratch), out)
            trial_rig.wait_ready()
            task = trial_rig.launch.rig.task
            for i in range(args.trials):
                trials.append(trial_rig.trial(args.seed + i, args.timeout, task))
                print(eval_report.trial_line(i + 1, trials[-1]), file=sys.stderr)
        except (EvalError, ConfigError) as exc:
            error = str(exc)
            print(f"error: {operator}: {exc}", file=sys.stderr)
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM: the report of the trials so far
            error = f"interrupted after {len(trials)} trials"
            print(f"{operator}: {error}", file=sys.stderr)
        finally:
            if trial_rig is not None:
                trial_rig.close()
    ages = trial_rig.ages if trial_rig is not None and operator == "policy" else {}
    row = eval_report.summarize(operator, trials, ages)
    if trials and trial_rig is not None:
        sheet = out / f"contact_sheet_{operator}.png"
        frames = trial_rig.frames[: len(trials)]
        row["contact_sheet"] = str(eval_report.contact_sheet(frames, trials, sheet))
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


def interrupt(_signum: int, _frame: object) -> None:
    raise KeyboardInterrupt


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
    plan: list[tuple[str, Path, list[str]]] = []
    if args.checkpoint:
        path = Path(args.checkpoint).resolve()
        plan.append(("policy", Path(args.config), [*args.set, f"policy.policy.path={path}"]))
    if args.scripted:
        scripted = [*args.set, "input.device=scripted", "input.scripted.trials=true"]
        plan.append(("scripted", Path(args.scripted_config), scripted))
    try:  # every rig file checked before any rig starts
        rigs = {}
        for operator, config, sets in plan:
            rig = rig_file(config, out)
            rigs[operator] = (rig, load_launch(rig, sets))
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, interrupt)  # stopped: the rig too, and the report
    rows = []
    for operator, _config, sets in plan:
        rows.append(run_row(operator, rigs[operator], sets, args, out))
        if operator == "policy":
            rows[-1]["checkpoint"] = str(Path(args.checkpoint).resolve())
        if rows[-1]["error"].startswith("interrupted"):
            break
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
