"""teledemo replay: play a recorded episode's actions on the running rig's robot.

    teledemo replay EPISODE [--launch launch.yaml] [--speed F] [--set KEY=VALUE] [--json]
                    [--plot FILE]

The actions are the joint targets the driver servoed to (RobotState.joint_target, as
recorded: the same as `teledemo export lerobot --action joint-target`) and the gripper
command in force at each. On a scene that judges success (the sim) the robot is first
reset with the episode's recorded scene seed. Then the robot eases in from where it is to
the first recorded target at a bounded speed (`--ease-speed`, in the robot's joint units
per second), and each action is sent as a RobotCommand joint_target at its recorded time
divided by `--speed`. The replay stops on the e-stop (robot/estop or robot/status), on
Enter or q at a terminal, and on Ctrl-C; the driver's watchdog then holds the arm.

The report says how closely the robot followed: the joint error |replayed - recorded
joint_pos| at the same episode time, p50/p99/max per joint and over all joints, in the
robot's joint units; and, on a scene that judges success, whether the recorded success
was reproduced. The robot runs one control period or two behind the recording (a command
is applied at the driver's next tick), so the error grows with the joints' speed.

Nothing else may command the robot meanwhile: a rig whose mapper is running (it sends
commands even when its input is idle) is refused. Run the robot without input and mapper,
e.g. `teledemo launch launch.yaml --set 'processes=[{name: sim_robot}]'`.

Exit status: 0 played to the end (and the success reproduced, where the scene judges it);
1 stopped early, success not reproduced, or no rig answering; 2 a bad episode or a robot
that does not fit it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import select
import signal
import sys
import termios
import time
import tty
from pathlib import Path
from typing import Any

import numpy as np

from teledemo.common.config import ConfigError, load_launch
from teledemo.common.episode_client import EpisodeClient, NoAnswer
from teledemo.common.episode_file import EpisodeFile, EpisodeFileError
from teledemo.schemas import EStop, RobotCommand, RobotState, RobotStatus, recorded, topics

EASE_SPEED = {"rad": 0.5, "deg": 30.0, "-100..100": 30.0, "0..100": 15.0}
"""Default ease-in speed per joint unit (units/s): slow enough to watch and stop."""
SEND_PERIOD_S = 0.05
"""The longest between two commands: the last action is sent again, so the driver's
watchdog never holds during a slow replay; it holds within valid_for_s once we stop."""
COMMAND_VALID_S = 0.25
"""valid_for_s of each command (the driver caps it at its own command timeout)."""
COMMAND_TOPIC = recorded.mcap_topic(topics.ROBOT_COMMAND)


class ReplayError(Exception):
    """An episode that cannot be replayed, or a robot it does not fit; says which and why."""


@dataclasses.dataclass
class Recording:
    """What a replay needs from an episode: its actions and the motion they produced."""

    path: Path
    joint_names: list[str]
    joint_units: list[str]
    """One per joint as recorded; empty for recordings made before robots reported units."""
    times_s: np.ndarray
    """Episode time of each recorded robot state, from the first: the actions' times."""
    targets: np.ndarray
    """The joint target in force at each time (one row per time)."""
    gripper: np.ndarray
    """The gripper command in force at each time."""
    joint_pos: np.ndarray
    """The measured joint positions at each time."""
    scene_seed: int
    """-1: none recorded."""
    success: bool | None
    robot_type: str

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1])


