"""teledemo launch: the supervisor that runs every process of launch.yaml, on this machine
and, for processes that name a `machine:`, through that machine's `teledemo agent`.

Processes start in list order: local ones as `python -m teledemo.processes.<module>` with
the resolved config, remote ones by asking their agent over Zenoh. Every output line comes
back prefixed `machine/process`, and every state change (starting, running, restarting,
failed, stopped) is shown. A process that exits is restarted by its policy (always /
on-failure / never) with exponential backoff, by the supervisor of its own machine, so a
cut network does not stop it. On Ctrl-C, SIGTERM or `--duration`, processes are stopped
one by one in reverse order, wherever they run, so inputs stop first and the logger last,
closing any open episode cleanly. `--episodes N` is the logger's to carry out: it saves N
episodes and exits, and its exit (shutdown_on_exit) ends the run the same way. The
launcher's machine is the rig's reference clock: it answers the agents' clock queries
(tools/lib/clock_sync.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import secrets
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import yaml

from teledemo.common.bus import Bus, Liveliness, PubMaster, SubMaster
from teledemo.common.config import (
    NETWORK_KEYS,
    ConfigError,
    LaunchConfig,
    ProcessSpec,
    check_name,
    fill_machine_folders,
    load_launch,
    process_configs,
)
from teledemo.common.node import machine_name, open_bus
from teledemo.common.subcommands import add_rig_arguments
from teledemo.schemas import (
    AgentReply,
    EpisodeStatus,
    ProcessLaunch,
    ProcessOutput,
    ProcessStatus,
    ProcessStop,
    topics,
)
from teledemo.schemas.codec import CodecError, Message, decode, encode
from teledemo.tools.lib.clock_sync import ClockServer
from teledemo.tools.lib.rig_check import check_rig
from teledemo.tools.lib.supervise import Child, Supervisor, wants_restart

AGENT_REPLY_TIMEOUT_S = 10.0
RIVAL_WAIT_S = 1.5
"""How long a starting launcher listens for another live launcher on its prefix: right
after the session opens, its peers may not be connected yet."""
STATUS_GRACE_S = 2.0
"""After the logger exits at its episode limit, how long its last statuses may take to
arrive before the run ends with the count it has."""


def validate_sections(launch: LaunchConfig) -> None:
    """Build every process's config now, and check that they agree with each other, so a
    bad or contradictory key fails before anything starts."""
    check_rig(launch, process_configs(launch))


class LaunchRefused(RuntimeError):
    """An agent did not start a process: it refused, or it did not answer."""


@dataclasses.dataclass
class RemoteProcess:
    """A process an agent runs for us; its state comes back on agent/<machine>/status."""

    spec: ProcessSpec
    state: str = "stopped"
    pid: int = 0
    returncode: int | None = None


class Launcher:
    """Starts launch.yaml's processes in order, each on its machine, and stops them in
    reverse. Local ones run under our own Supervisor; the others under their agent's."""

    def __init__(
        self,
        launch: LaunchConfig,
        resolved: Path,
        bus: Bus,
        machine: str,
        out=None,
        launch_id: str = "",
        episodes_logger: str = "",
    ):
        self.launch = launch
        self.bus = bus
        self.machine = machine
        self.out = out or sys.stdout
        self.id = launch_id or new_launch_id(machine)
        self._out_lock = threading.Lock()
        self.stop_requested = ""
        self.saved: dict[int, str] = {}
        self.logger_saved = 0  # what the logger's own statuses count (it may be remote)
        self.episodes_logger = episodes_logger
        """The logger that ends the run at its episode limit (--episodes), by exiting."""
        self.logger_done_at = 0.0
        # Agents run their processes with their own network keys; ours hold this
        # machine's endpoints and maybe its password, which are no business of theirs.
        self.remote_config = yaml.safe_dump(
            {k: v for k, v in launch.raw.items() if k not in NETWORK_KEYS}, sort_keys=False
        )
        self.local: dict[str, Child] = {}
        self.remote: dict[str, RemoteProcess] = {}
        # Our own processes' states go out as an agent's do, so that a watcher (the
        # monitor) tells a process this launcher stopped from one that died.
        self.status_topic = topics.agent_topic(machine, "status")
        self.pm = PubMaster(bus, [self.status_topic])
        self._pub_lock = threading.Lock()
        self.sup = Supervisor(machine, bus, self._on_local_output, self._on_local_state)
        for spec in launch.processes:
            if spec.machine in ("", machine):
                self.local[spec.name] = self.sup.add(spec, resolved)
            else:
                self.remote[spec.name] = RemoteProcess(spec)
        labels = [self.label(spec) for spec in launch.processes] + ["launch"]
        self.width = max(len(f"{machine}/{label}") for label in labels)
        self._agent_tokens = Liveliness(bus, topics.alive_topic("*", topics.AGENT))
        self.clock = ClockServer(bus, machine)
        self._token = bus.session.liveliness().declare_token(
            bus.key(topics.launcher_topic(self.id))
        )
        self.sm = SubMaster(
            bus,
            [],
            queued=[topics.EPISODE_STATUS, topics.AGENT_STATUS_ALL, topics.AGENT_OUTPUT_ALL],
        )

    def label(self, spec: ProcessSpec) -> str:
        return spec.name if spec.name in self.local else f"{spec.machine}/{spec.name}"

    def say(self, name: str, line: str) -> None:
        with self._out_lock:
            self.out.write(f"{name:<{self.width}} | {line}\n")
            self.out.flush()

    def _on_local_output(self, child: Child, line: str) -> None:
        self.say(f"{self.machine}/{child.spec.name}", line)

    def _on_local_state(self, child: Child, note: str) -> None:
        msg = child.status(self.machine, note)
        with self._pub_lock:
            self.pm.send(self.status_topic, msg)
        self._state_changed(child.spec, child.state, note)

    def _state_changed(self, spec: ProcessSpec, state: str, note: str) -> None:
        """Show it; a shutdown_on_exit process that ended by itself stops the rig (the
        --episodes logger once its last statuses are in: see check_episodes_done)."""
        self.say("launch", f"{self.label(spec)} {state} {note}")
        if state == "stopped" and spec.shutdown_on_exit and not self.stop_requested:
            if spec.name == self.episodes_logger:
                self.logger_done_at = self.logger_done_at or time.monotonic()
            else:
                self.stop_requested = f"{self.label(spec)} exited"

    def saved_count(self) -> int:
        """Episodes saved this run, by the logger's statuses (it may run elsewhere)."""
        return max(len(self.saved), self.logger_saved)

    def agents(self) -> dict[str, bool]:
        """Machine -> whether its agent's token is held now."""
        return {topics.parse_alive(t)[0]: up for t, up in self._agent_tokens.alive().items()}

    def machines(self) -> list[str]:
        return sorted({p.spec.machine for p in self.remote.values()})

    def wait_for_agents(self, timeout_s: float) -> list[str]:
        """The machines whose agent did not appear within timeout_s."""
        deadline = time.monotonic() + timeout_s
        while True:
            agents = self.agents()
            missing = [m for m in self.machines() if not agents.get(m)]
            if not missing or time.monotonic() >= deadline:
                return missing
            time.sleep(0.05)

    def _ask(self, machine: str, what: str, request: Message, timeout_s: float) -> AgentReply:
        key = self.bus.key(topics.agent_topic(machine, what))
        for reply in self.bus.session.get(key, payload=encode(request), timeout=timeout_s):
            if reply.ok is None:
                continue
            try:
                answer = decode(reply.ok.payload.to_bytes())
            except CodecError as exc:  # another teledemo version on that machine
                raise LaunchRefused(f"the agent on {machine} answered in a form we cannot "
                                    f"read ({exc}): is it the same teledemo version?") from exc  # fmt: skip
            if isinstance(answer, AgentReply):
                return answer
        raise LaunchRefused(f"the agent on {machine} did not answer within {timeout_s:g} s")

    def start(self, spec: ProcessSpec) -> None:
        if spec.name in self.local:
            self.sup.start(self.local[spec.name])
            return
        remote = self.remote[spec.name]
        request = ProcessLaunch(
            process=spec.name,
            module=spec.module,
            command=list(spec.command),
            restart=spec.restart,
            shutdown_on_exit=spec.shutdown_on_exit,
            config_yaml=self.remote_config,
            launcher=self.id,
        )
        answer = self._ask(spec.machine, "launch", request, AGENT_REPLY_TIMEOUT_S)
        if not answer.ok:
            raise LaunchRefused(
                f"the agent on {spec.machine} refused {spec.name}: {answer.message}"
            )
        remote.state, remote.pid = "starting", 0  # its status message (with the pid) says so

    def poll(self, timeout_s: float = 0.1) -> None:
        self.sup.poll()
        self.sm.update(timeout=timeout_s)
        for _topic, _recv, msg in self.sm.drain():
            if isinstance(msg, ProcessOutput):
                remote = self.remote.get(msg.process)
                if remote and remote.spec.machine == msg.machine:
                    for line in msg.lines:
                        self.say(f"{msg.machine}/{msg.process}", line)
            elif isinstance(msg, ProcessStatus):
                self._on_remote_state(msg)
            elif isinstance(msg, EpisodeStatus):
                if msg.state == "saved":
                    self.saved[msg.episode_index] = msg.path
                self.logger_saved = max(self.logger_saved, msg.saved_this_run)
        for topic, up, was in self._agent_tokens.take_changes():
            machine = topics.parse_alive(topic)[0]
            if up and was is False:
                self.say("launch", f"agent on {machine} is back")
                self._relaunch(machine)
            elif not up and was:
                self.say("launch", f"agent on {machine} is gone (stopped, or unreachable)")
                for remote in self.remote.values():
                    if remote.spec.machine == machine and remote.state not in ("stopped", "failed"):
                        remote.state = "lost"  # running on there, or killed with its agent

    @staticmethod
    def _wants_relaunch(remote: RemoteProcess) -> bool:
        """Lost with its agent, or ended as its policy would restart (a stopped agent
        stops its processes with SIGTERM); not a one-shot that finished well."""
        policy = remote.spec.restart
        if remote.state == "lost":
            return policy != "never"
        if remote.state not in ("stopped", "failed"):
            return False
        return wants_restart(policy, remote.returncode)

    def _relaunch(self, machine: str) -> None:
        """An agent came back: start again what it ran for us, unless the policy is never.
        After a network cut its processes ran on, and it says so; after a restart of the
        agent or its machine they are gone, and it starts them."""
        if self.stop_requested:
            return
        for spec in self.launch.processes:
            remote = self.remote.get(spec.name)
            if remote is None or spec.machine != machine or not self._wants_relaunch(remote):
                continue
            try:
                self.start(spec)
            except LaunchRefused as exc:
                if "already running" in str(exc):
                    remote.state = "running"
                    self.say("launch", f"{self.label(spec)} ran on while its agent was away")
                else:
                    self.say("launch", f"{self.label(spec)} not relaunched: {exc}")

    def _on_remote_state(self, msg: ProcessStatus) -> None:
        remote = self.remote.get(msg.process)
        if remote is None or remote.spec.machine != msg.machine:
            return
        if (remote.state, remote.pid) == (msg.state, msg.pid):
            return  # the agent's periodic reminder: nothing new
        remote.state, remote.pid, remote.returncode = msg.state, msg.pid, msg.returncode
        self._state_changed(remote.spec, msg.state, msg.message)

    def stop_all(self, timeout_s: float) -> None:
        """Every process, in reverse order, wherever it runs."""
        self.stop_requested = self.stop_requested or "an error"
        for spec in reversed(self.launch.processes):
            if spec.name in self.local:
                self.sup.stop(self.local[spec.name], timeout_s)
                self.poll(timeout_s=0.0)
                continue
            remote = self.remote[spec.name]
            if remote.state in ("stopped", "failed") or (
                remote.state == "lost" and not self.agents().get(spec.machine)
            ):
                continue  # nothing to stop, or no agent there to ask
            try:
                answer = self._ask(
                    spec.machine, "stop", ProcessStop(process=spec.name, timeout_s=timeout_s),
                    timeout_s + 5.0,
                )  # fmt: skip
            except LaunchRefused as exc:
                self.say("launch", f"{self.label(spec)} not stopped: {exc}")
                continue
            self.poll(timeout_s=0.0)  # its last lines and its status, in order
            if not answer.ok:
                self.say("launch", f"{self.label(spec)} not stopped: {answer.message}")
            elif remote.state != "stopped":
                remote.state, remote.returncode = "stopped", answer.returncode
                self.say("launch", f"{self.label(spec)} stopped ({answer.returncode})")

    def check_episodes_done(self, wanted: int) -> None:
        """The logger exited at its limit: end the run once its count is in, or after
        STATUS_GRACE_S with the count there is."""
        if not self.logger_done_at or self.stop_requested:
            return
        count = self.saved_count()
        if count >= wanted:
            self.stop_requested = f"{count} episodes saved"
        elif time.monotonic() - self.logger_done_at > STATUS_GRACE_S:
            self.stop_requested = f"the logger exited with {count} of {wanted} episodes saved"

    def failed(self) -> list[str]:
        local = [n for n, c in self.local.items() if c.state == "failed"]
        return local + [self.label(r.spec) for r in self.remote.values() if r.state == "failed"]

    def close(self) -> None:
        self.clock.close()
        self.sm.close()
        self._agent_tokens.close()
        self._token.undeclare()
        self.sup.close()


