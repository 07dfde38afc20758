"""What every process shares: argument parsing, its bus, heartbeats and a clean stop."""

from __future__ import annotations

import argparse
import faulthandler
import gc
import logging
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from typing import TypeVar

import zenoh

from teledemo.common import realtime
from teledemo.common.bus import Bus, BusConfigError, PubMaster
from teledemo.common.config import ConfigError, LaunchConfig, build, load_launch
from teledemo.common.deathsig import die_with_supervisor
from teledemo.common.network import warn_if_open
from teledemo.common.rate import Ratekeeper
from teledemo.common.subcommands import add_rig_arguments
from teledemo.schemas import Heartbeat, LogEntry, topics

T = TypeVar("T")
_PAGE = os.sysconf("SC_PAGE_SIZE")


def machine_name() -> str:
    """This machine's name on the rig: the agent's --machine (passed to its processes as
    TELEDEMO_MACHINE), else the hostname. Two network namespaces share a hostname."""
    return os.environ.get("TELEDEMO_MACHINE") or socket.gethostname()


def open_bus(name: str, launch: LaunchConfig) -> Bus:
    """A Zenoh session on the rig of `launch`, for a process or a tool; a bad `zenoh:`
    section is a ConfigError that names the file and key. A `lan` rig without
    credentials is warned about on stderr, once per process."""
    warn_if_open(launch.zenoh, launch.network, launch.path)
    try:
        return Bus(name, launch.rig.prefix, launch.zenoh)
    except BusConfigError as exc:
        raise ConfigError(f"{launch.path}: {exc}") from exc
    except zenoh.ZError as exc:  # client mode: no router there, or credentials refused
        raise ConfigError(f"{launch.path}: cannot open the Zenoh session: {exc}") from exc


class BusLogHandler(logging.Handler):
    """Publishes this process's log lines on log/<process>, so the logger records them
    with the episode (Foxglove's Log panel) and the monitor can show them."""

    def __init__(self, bus: Bus, process: str, level: int = logging.INFO):
        super().__init__(level)
        self.process = process
        self.pm = PubMaster(bus, [topics.log_topic(process)])
        self._sending = threading.local()

    def emit(self, record: logging.LogRecord) -> None:
        if getattr(self._sending, "active", False):
            return  # a log line from inside the bus itself: do not loop
        self._sending.active = True
        try:
            entry = LogEntry(
                stamp_ns=int(record.created * 1e9),
                level=record.levelno,
                name=self.process,
                message=record.getMessage(),
                file=record.pathname,
                line=record.lineno or 0,
            )
            with self.lock:
                self.pm.send(topics.log_topic(self.process), entry)
        except Exception:  # logging must never take a process down
            self.handleError(record)
        finally:
            self._sending.active = False


class GcPauses:
    """Times the garbage collector's pauses (gc.callbacks), for the heartbeat: a full
    collection stops every thread of the process, the control loop included."""

    def __init__(self) -> None:
        self._began = 0.0
        self._count = 0
        self._longest = 0.0
        gc.callbacks.append(self._on_gc)

    def _on_gc(self, phase: str, _info: dict) -> None:
        now = time.perf_counter()
        if phase == "start":
            self._began = now
        else:
            self._count += 1
            self._longest = max(self._longest, now - self._began)

    def take(self) -> tuple[int, float]:
        """Collections since the last call and the longest pause among them, in seconds."""
        taken = self._count, self._longest
        self._count, self._longest = 0, 0.0
        return taken

    def close(self) -> None:
        if self._on_gc in gc.callbacks:
            gc.callbacks.remove(self._on_gc)