def load_recording(path: Path) -> Recording:
    """The episode's actions and motion; a ReplayError naming the file and what is missing."""
    try:
        with EpisodeFile(path) as ep:
            meta = ep.require_episode()
            states = ep.robot_state()
            commands = ep.json_rows([COMMAND_TOPIC])[COMMAND_TOPIC]
    except EpisodeFileError as exc:
        raise ReplayError(str(exc)) from exc
    if not states:
        raise ReplayError(f"{path}: no /robot/state messages: nothing to replay")
    names = list(states[0][1].get("joint_names") or [])
    if not names:
        raise ReplayError(
            f"{path}: the robot state has no joints (a mobile base?): only arms replay"
        )
    rows = [(t, body) for t, body in states if len(body.get("joint_target") or []) == len(names)]
    if not rows:
        raise ReplayError(
            f"{path}: no joint targets in /robot/state (RobotState.joint_target): recorded "
            f"before message set 3, or by a driver that does not report them"
        )
    if any(list(body.get("joint_names") or []) != names for _, body in rows):
        raise ReplayError(f"{path}: the joint names change within the episode")
    stamps = np.array([t for t, _ in rows], dtype=np.int64)
    command_t = np.array([t for t, _ in commands], dtype=np.int64)
    command_gripper = np.array([float(body.get("gripper") or 0.0) for _, body in commands])
    if len(commands):  # the command in force at each state: the last one at or before it
        latest = np.clip(np.searchsorted(command_t, stamps, side="right") - 1, 0, None)
        gripper = command_gripper[latest]
    else:
        gripper = np.zeros(len(rows))
    success = {"true": True, "false": False}.get(meta.get("success", ""))
    try:
        seed = int(meta.get("scene_seed", "-1"))
    except ValueError:
        seed = -1
    return Recording(
        path=path,
        joint_names=names,
        joint_units=list(rows[0][1].get("joint_units") or []),
        times_s=(stamps - stamps[0]) / 1e9,
        targets=np.array([body["joint_target"] for _, body in rows], dtype=float),
        gripper=gripper,
        joint_pos=np.array([body["joint_pos"] for _, body in rows], dtype=float),
        scene_seed=seed,
        success=success,
        robot_type=meta.get("robot_type", ""),
    )


def fit_problem(rec: Recording, state: RobotState) -> str | None:
    """Why the robot of this state cannot replay the recording, or None."""
    if list(state.joint_names) != rec.joint_names:
        return (
            f"the robot's joints {list(state.joint_names)} differ from the recording's "
            f"{rec.joint_names} ({rec.path})"
        )
    units = list(state.joint_units)
    if units and rec.joint_units and units != rec.joint_units:
        return f"the robot's joint units {units} differ from the recording's {rec.joint_units}"
    return None


def ease_in_duration(start: np.ndarray, goal: np.ndarray, speed: np.ndarray | float) -> float:
    """Seconds from start to goal with no joint faster than its `speed` (units/s)."""
    return float((np.abs(goal - start) / speed).max())


def ease_in(start: np.ndarray, goal: np.ndarray, speed: np.ndarray | float, t: float) -> np.ndarray:
    """The target t seconds into a straight move from start to goal: the joint that takes
    longest moves at its `speed`, the others keep pace, so all arrive together."""
    duration = ease_in_duration(start, goal, speed)
    if duration <= 0 or t >= duration:
        return goal.copy()
    return start + (goal - start) * (t / duration)


def due_index(rec: Recording, elapsed_s: float, speed: float) -> int:
    """The last action due `elapsed_s` into the playback at `speed`."""
    return max(0, int(np.searchsorted(rec.times_s, elapsed_s * speed, side="right")) - 1)


def _stats(errors: np.ndarray) -> dict[str, float]:
    return {
        "p50": float(np.percentile(errors, 50)),
        "p99": float(np.percentile(errors, 99)),
        "max": float(errors.max()),
    }


def follow_report(
    rec: Recording, times_s: np.ndarray, joint_pos: np.ndarray, units: list[str]
) -> dict[str, Any]:
    """Joint error of the replayed positions (at episode times `times_s`) against the
    recorded ones at the same times (linear between recorded states), per joint (with
    its unit) and over all joints of each unit (an arm's gripper may have its own);
    only the replayed states within the recording's span count."""
    inside = (times_s >= 0) & (times_s <= rec.duration_s)
    times_s, joint_pos = times_s[inside], joint_pos[inside]
    if not len(times_s):
        return {"states": 0}
    expected = np.column_stack(
        [np.interp(times_s, rec.times_s, rec.joint_pos[:, j]) for j in range(len(rec.joint_names))]
    )
    errors = np.abs(joint_pos - expected)
    by_unit = {u: [j for j, unit in enumerate(units) if unit == u] for u in dict.fromkeys(units)}
    return {
        "states": int(len(times_s)),
        "per_joint": {
            name: {"unit": units[j], **_stats(errors[:, j])}
            for j, name in enumerate(rec.joint_names)
        },
        "overall": {u: _stats(errors[:, js].ravel()) for u, js in by_unit.items()},
    }