def new_launch_id(machine: str) -> str:
    return f"{machine}-{os.getpid()}-{secrets.token_hex(3)}"


def live_launchers(bus: Bus, wait_s: float = RIVAL_WAIT_S) -> list[str]:
    """The ids of the launchers whose liveliness token is held on this bus's prefix, by
    what the tokens say (not by log text). Listened for up to wait_s, not asked once:
    right after the session opens, its peers may not be connected yet. A launcher that
    was killed takes its token with its session, so it is not counted."""
    tokens = Liveliness(bus, topics.launcher_topic("*"))
    try:
        deadline = time.monotonic() + wait_s
        while True:
            held = sorted(t.split("/", 1)[1] for t, up in tokens.alive().items() if up)
            if held or time.monotonic() >= deadline:
                return held
            time.sleep(0.05)
    finally:
        tokens.close()


def rival_message(launch: LaunchConfig, rivals: list[str]) -> str:
    """Why this launch is refused: which launcher runs the rig, and the way out."""
    prefix = launch.rig.prefix
    return (
        f"error: {launch.path}: rig {prefix!r} is already running: "
        f"{', '.join(topics.describe_launcher(r) for r in rivals)} holds it. Started here, "
        "this rig's processes would join that one's bus (two loggers would answer each "
        "episode request, and each episode would hold the other rig's messages). Stop it "
        f"first, or give this rig a prefix of its own: --set rig.prefix={prefix}-2"
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_rig_arguments(parser, positional=True)
    parser.add_argument("--data", help="folder for episodes (overrides data_dir)")
    parser.add_argument(
        "--episodes",
        type=int,
        default=0,
        help="stop after this many episodes are saved: the logger refuses more, exits, "
        "and that ends the run",
    )
    parser.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds")
    parser.add_argument(
        "--check",
        action="store_true",
        help="check the file, the overrides and every process's config (and that they fit "
        "each other: robot type, joint names, mapper mode), then exit without starting anything",
    )
    parser.add_argument(
        "--stop-timeout",
        type=float,
        default=10.0,
        help="seconds each process gets to exit on SIGTERM before it is killed",
    )
    parser.add_argument(
        "--machine",
        default=machine_name(),
        help="this machine's name: processes with this `machine:` (or none) run here "
        "(default: the hostname)",
    )
    parser.add_argument(
        "--agent-timeout",
        type=float,
        default=10.0,
        help="seconds to wait for the agents of the machines launch.yaml names",
    )


def run(args: argparse.Namespace) -> int:
    overrides = list(args.set)
    if args.data:
        overrides.append(f"data_dir={args.data}")
    logger = ""
    try:
        check_name(args.machine, "--machine")
        launch_id = new_launch_id(args.machine)
        launch = load_launch(args.config, overrides)
        if args.episodes:
            # The logger carries it out: it saves N, exits, and its exit ends the run.
            logger = next((p.name for p in launch.processes if p.module == "logger"), "")
            if not logger:
                raise ConfigError(f"{launch.path}: --episodes needs a logger process")
            overrides += [
                f"{logger}.max_episodes={args.episodes}",
                f"{logger}.exit_at_limit=true",
                f"{logger}.run={launch_id}",
            ]
            launch = load_launch(args.config, overrides)
            next(p for p in launch.processes if p.name == logger).shutdown_on_exit = True
        validate_sections(launch)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.check:
        names = ", ".join(spec.name for spec in launch.processes)
        print(f"{launch.path}: ok ({len(launch.processes)} processes: {names})")
        return 0
    # One launcher per prefix, asked before anything is made or started: a second one's
    # processes would join the first's rig.
    bus = open_bus("launch", launch)
    rivals = live_launchers(bus)
    if rivals:
        print(rival_message(launch, rivals), file=sys.stderr)
        bus.close()
        return 2
    data_dir = Path(launch.data_dir).expanduser()
    logger_here = any(
        p.module == "logger" and p.machine in ("", args.machine) for p in launch.processes
    )
    if logger_here:  # a remote logger's data_dir is a path on its own machine
        data_dir = data_dir.resolve()
        data_dir.mkdir(parents=True, exist_ok=True)
        launch.raw["data_dir"] = str(data_dir)
    for spec in launch.processes:  # what a process keeps on this machine: beside this file
        if not spec.command and spec.machine in ("", args.machine):
            launch_dir = Path(launch.path).resolve().parent
            section = fill_machine_folders(launch.raw.get(spec.name), spec.module, launch_dir)
            if section is not None:
                launch.raw[spec.name] = section
    run_dir = Path(tempfile.mkdtemp(prefix="teledemo-launch-"))
    resolved = run_dir / "launch.resolved.yaml"
    resolved.write_text(yaml.safe_dump(launch.raw, sort_keys=False))
    launcher = Launcher(
        launch, resolved, bus, args.machine, launch_id=launch_id, episodes_logger=logger
    )

    def on_signal(signum: int, _frame: object) -> None:
        if not launcher.stop_requested:
            launcher.stop_requested = signal.Signals(signum).name

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    rc = 0
    missing = launcher.wait_for_agents(args.agent_timeout) if launcher.remote else []
    if missing:
        print(
            f"error: {launch.path}: no agent answered within {args.agent_timeout:g} s on: "
            f"{', '.join(missing)} (run `teledemo agent --machine NAME` there, with the same "
            "network: and zenoh: keys"
            + (
                "; with network: local only agents on this machine can answer"
                if launch.network == "local"
                else ""
            )
            + ")",
            file=sys.stderr,
        )
        launcher.close()
        bus.close()
        shutil.rmtree(run_dir, ignore_errors=True)
        return 2
    try:
        try:
            for spec in launch.processes:
                if launcher.stop_requested:
                    break
                launcher.start(spec)
        except LaunchRefused as exc:
            print(f"error: {exc}", file=sys.stderr)
            launcher.stop_requested = "a process could not be launched"
            rc = 1
        t0 = time.monotonic()
        while not launcher.stop_requested:
            launcher.poll()
            launcher.check_episodes_done(args.episodes)
            if args.duration and time.monotonic() - t0 >= args.duration:
                launcher.stop_requested = f"{args.duration:g} s elapsed"
    finally:  # whatever went wrong here, stop the rig in order, everywhere
        launcher.stop_requested = launcher.stop_requested or "an error"
        launcher.say("launch", f"stopping ({launcher.stop_requested})")
        launcher.stop_all(args.stop_timeout)
        launcher.poll(timeout_s=0.0)
    saved = launcher.saved
    launcher.close()
    bus.close()
    shutil.rmtree(run_dir, ignore_errors=True)
    print(f"\n{len(saved)} episode(s) saved this run in {data_dir}:")
    for index in sorted(saved):
        print(f"  {saved[index]}")
    exe = sys.argv[0] if Path(sys.argv[0]).name == "teledemo" else "teledemo"
    print(f"inspect with: {exe} inspect {data_dir}")
    failed = launcher.failed()
    if failed:
        print(f"failed processes: {', '.join(failed)}", file=sys.stderr)
        return 1
    saved_count = launcher.saved_count()
    if args.episodes and saved_count < args.episodes:
        print(f"only {saved_count} of {args.episodes} episodes were saved", file=sys.stderr)
        return 1
    return rc
