"""teledemo agent: runs, on this machine, the processes that a `teledemo launch` on any
machine of the rig asks for, over the Zenoh network the rig already uses.

Start one on every machine (`teledemo agent --machine robot-pc`) with the rig prefix of
launch.yaml and that machine's `network:` and `zenoh:` keys (a rig across machines is
`network: lan`); processes there name it with `machine: robot-pc`.
The agent announces itself with a liveliness token (alive/<machine>/agent), restarts its
processes by their policy on its own (a network cut does not stop them), streams their
output and states back, and stops them when asked, or when their launcher has been gone
for --orphan-grace seconds. Every --clock-interval seconds it measures this machine's clock
offset to the launcher's machine and publishes it on clock/offset/<machine>, for the
logger to record and the monitor to show (tools/lib/clock_sync.py).

Security: it starts only teledemo's own processes (teledemo.processes.*) and the exact
commands in its --allow file. Any other request is refused and logged. Keep strangers
off the network itself with Zenoh authentication or mTLS (README: Several machines).
"""

from __future__ import annotations

import argparse
import logging
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil
import yaml
import zenoh

from teledemo.common.bus import Liveliness, PubMaster
from teledemo.common.config import (
    NETWORK_KEYS,
    ConfigError,
    ProcessSpec,
    check_name,
    fill_machine_folders,
    launch_from_dict,
    load_launch,
    process_config_class,
)
from teledemo.common.node import BusLogHandler, machine_name, open_bus
from teledemo.common.subcommands import add_rig_arguments
from teledemo.schemas import (
    AgentReply,
    ClockOffset,
    Heartbeat,
    ProcessLaunch,
    ProcessOutput,
    ProcessStatus,
    ProcessStop,
    topics,
)
from teledemo.schemas.codec import CodecError, decode, encode
from teledemo.tools.lib.clock_sync import INTERVAL_S, ClockProbe
from teledemo.tools.lib.supervise import Child, Supervisor

log = logging.getLogger("agent")
STATE_REMINDER_S = 2.0
TWIN_WAIT_S = 1.5  # how long a starting agent listens for another of its machine name
STOP_TIMEOUT_RANGE_S = (0.1, 60.0)  # a request cannot hold the agent's loop for longer


def load_allow_list(path: str | None) -> list[list[str]]:
    """The commands this agent may run besides teledemo's processes: a YAML file with
    `commands:`, a list of argv lists, matched exactly."""
    if not path:
        return []
    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    commands = data.get("commands", []) if isinstance(data, dict) else None
    if not isinstance(commands, list) or not all(
        isinstance(c, list) and c and all(isinstance(a, str) for a in c) for c in commands
    ):
        raise ConfigError(f"{path}: commands: expected a list of argv lists of strings")
    return commands