def write_plot(
    rec: Recording, times_s: np.ndarray, joint_pos: np.ndarray, units: list[str], out: Path
) -> None:
    """Recorded and replayed joint positions against episode time, one panel per joint."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(rec.joint_names)
    fig, axes = plt.subplots(n, 1, figsize=(10, 1.8 * n + 0.8), sharex=True, squeeze=False)
    for j, (ax, name) in enumerate(zip(axes[:, 0], rec.joint_names, strict=True)):
        ax.plot(rec.times_s, rec.joint_pos[:, j], label="recorded", linewidth=1.5)
        ax.plot(times_s, joint_pos[:, j], "--", label="replayed", linewidth=1.2)
        ax.set_ylabel(f"{name}\n({units[j]})", fontsize=8)
        ax.grid(alpha=0.3)
        if j == 0:
            ax.legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("episode time (s)")
    fig.suptitle(f"{rec.path.name}: recorded vs replayed joint positions", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)


class TerminalKeys:
    """Enter or q on the controlling terminal, read without waiting for a line; nothing
    when stdin is not a terminal (a test, a pipe)."""

    def __init__(self) -> None:
        self._saved: list | None = None

    def __enter__(self) -> TerminalKeys:
        if sys.stdin.isatty():
            self._saved = termios.tcgetattr(sys.stdin)
            tty.setcbreak(sys.stdin)
        return self

    def __exit__(self, *_exc: object) -> None:
        if self._saved is not None:
            termios.tcsetattr(sys.stdin, termios.TCSADRAIN, self._saved)

    def stop_pressed(self) -> bool:
        if self._saved is None:
            return False
        while select.select([sys.stdin], [], [], 0)[0]:
            key = sys.stdin.read(1)
            if key in ("\n", "\r", "q", "Q") or not key:
                return True
        return False


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("episode", help="the episode file (episode_NNNNNN.mcap)")
    parser.add_argument(
        "--launch", "--config", dest="config", default="launch.yaml",
        help="the running rig's launch file, for its bus (default: %(default)s)",
    )  # fmt: skip
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="override a launch.yaml key, e.g. --set rig.prefix=teledemo/lab (repeatable)",
    )  # fmt: skip
    parser.add_argument(
        "--speed", type=float, default=1.0, help="playback speed factor (default 1: as recorded)"
    )
    parser.add_argument(
        "--ease-speed", type=float, default=0.0,
        help="ease-in speed of every joint, in its units/s (default per unit: 0.5 rad/s, "
        "30 deg/s, 30 for -100..100, 15 for 0..100)",
    )  # fmt: skip
    parser.add_argument(
        "--settle", type=float, default=0.5,
        help="seconds to hold the first target after the ease-in (default 0.5)",
    )  # fmt: skip
    parser.add_argument(
        "--no-reset", action="store_true",
        help="do not reset the scene with the recorded seed (sim); replay on it as it is",
    )  # fmt: skip
    parser.add_argument(
        "--timeout", type=float, default=5.0,
        help="seconds to wait for the robot to answer (default 5)",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument("--plot", metavar="FILE", help="draw recorded vs replayed joints (PNG)")


class Stopped(Exception):
    """The replay was stopped before its end; the message says by what."""


class Session:
    """The replay's side of the rig: the robot's state and status, the e-stop, the
    commands anyone else sends, and ours."""

    def __init__(self, bus, keys: TerminalKeys, interrupted: list[str]):
        from teledemo.common.bus import PubMaster, SubMaster

        self.bus = bus
        self.keys = keys
        self.interrupted = interrupted
        self.sm = SubMaster(
            bus,
            [topics.ROBOT_STATE, topics.ROBOT_STATUS],
            queued=[topics.ROBOT_STATE, topics.ROBOT_ESTOP, topics.ROBOT_COMMAND],
        )
        self.pm = PubMaster(bus, [topics.ROBOT_COMMAND])
        self.states: list[RobotState] = []
        self.others: set[str] = set()
        self.estop = False
        self.recording_states = False

    @property
    def state(self) -> RobotState | None:
        msg = self.sm[topics.ROBOT_STATE]
        return msg if isinstance(msg, RobotState) else None

    @property
    def status(self) -> RobotStatus | None:
        msg = self.sm[topics.ROBOT_STATUS]
        return msg if isinstance(msg, RobotStatus) else None

    def update(self, timeout: float = 0.0) -> None:
        self.sm.update(timeout=timeout)
        for _topic, _recv, msg in self.sm.drain():
            if isinstance(msg, RobotState) and self.recording_states:
                self.states.append(msg)
            elif isinstance(msg, RobotCommand) and msg.src != self.bus.process:
                self.others.add(msg.src or "?")
            elif isinstance(msg, EStop) and msg.engaged:
                self.estop = True
        if self.status is not None and self.status.estop:
            self.estop = True

    def check(self, robot_timeout_s: float = 1.0) -> None:
        """Stopped, if anything says stop."""
        if self.estop:
            raise Stopped("e-stop")
        if self.interrupted:
            raise Stopped(self.interrupted[0])
        if self.keys.stop_pressed():
            raise Stopped("key")
        if self.others:
            raise Stopped(
                f"another sender on {topics.ROBOT_COMMAND}: {', '.join(sorted(self.others))}"
            )
        if not self.sm.fresh(topics.ROBOT_STATE, robot_timeout_s):
            raise Stopped(f"robot lost: no {topics.ROBOT_STATE} for {robot_timeout_s:g} s")

    def send(self, names: list[str], target: np.ndarray, gripper: float) -> None:
        self.pm.send(topics.ROBOT_COMMAND, RobotCommand(
            mode="joint_target", joint_names=names, joint_target=np.asarray(target, dtype=float),
            gripper=float(gripper), valid_for_s=COMMAND_VALID_S,
        ))  # fmt: skip

    def wait(self, until, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not until():
            if time.monotonic() > deadline:
                return False
            self.update(timeout=0.02)
        return True


def _reset_scene(session: Session, rec: Recording, timeout_s: float) -> dict[str, Any]:
    """Reset the sim's scene to the recorded seed and wait until the robot shows it."""
    reply = EpisodeClient(session.bus).reset(timeout_s=timeout_s, seed=rec.scene_seed)
    if not reply.ok:
        raise Stopped(f"reset refused ({reply.reason}): {reply.message}")
    after = time.time_ns()
    shown = session.wait(
        lambda: (
            session.status is not None
            and session.status.scene_seed == reply.scene_seed
            and session.state is not None
            and session.state.stamp_ns > after
        ),
        timeout_s,
    )
    if not shown:
        raise Stopped(f"the robot never showed the reset scene (seed {reply.scene_seed})")
    return {"seed": reply.scene_seed}