class Node:
    """A running process. `running` turns False on SIGTERM or SIGINT; loops check it."""

    def __init__(self, name: str, launch: LaunchConfig, scheduling: realtime.Applied | None = None):
        self.name = name
        self.launch = launch
        self.scheduling = scheduling or realtime.Applied(False, realtime.current())
        self.log = logging.getLogger(name)
        self.running = True
        signal.signal(signal.SIGTERM, self._stop)
        signal.signal(signal.SIGINT, self._stop)
        self.bus = open_bus(name, launch)
        self.pm = PubMaster(self.bus)
        # Presence across machines: the token vanishes when the process or its link dies.
        self._alive = self.bus.session.liveliness().declare_token(
            self.bus.key(topics.alive_topic(machine_name(), name))
        )
        self._log_handler = BusLogHandler(self.bus, name)
        logging.getLogger().addHandler(self._log_handler)
        self._closed = False
        self._next_heartbeat = 0.0
        self._cpu_mark = (time.monotonic(), time.process_time())
        self.gc_pauses = GcPauses()

    def _stop(self, signum: int, _frame: object) -> None:
        self.log.info("got %s, stopping", signal.Signals(signum).name)
        self.running = False

    def heartbeat(self, rk: Ratekeeper | None = None, invalid_messages: int = 0) -> None:
        """Publish a heartbeat if a second has passed since the last one."""
        now = time.monotonic()
        if now < self._next_heartbeat:
            return
        self._next_heartbeat = now + 1.0
        wall0, cpu0 = self._cpu_mark
        cpu = time.process_time()
        cpu_percent = 100.0 * (cpu - cpu0) / max(now - wall0, 1e-6)
        self._cpu_mark = (now, cpu)
        with open("/proc/self/statm") as f:
            rss = int(f.read().split()[1]) * _PAGE
        late_p50, late_p99, late_max = rk.lateness_ms() if rk else (0.0, 0.0, 0.0)
        collections, pause_max_s = self.gc_pauses.take()
        self.pm.send(
            topics.heartbeat_topic(self.name),
            Heartbeat(
                process=self.name,
                pid=os.getpid(),
                loop_hz=rk.rate_hz if rk else 0.0,
                missed_deadlines=rk.missed_deadlines if rk else 0,
                jitter_ms=rk.jitter_ms if rk else 0.0,
                cpu_percent=cpu_percent,
                rss_bytes=rss,
                invalid_messages=invalid_messages,
                lateness_p50_ms=late_p50,
                lateness_p99_ms=late_p99,
                lateness_max_ms=late_max,
                gc_collections=collections,
                gc_pause_max_ms=1000.0 * pause_max_s,
                realtime=self.scheduling.realtime,
                scheduling=self.scheduling.summary,
                scheduling_refused=self.scheduling.refused,
            ),
        )

    def ready(self) -> None:
        """Start-up is over (imports, connections): move every object made so far out of
        the garbage collector's reach, so a full collection in the loop walks only what
        the loop made. With LeRobot and torch imported one takes about 175 ms here, far
        longer than a control period."""
        gc.collect()
        gc.freeze()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.gc_pauses.close()
            logging.getLogger().removeHandler(self._log_handler)
            self._alive.undeclare()
            self.bus.close()

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *_exc: object) -> None:
        # A session left open keeps a Zenoh thread alive, and the interpreter would wait
        # for it forever at exit (seen when the supervisor died and stdout broke).
        self.close()


def start(default_name: str, config_cls: type[T], argv: list[str] | None = None) -> tuple[Node, T]:
    """Parse a process's command line, load its launch.yaml section and open its bus.

    Exits with status 2 and a message naming the file and key when the config is bad.
    """
    parser = argparse.ArgumentParser(
        prog=f"python -m teledemo.processes.{default_name}",
        description=(config_cls.__doc__ or "").strip().splitlines()[0]
        if config_cls.__doc__
        else None,
    )
    add_rig_arguments(parser)
    parser.add_argument(
        "--name", default=default_name, help="process name: its section in the file"
    )
    args = parser.parse_args(argv)
    die_with_supervisor()
    setup_logging()
    dump_stacks_on_sigusr1()
    try:
        return open_node(args.name, config_cls, args.config, args.set)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def dump_stacks_on_sigusr1() -> None:
    """`kill -USR1 <pid>` prints every thread's stack to stderr: where a hung process or
    command waits."""
    faulthandler.register(signal.SIGUSR1, all_threads=True)


def setup_logging() -> None:
    """Log lines to stderr (the supervisor prefixes them), at TELEDEMO_LOG's level."""
    logging.basicConfig(
        level=os.environ.get("TELEDEMO_LOG", "INFO"),
        format="%(levelname)s %(message)s",
        stream=sys.stderr,
    )


def open_node(
    name: str,
    config_cls: type[T],
    config_path: str,
    overrides: list[str],
    section_of: Callable[[LaunchConfig], str] | None = None,
) -> tuple[Node, T]:
    """Load launch.yaml, build the config from its section (default: the one named
    `name`) and open the bus. A bad config is a ConfigError naming the file and key."""
    launch = load_launch(config_path, overrides)
    section = section_of(launch) if section_of else name
    config = build(config_cls, launch.section(section), f"{launch.path}: {section}")
    spec = next((p for p in launch.processes if p.name == name), None)
    scheduling = realtime.apply(spec.realtime if spec else realtime.RealtimeConfig())
    node = Node(name, launch, scheduling)  # opens the bus: Zenoh's threads inherit the policy
    if scheduling.refused:
        node.log.warning("%s; running with %s", scheduling.refused, scheduling.summary)
    else:
        node.log.info("scheduling: %s", scheduling.summary)
    return node, config