class Agent:
    """Answers launch and stop queries and supervises what it started."""

    def __init__(
        self,
        bus,
        machine: str,
        allow: list[list[str]],
        orphan_grace_s: float,
        network: dict | None = None,
        clock_interval_s: float = INTERVAL_S,
        launch_dir: Path | None = None,
    ):
        self.bus = bus
        self.machine = machine
        self.allow = allow
        # Its processes join the rig as the agent did: the launcher's network keys hold
        # the endpoints, credentials and certificate paths of the launcher's machine.
        self.network = network
        self.orphan_grace_s = orphan_grace_s
        self.run_dir = Path(tempfile.mkdtemp(prefix=f"teledemo-agent-{machine}-"))
        self.launch_dir = launch_dir
        """Where a process run here keeps what it keeps on its machine (a web process's
        certificate and token) when the launcher did not say (the launcher's folder is a
        path on its own machine): beside the agent's launch file, so that it outlives this
        agent's run dir."""
        self._pub_lock = threading.Lock()
        self.status_topic = topics.agent_topic(machine, "status")
        self.output_topic = topics.agent_topic(machine, "output")
        self.clock_topic = topics.clock_offset_topic(machine)
        self.pm = PubMaster(bus, [self.status_topic, self.output_topic, self.clock_topic])
        self.sup = Supervisor(machine, bus, self._on_output, self._on_state)
        self.launch_q = bus.session.declare_queryable(
            bus.key(topics.agent_topic(machine, "launch"))
        )
        self.stop_q = bus.session.declare_queryable(bus.key(topics.agent_topic(machine, "stop")))
        self._launchers = Liveliness(bus, topics.launcher_topic("*"))
        self._launcher_gone: dict[str, float] = {}
        """Launchers whose token went away, and when: their processes are orphans."""
        self._next_reminder = 0.0
        self._next_heartbeat = 0.0
        self._stand_ins: dict[str, tuple[zenoh.LivelinessToken, psutil.Process]] = {}
        self.token = bus.session.liveliness().declare_token(
            bus.key(topics.alive_topic(machine, topics.AGENT))
        )
        self.clock: ClockProbe | None = None
        if clock_interval_s > 0:
            self.clock = ClockProbe(bus, machine, self._publish_clock, clock_interval_s)
            self.clock.start()

    def _publish_clock(self, offset: ClockOffset) -> None:
        with self._pub_lock:
            self.pm.send(self.clock_topic, offset)

    def _on_output(self, child: Child, line: str) -> None:
        print(f"{child.spec.name} | {line}", flush=True)
        msg = ProcessOutput(machine=self.machine, process=child.spec.name, lines=[line])
        with self._pub_lock:
            self.pm.send(self.output_topic, msg)

    def _on_state(self, child: Child, note: str) -> None:
        log.info("%s %s %s", child.spec.name, child.state, note)
        self._publish_state(child, note)

    def _publish_state(self, child: Child, note: str) -> None:
        msg = child.status(self.machine, note)
        with self._pub_lock:
            self.pm.send(self.status_topic, msg)

    def _say_states_again(self) -> None:
        """Status messages are best effort: every state is said again now and then, and
        once more before the agent leaves, so a launcher that missed one (a dropped message,
        a cut link) catches up."""
        for child in self.sup.children.values():
            self._publish_state(child, "")

    def _track_launchers(self) -> None:
        for topic, up, _was in self._launchers.take_changes():
            launcher = topic.split("/", 1)[1]
            if up:
                self._launcher_gone.pop(launcher, None)
            else:
                self._launcher_gone[launcher] = time.monotonic()

    def check_launch(self, req: ProcessLaunch) -> str:
        """Why this request is refused, or "" when it may run."""
        try:
            check_name(req.process, "process name")
            if req.launcher:
                check_name(req.launcher, "launcher id")
        except ConfigError as exc:
            return str(exc)
        if req.command:
            if req.command not in self.allow:
                return f"command {req.command!r} is not in this agent's allow-list"
        else:
            try:
                process_config_class(req.module, f"process {req.process}")
            except ConfigError as exc:
                return str(exc)
        owner = self.live_owner(req.launcher)
        if owner:  # another launcher of this prefix, alive: its rig and this one would mix
            names = sorted(c.spec.name for c in self._active() if c.launcher == owner)
            return (
                f"this agent runs {', '.join(names)} for the {topics.describe_launcher(owner)}, "
                f"which is alive on rig {self.bus.prefix!r}: a process for another launcher "
                "would join that rig. Stop that launcher first, or give this rig a prefix of "
                f"its own: --set rig.prefix={self.bus.prefix}-2 (with an agent of its own there)"
            )
        current = self.sup.children.get(req.process)
        if current and current.state in ("starting", "running", "restarting"):
            if current.launcher and self._gone(current.launcher) and req.launcher:
                # Its launcher crashed or was killed: the new one takes the rig over
                # rather than wait out the orphan grace.
                log.warning("%s: its launcher %s is gone; %s takes over",
                            req.process, current.launcher, req.launcher)  # fmt: skip
                self.sup.stop(current, 10.0)
                return ""
            return f"{req.process} is already running here (pid {current.pid})"
        return ""

    def _active(self) -> list[Child]:
        return [
            c
            for c in self.sup.children.values()
            if c.state in ("starting", "running", "restarting")
        ]

    def live_owner(self, launcher: str) -> str:
        """The launcher other than `launcher` that this agent's running processes belong to
        while its token is held (by the launcher tokens, not by what it says), or "". One
        that is gone (killed) owns nothing: a new launcher takes its processes over."""
        self._track_launchers()
        held = {t.split("/", 1)[1] for t, up in self._launchers.alive().items() if up}
        for child in self._active():
            if child.launcher and child.launcher != launcher and child.launcher in held:
                return child.launcher
        return ""

    def _gone(self, launcher: str) -> bool:
        self._track_launchers()
        return launcher in self._launcher_gone

    def launch(self, req: ProcessLaunch) -> AgentReply:
        why = self.check_launch(req)
        if why:
            return AgentReply(ok=False, message=why)
        config_path = self.run_dir / f"{req.launcher or 'anonymous'}.{req.process}.yaml"
        try:
            data = yaml.safe_load(req.config_yaml) if req.config_yaml else None
            if not req.command:
                data = data if isinstance(data, dict) else {}
                if self.network is not None:
                    data.update(self.network)
                if self.launch_dir is not None:
                    section = data.get(req.process)
                    section = fill_machine_folders(section, req.module, self.launch_dir)
                    if section is not None:
                        data[req.process] = section
                launch_from_dict(data, "the launch request")
                config_yaml = yaml.safe_dump(data, sort_keys=False)
            else:
                config_yaml = req.config_yaml
            spec = ProcessSpec(
                name=req.process,
                module=req.module,
                command=list(req.command),
                restart=req.restart,
                shutdown_on_exit=req.shutdown_on_exit,
            )
        except (yaml.YAMLError, ConfigError) as exc:
            return AgentReply(ok=False, message=f"bad launch config: {exc}")
        config_path.write_text(config_yaml)
        child = self.sup.add(spec, config_path, req.launcher)
        self.sup.start(child)
        if child.state == "failed":
            return AgentReply(ok=False, message=f"{req.process} did not start")
        return AgentReply(ok=True, pid=child.pid, message=f"started on {self.machine}")

    def stop(self, req: ProcessStop) -> AgentReply:
        child = self.sup.children.get(req.process)
        if child is None:
            return AgentReply(ok=False, message=f"{req.process} is not run by this agent")
        low, high = STOP_TIMEOUT_RANGE_S
        rc = self.sup.stop(child, min(max(req.timeout_s, low), high))
        return AgentReply(ok=True, returncode=rc if rc is not None else 0)

    def _answer(self, queryable, handle, kind: type, what: str) -> None:
        while (query := queryable.try_recv()) is not None:
            try:
                req = decode(query.payload.to_bytes()) if query.payload else None
            except CodecError as exc:
                req, why = None, f"undecodable {what} request: {exc}"
            else:
                why = "" if isinstance(req, kind) else f"not a {kind.SCHEMA} message"
            try:
                reply = handle(req) if not why else AgentReply(ok=False, message=why)
            except Exception as exc:  # one bad request must not take the agent down
                log.exception("%s request failed", what)
                reply = AgentReply(ok=False, message=f"{what} failed on the agent: {exc}")
            if not reply.ok:
                log.warning(
                    "refused %s request %s: %s", what, getattr(req, "process", "?"), reply.message
                )
            query.reply(query.key_expr, encode(reply))
            query.drop()

    def _stand_in_for_commands(self, now: float) -> None:
        """An allow-listed command knows nothing of the rig: the agent holds its liveliness
        token and sends its heartbeat (CPU and memory from psutil), so the monitor sees it
        die and come back like any teledemo process."""
        for name, child in self.sup.children.items():
            up = bool(child.spec.command) and child.proc is not None and child.proc.poll() is None
            held = self._stand_ins.get(name)
            if held and (not up or held[1].pid != child.pid):
                held[0].undeclare()
                del self._stand_ins[name]
                held = None
            if up and held is None:
                try:
                    proc = psutil.Process(child.pid)
                    proc.cpu_percent(None)  # the first call only starts the measurement
                except psutil.Error:
                    continue
                token = self.bus.session.liveliness().declare_token(
                    self.bus.key(topics.alive_topic(self.machine, name))
                )
                self._stand_ins[name] = (token, proc)
        if now < self._next_heartbeat:
            return
        self._next_heartbeat = now + 1.0
        for name, (_token, proc) in self._stand_ins.items():
            try:
                with proc.oneshot():
                    cpu, rss = proc.cpu_percent(None), proc.memory_info().rss
            except psutil.Error:
                continue  # it just ended: the next step drops its token
            beat = Heartbeat(
                process=name, pid=proc.pid, loop_hz=0.0, missed_deadlines=0, jitter_ms=0.0,
                cpu_percent=cpu, rss_bytes=rss,
            )  # fmt: skip
            with self._pub_lock:
                self.pm.send(topics.heartbeat_topic(name), beat)

    def step(self) -> None:
        self._answer(self.launch_q, self.launch, ProcessLaunch, "launch")
        self._answer(self.stop_q, self.stop, ProcessStop, "stop")
        self.sup.poll()
        now = time.monotonic()
        self._stand_in_for_commands(now)
        if now >= self._next_reminder:
            self._next_reminder = now + STATE_REMINDER_S
            self._say_states_again()
        self._track_launchers()
        orphaned = [
            lid for lid, gone in self._launcher_gone.items() if now - gone > self.orphan_grace_s
        ]
        for lid in orphaned:
            del self._launcher_gone[lid]
            mine = [c for c in self.sup.children.values() if c.launcher == lid]
            if mine:
                log.warning(
                    "launcher %s gone for %g s: stopping its %d process(es)",
                    lid, self.orphan_grace_s, len(mine),
                )  # fmt: skip
            for child in reversed(mine):
                self.sup.stop(child, 10.0)

    def close(self) -> None:
        if self.clock is not None:
            self.clock.close()
        for child in reversed(list(self.sup.children.values())):
            self.sup.stop(child, 10.0)
        self._say_states_again()  # the final ones, before leaving
        # Our own token goes next: said first, so that a watcher calls it a stop.
        leaving = ProcessStatus(machine=self.machine, process=topics.AGENT, state="stopping")
        with self._pub_lock:
            self.pm.send(self.status_topic, leaving)
        for token, _proc in self._stand_ins.values():
            token.undeclare()
        self.launch_q.undeclare()
        self.stop_q.undeclare()
        self._launchers.close()
        self.token.undeclare()
        self.sup.close()
        shutil.rmtree(self.run_dir, ignore_errors=True)