def replay(session: Session, rec: Recording, args: argparse.Namespace) -> dict[str, Any]:
    """Reset (sim), ease in, play; the report, with `stopped_by` saying how it ended."""
    report: dict[str, Any] = {"episode": str(rec.path), "speed": args.speed}
    key = session.bus.key(topics.ROBOT_STATE)
    # Half a second at least: a mapper's idle commands (>= 2 Hz) show up within it.
    listen_until = time.monotonic() + 0.5
    if not session.wait(lambda: session.state is not None and session.status is not None,
                        args.timeout):  # fmt: skip
        raise NoAnswer(f"no robot answered on {key} within {args.timeout:g} s: is the rig running?")
    session.wait(lambda: time.monotonic() >= listen_until, 1.0)
    state, status = session.state, session.status
    assert state is not None and status is not None
    problem = fit_problem(rec, state)
    if problem:
        raise ReplayError(problem)
    if session.others:
        raise ReplayError(
            f"{', '.join(sorted(session.others))} already sends on "
            f"{session.bus.key(topics.ROBOT_COMMAND)}: run the robot without the rig's input "
            f"and mapper to replay (e.g. --set 'processes=[{{name: sim_robot}}]')"
        )
    if status.estop:
        raise ReplayError("the e-stop is engaged: clear it to replay")
    # A robot that does not say (a driver older than joint units) is taken in its own.
    units = list(state.joint_units) or rec.joint_units or ["?"] * len(rec.joint_names)
    report["units"] = units
    judges = status.task_success is not None
    report["scene"] = {"judges_success": judges, "recorded_seed": rec.scene_seed}
    if judges and rec.scene_seed >= 0 and not args.no_reset:
        report["scene"]["reset"] = _reset_scene(session, rec, args.timeout)
    hits_before = dict(session.status.limit_hits)

    speed = np.array([args.ease_speed or EASE_SPEED.get(u, EASE_SPEED["rad"]) for u in units])
    start = session.state.joint_pos.copy()
    goal = rec.targets[0]
    ease_s = ease_in_duration(start, goal, speed)
    distance = np.abs(goal - start)
    report["ease_in"] = {
        "seconds": round(ease_s, 3), "joints": rec.joint_names, "distance": distance.tolist(),
        "speed": speed.tolist(), "slowest": int(np.argmax(distance / speed)),
    }  # fmt: skip
    t0, t0_ns, sent = time.monotonic(), time.time_ns(), 0
    try:
        _ease_in(session, rec, start, speed, ease_s + args.settle)
        t0, t0_ns = time.monotonic(), time.time_ns()
        session.recording_states = True
        sent = _play(session, rec, args.speed, t0, args.settle)
        report["stopped_by"] = "end"
    except Stopped as why:
        report["stopped_by"] = str(why)
    session.recording_states = False
    report["actions"] = {"sent": sent, "recorded": len(rec.times_s)}
    report["duration_s"] = {"recorded": round(rec.duration_s, 3),
                            "replayed": round(time.monotonic() - t0, 3)}  # fmt: skip

    states = [s for s in session.states if list(s.joint_names) == rec.joint_names]
    times = np.array([(s.stamp_ns - t0_ns) / 1e9 * args.speed for s in states])
    positions = np.array([s.joint_pos for s in states]).reshape(len(states), len(rec.joint_names))
    report["joint_error"] = follow_report(rec, times, positions, units)
    if args.plot:
        write_plot(rec, times, positions, units, Path(args.plot))
        report["plot"] = args.plot

    # The driver's verdict and counters as they are after the replay: from a status sent
    # after it (one comes within a second, and at once when the watchdog starts holding).
    ended = time.time_ns()
    session.wait(lambda: session.status is not None and session.status.stamp_ns > ended, 2.0)
    status = session.status
    if judges:
        replayed = status.task_success if status is not None else None
        reproduced = report["stopped_by"] == "end" and rec.success is not None
        report["success"] = {"recorded": rec.success, "replayed": replayed,
                             "reproduced": reproduced and replayed == rec.success}  # fmt: skip
    if status is not None:
        hits = {k: v - hits_before.get(k, 0) for k, v in status.limit_hits.items()}
        report["limit_hits"] = {k: v for k, v in hits.items() if v}
    return report


def _ease_in(
    session: Session, rec: Recording, start: np.ndarray, speed: np.ndarray, seconds: float
) -> None:
    """Move to the first recorded target at `speed`, then hold it until `seconds`."""
    began = time.monotonic()
    while (t := time.monotonic() - began) < seconds:
        session.check()
        session.send(rec.joint_names, ease_in(start, rec.targets[0], speed, t), rec.gripper[0])
        session.update(timeout=SEND_PERIOD_S / 2)


def _play(session: Session, rec: Recording, speed: float, t0: float, settle_s: float) -> int:
    """Send each action at its time from t0, then hold the last for `settle_s`; the
    number of actions sent (one the loop fell behind on is skipped, not sent late)."""
    last = len(rec.times_s) - 1
    end = t0 + rec.duration_s / speed + settle_s
    sent, index, last_send = 0, -1, 0.0
    while (now := time.monotonic()) < end:
        session.check()
        i = due_index(rec, now - t0, speed)
        if i != index or now - last_send >= SEND_PERIOD_S:
            session.send(rec.joint_names, rec.targets[i], rec.gripper[i])
            sent += i != index
            index, last_send = i, now
        next_due = t0 + rec.times_s[i + 1] / speed if i < last else end
        session.update(timeout=max(0.0, min(next_due, last_send + SEND_PERIOD_S) - now))
    return sent