def twin_agent(bus, machine: str, wait_s: float = TWIN_WAIT_S) -> bool:
    """Whether an agent for `machine` already runs on the rig: two would both start every
    process asked of them. Listened for, not asked once: right after the session opens,
    its peers may not be connected yet."""
    tokens = Liveliness(bus, topics.alive_topic(machine, topics.AGENT))
    try:
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            if any(tokens.alive().values()):
                return True
            time.sleep(0.05)
        return False
    finally:
        tokens.close()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--machine",
        default=machine_name(),
        help="this machine's name, as launch.yaml's `machine:` keys name it (default: hostname)",
    )
    add_rig_arguments(parser)  # the rig's prefix and network settings
    parser.add_argument(
        "--allow",
        metavar="FILE",
        help="YAML file with `commands:`, argv lists this agent may run besides teledemo's "
        "own processes (matched exactly)",
    )
    parser.add_argument(
        "--orphan-grace",
        type=float,
        default=30.0,
        help="seconds a launcher may be unreachable before its processes here are stopped",
    )
    parser.add_argument(
        "--clock-interval",
        type=float,
        default=INTERVAL_S,
        help="seconds between measurements of this machine's clock offset to the launcher's "
        "(0: none)",
    )


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="agent %(levelname)s %(message)s")
    logging.getLogger("OpenGL").setLevel(logging.WARNING)  # imported by the process check
    check_name(args.machine, "--machine")
    launch = load_launch(args.config, args.set)
    allow = load_allow_list(args.allow)
    bus = open_bus(f"agent-{args.machine}", launch)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    if twin_agent(bus, args.machine):
        print(
            f"error: an agent for machine {args.machine!r} already runs on rig "
            f"{launch.rig.prefix}: give this one another --machine",
            file=sys.stderr,
        )
        bus.close()
        return 2
    logging.getLogger().addHandler(BusLogHandler(bus, bus.process))  # refusals reach the rig
    network = {k: launch.raw[k] for k in NETWORK_KEYS if k in launch.raw}
    launch_dir = Path(launch.path).resolve().parent
    agent = Agent(bus, args.machine, allow, args.orphan_grace, network, args.clock_interval,
                  launch_dir)  # fmt: skip
    print(
        f"agent: machine {args.machine} ready on rig {launch.rig.prefix} "
        f"({len(allow)} allowed command(s))",
        flush=True,
    )
    while not stop.is_set():
        agent.step()
        stop.wait(0.05)
    agent.close()
    bus.close()
    print("agent: stopped", flush=True)
    return 0