def format_text(report: dict[str, Any]) -> str:
    lines = [f"replay of {report['episode']} at speed {report['speed']:g}"]
    scene = report.get("scene", {})
    if "reset" in scene:
        lines.append(f"scene reset with the recorded seed {scene['reset']['seed']}")
    elif scene.get("judges_success") and scene.get("recorded_seed", -1) < 0:
        lines.append("the episode has no scene seed: replayed on the scene as it is")
    ease = report.get("ease_in", {})
    if ease:
        far = ease["slowest"]
        unit = report["units"][far]
        lines.append(
            f"ease-in: {ease['seconds']:.2f} s ({ease['joints'][far]} the longest: "
            f"{ease['distance'][far]:.3g} {unit} at {ease['speed'][far]:g} {unit}/s)"
        )
    lines.append(
        f"{report['actions']['sent']} of {report['actions']['recorded']} actions sent, "
        f"{report['duration_s']['replayed']:.2f} s; ended by: {report['stopped_by']}"
    )
    err = report.get("joint_error", {})
    if err.get("states"):
        lines.append(f"joint error over {err['states']} robot states:")
        rows = [(name, s["unit"], s) for name, s in err["per_joint"].items()]
        rows += [("all joints", unit, s) for unit, s in err["overall"].items()]
        width = max(len(name) for name, _, _ in rows)
        for name, unit, s in rows:
            lines.append(
                f"  {name:<{width}}  p50 {s['p50']:.4f}  p99 {s['p99']:.4f}"
                f"  max {s['max']:.4f}  {unit}"
            )
    else:
        lines.append("joint error: no robot state within the replayed span")
    if report.get("limit_hits"):
        hits = ", ".join(f"{k} {v}" for k, v in sorted(report["limit_hits"].items()))
        lines.append(f"driver limits hit (the replay, and the hold after it): {hits}")
    success = report.get("success")
    if success:
        verdict = "reproduced" if success["reproduced"] else "NOT reproduced"
        lines.append(
            f"success: recorded {success['recorded']}, replayed {success['replayed']}: {verdict}"
        )
    if report.get("plot"):
        lines.append(f"plot: {report['plot']}")
    return "\n".join(lines)


def exit_status(report: dict[str, Any]) -> int:
    if report["stopped_by"] != "end":
        return 1
    success = report.get("success")
    return 1 if success is not None and not success["reproduced"] else 0


def run(args: argparse.Namespace) -> int:
    from teledemo.common.node import open_bus

    if not (math.isfinite(args.speed) and args.speed > 0):
        print(f"error: --speed must be a number > 0, not {args.speed}", file=sys.stderr)
        return 2
    if not (math.isfinite(args.ease_speed) and args.ease_speed >= 0):
        print(f"error: --ease-speed must be a number > 0, not {args.ease_speed}", file=sys.stderr)
        return 2
    try:
        rec = load_recording(Path(args.episode))
        launch = load_launch(args.config, args.set)
    except (ReplayError, ConfigError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    bus = open_bus("replay", launch)
    interrupted: list[str] = []

    def on_signal(signum: int, _frame: object) -> None:
        interrupted.append(signal.Signals(signum).name)

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with TerminalKeys() as keys:
            session = Session(bus, keys, interrupted)
            try:
                report = replay(session, rec, args)
            except ReplayError as exc:
                print(f"error: {exc}", file=sys.stderr)
                return 2
            except (NoAnswer, Stopped) as exc:
                print(f"error: {exc}", file=sys.stderr)
                return 1
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        bus.close()
    print(json.dumps(report, indent=2) if args.json else format_text(report))
    return exit_status(report)
