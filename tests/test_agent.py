"""`teledemo agent` for real: an agent process and `teledemo launch` processes on a Zenoh
network on loopback. The agent runs only teledemo's processes and its allow-list, refuses
anything else (asked by a launcher or by anyone on the bus), works through an authenticated
`teledemo router`, runs part of the rig in client mode, and its launcher notices when it goes.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader

from teledemo.common.bus import Bus, SubMaster
from teledemo.schemas import AgentReply, ProcessLaunch, ProcessStatus, ProcessStop, topics
from teledemo.schemas.codec import decode, encode

from .conftest import LAUNCH, free_port, zenoh_override
from .harness import wait_until

CLI = [sys.executable, "-m", "teledemo.tools.cli"]
HERE = "here"  # the launchers' own machine name in these tests (never m1)


def sleeper(marker: Path) -> list[str]:
    """An argv that leaves `marker` behind when it runs, says so, and waits to be stopped."""
    code = (
        f"import pathlib, time; pathlib.Path({str(marker)!r}).touch(); "
        "print('sleeper up', flush=True); time.sleep(60)"
    )
    return [sys.executable, "-c", code]


def wait_for(what: str, check, timeout: float = 30.0, procs: tuple = ()):
    """Poll `check()` until it returns something true; fail naming `what` at the deadline
    or as soon as one of `procs` has exited."""
    return wait_until(what, check, timeout, procs, between=lambda: time.sleep(0.05))


def read(path: Path) -> str:
    return path.read_text() if path.exists() else ""


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


class Agent:
    """A `teledemo agent --machine m1` process; its output goes to a file we poll."""

    def __init__(
        self,
        tmp: Path,
        prefix: str,
        section: dict,
        allow: list[list[str]],
        *extra,
        config: Path = LAUNCH,
    ):
        self.log = tmp / "agent.log"
        allow_file = tmp / "allow.yaml"
        allow_file.write_text(yaml.safe_dump({"commands": allow}))
        with open(self.log, "a") as out:
            self.proc = subprocess.Popen(
                [
                    *CLI,
                    "agent",
                    "--machine",
                    "m1",
                    "--config",
                    str(config),
                    "--set",
                    f"rig.prefix={prefix}",
                    "--set",
                    zenoh_override(section),
                    "--allow",
                    str(allow_file),
                    *extra,
                ],
                stdout=out,
                stderr=subprocess.STDOUT,
            )
        wait_for("agent ready", lambda: "ready on rig" in self.output(), procs=(self.proc,))

    def output(self) -> str:
        return read(self.log)

    killed = False

    def kill(self) -> None:
        self.killed = True
        self.proc.kill()
        self.proc.wait(timeout=10)

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=30)


@pytest.fixture
def agent_factory():
    agents: list[Agent] = []

    def make(*args, **kwargs) -> Agent:
        agents.append(Agent(*args, **kwargs))
        return agents[-1]

    yield make
    failures = []
    for agent in agents:  # stop every one before judging any
        if agent.killed:
            continue  # SIGKILLed by the test on purpose
        try:
            rc = agent.stop()  # SIGTERM: it stops its processes and removes its run dir
        except subprocess.TimeoutExpired:
            agent.proc.kill()
            rc = agent.proc.wait()
        if rc != 0:
            failures.append(f"the agent crashed or hung ({rc}):\n{agent.output()[-3000:]}")
    assert not failures, "\n".join(failures)


class Launch:
    """A `teledemo launch` process; stdout and stderr go to files we poll."""

    def __init__(self, tmp: Path, config: Path, *args: str, tag: str = "launch"):
        self.out, self.err = tmp / f"{tag}.out", tmp / f"{tag}.err"
        with open(self.out, "w") as out, open(self.err, "w") as err:
            self.proc = subprocess.Popen(
                [*CLI, "launch", str(config), "--machine", HERE, *args], stdout=out, stderr=err
            )

    def stdout(self) -> str:
        return read(self.out)

    def stderr(self) -> str:
        return read(self.err)

    def wait(self, timeout: float = 60.0) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(
                f"launch did not exit:\n{self.stdout()}\n{self.stderr()}"
            ) from None

    def pid_of(self, label: str) -> int:
        """The pid a process was started with, from the launcher's state lines."""
        found = re.search(rf"{re.escape(label)} starting pid (\d+)", self.stdout())
        return int(found.group(1)) if found else 0


@pytest.fixture
def launches():
    started: list[Launch] = []

    def make(*args, **kwargs) -> Launch:
        started.append(Launch(*args, **kwargs))
        return started[-1]

    yield make
    for launch in started:
        if launch.proc.poll() is None:
            launch.proc.kill()
            launch.proc.wait()


def write_launch(tmp: Path, prefix: str, section: dict, processes: list[dict], **top) -> Path:
    path = tmp / f"launch-{len(list(tmp.glob('launch-*.yaml')))}.yaml"
    data = {"rig": {"prefix": prefix}, "zenoh": section, "processes": processes, **top}
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def bus_seeing_the_agent(prefix: str, section: dict) -> Bus:
    """A session of our own on the rig, once it sees the agent on m1 (and so its queryables)."""
    bus = Bus("tester", prefix, section)
    key = bus.key(topics.alive_topic("m1", topics.AGENT))
    wait_for("agent reachable", lambda: list(bus.session.liveliness().get(key, timeout=1)))
    return bus


def ask(bus: Bus, what: str, request, machine: str = "m1") -> AgentReply:
    """A query to an agent straight on the bus (no launcher), and its one reply."""
    replies = list(
        bus.session.get(bus.key(topics.agent_topic(machine, what)), payload=request, timeout=10)
    )
    assert len(replies) == 1 and replies[0].ok is not None, replies
    return decode(replies[0].ok.payload.to_bytes(), AgentReply)


# 1. The allow-list ------------------------------------------------------------------


@pytest.mark.slow
def test_a_refused_command_fails_the_launch_and_never_runs(
    tmp_path, zenoh_loopback, prefix, agent_factory, launches
):
    allowed = sleeper(tmp_path / "allowed.ran")
    refused = sleeper(tmp_path / "refused.ran")
    agent = agent_factory(tmp_path, prefix, zenoh_loopback, [allowed])
    config = write_launch(
        tmp_path,
        prefix,
        zenoh_loopback,
        [
            {"name": "first", "machine": "m1", "command": allowed},
            {"name": "intruder", "machine": "m1", "command": refused},
        ],
    )
    launch = launches(tmp_path, config)
    assert launch.wait() == 1, launch.stdout() + launch.stderr()
    err = launch.stderr()
    assert "the agent on m1 refused intruder" in err and repr(refused) in err, err
    assert "not in this agent's allow-list" in err
    assert re.search(r"refused launch request intruder: command .*allow-list", agent.output())
    assert not (tmp_path / "refused.ran").exists()  # it never ran, not even briefly
    assert "m1/intruder" not in launch.stdout()
    # What had been started before the refusal was stopped again (maybe before it got
    # as far as leaving its marker: the stop follows the refusal at once).
    out = launch.stdout()
    assert "m1/first starting pid" in out and "m1/first stopped" in out, out
    first = launch.pid_of("m1/first")
    assert first and not alive(first)


@pytest.mark.slow
def test_an_allowed_command_runs_reports_and_stops_on_sigint(
    tmp_path, zenoh_loopback, prefix, agent_factory, launches
):
    allowed = sleeper(tmp_path / "ran")
    agent_factory(tmp_path, prefix, zenoh_loopback, [allowed])
    config = write_launch(
        tmp_path, prefix, zenoh_loopback, [{"name": "napper", "machine": "m1", "command": allowed}]
    )
    launch = launches(tmp_path, config)
    wait_for(
        "napper's output",
        lambda: re.search(r"^m1/napper +\| sleeper up$", launch.stdout(), re.M),
        procs=(launch.proc,),
    )
    wait_for("napper running", lambda: "m1/napper running" in launch.stdout())
    pid = launch.pid_of("m1/napper")
    assert pid and alive(pid)
    # The agent stands in for the command on the rig: its token and its heartbeat.
    bus = Bus("tester", prefix, zenoh_loopback)
    try:
        beats = SubMaster(bus, [topics.heartbeat_topic("napper")])

        def beat():
            beats.update(timeout=0.2)
            return beats[topics.heartbeat_topic("napper")]

        hb = wait_for("napper's heartbeat", beat, timeout=10)
        assert hb.pid == pid and hb.rss_bytes > 1_000_000 and hb.src == "agent-m1"
        key = bus.key(topics.alive_topic("m1", "napper"))
        assert [r for r in bus.session.liveliness().get(key, timeout=2.0) if r.ok]
        launch.proc.send_signal(signal.SIGINT)
        assert launch.wait() == 0, launch.stdout() + launch.stderr()
        assert re.search(r"m1/napper stopped \(-15\)", launch.stdout()), launch.stdout()
        assert not alive(pid)
        wait_for(
            "napper's token gone",
            lambda: not [r for r in bus.session.liveliness().get(key, timeout=1.0) if r.ok],
        )
    finally:
        bus.close()


@pytest.mark.slow
def test_the_agent_itself_refuses_what_is_not_allowed(
    tmp_path, zenoh_loopback, prefix, agent_factory, launches
):
    """Straight Zenoh queries, no launcher in between: the agent is the one that refuses."""
    allowed = sleeper(tmp_path / "allowed.ran")
    agent = agent_factory(tmp_path, prefix, zenoh_loopback, [allowed])
    bus = bus_seeing_the_agent(prefix, zenoh_loopback)
    try:
        escape = "../" * 30 + str(tmp_path).lstrip("/")  # from the agent's run dir to ours
        refusals = {
            "not allowed": (
                ProcessLaunch(process="x", command=sleeper(tmp_path / "x.ran")),
                "not in this agent's allow-list",
            ),
            "allowed argv, one more argument": (
                ProcessLaunch(process="x", command=[*allowed, "extra"]),
                "allow-list",
            ),
            "a stdlib module": (ProcessLaunch(process="x", module="os"), "no process named 'os'"),
            "a path": (ProcessLaunch(process="x", module="../x"), "not a teledemo process name"),
            "a dotted name": (
                ProcessLaunch(process="x", module="drivers.os"),
                "not a teledemo process name",
            ),
            "not a process": (
                ProcessLaunch(process="x", module="drivers"),
                "'drivers' is not a teledemo process",
            ),
            "a process name that is a path": (
                ProcessLaunch(process=f"{escape}/escape", command=allowed),
                "process name",
            ),
            "a launcher id that is a path": (
                ProcessLaunch(process="x", command=allowed, launcher=f"{escape}/escape"),
                "launcher id",
            ),
        }
        for case, (request, why) in refusals.items():
            reply = ask(bus, "launch", encode(request))
            assert not reply.ok and why in reply.message, (case, reply)
        reply = ask(bus, "launch", b"\x00 not msgpack")
        assert not reply.ok and "undecodable launch request" in reply.message
        reply = ask(bus, "launch", encode(ProcessStop(process="x")))
        assert not reply.ok and "not a process_launch message" in reply.message
        assert not list(tmp_path.glob("*.ran")) and not list(tmp_path.glob("escape*"))
        assert agent.output().count("refused launch request") == len(refusals) + 2

        # The control: an allowed command, asked for the same way, runs and stops.
        reply = ask(bus, "launch", encode(ProcessLaunch(process="ok", command=allowed)))
        assert reply.ok and reply.pid and alive(reply.pid), reply
        wait_for("allowed command ran", (tmp_path / "allowed.ran").exists)
        again = ask(bus, "launch", encode(ProcessLaunch(process="ok", command=allowed)))
        assert not again.ok and "already running" in again.message
        stopped = ask(bus, "stop", encode(ProcessStop(process="ok", timeout_s=5)))
        assert stopped.ok and stopped.returncode == -signal.SIGTERM
        assert not alive(reply.pid)
    finally:
        bus.close()
    # A module the launcher itself knows is no process never even reaches the agent.
    config = write_launch(
        tmp_path, prefix, zenoh_loopback, [{"name": "x", "machine": "m1", "module": "os"}]
    )
    launch = launches(tmp_path, config)
    assert launch.wait() == 2 and "no process named 'os'" in launch.stderr(), launch.stderr()


@pytest.mark.slow
def test_agent_processes_use_the_agents_own_zenoh_section(
    tmp_path, zenoh_loopback, prefix, agent_factory
):
    """The launcher's resolved launch.yaml travels with the request, but its `zenoh:` is
    the launcher's machine's: its endpoints (127.0.0.1 there), credentials and certificate
    paths. The agent's processes must join the rig the way the agent itself did."""
    agent_factory(tmp_path, prefix, zenoh_loopback, [])
    dead = {
        "mode": "client",
        "connect": {"endpoints": [f"tcp/127.0.0.1:{free_port()}"]},  # nobody listens there
        "scouting": {"multicast": {"enabled": False}},
    }
    resolved = yaml.safe_dump(
        {"rig": {"prefix": prefix}, "zenoh": dead, "processes": [{"name": "mapper"}]}
    )
    bus = bus_seeing_the_agent(prefix, zenoh_loopback)
    status = SubMaster(bus, [], queued=[topics.agent_topic("m1", "status")])
    try:
        request = ProcessLaunch(
            process="mapper", module="mapper", config_yaml=resolved, restart="never"
        )
        assert ask(bus, "launch", encode(request)).ok
        states: list[ProcessStatus] = []

        def settled():
            status.update(timeout=0.05)
            states.extend(m for _t, _r, m in status.drain())
            return [m for m in states if m.state in ("running", "failed", "stopped")]

        first = wait_for("mapper settled", settled)[0]
        assert first.state == "running", states
        assert ask(bus, "stop", encode(ProcessStop(process="mapper", timeout_s=10))).ok
    finally:
        status.close()
        bus.close()


@pytest.mark.slow
def test_a_web_process_on_an_agent_keeps_its_token_beside_the_agents_launch_file(
    tmp_path, zenoh_loopback, prefix, agent_factory
):
    """The launcher's web-tls/ is a folder on the launcher's machine. A web process the
    agent runs keeps its certificate and token beside the agent's own launch file, so a
    phone paired once stays paired from one run to the next."""
    home = tmp_path / "m1"
    home.mkdir()
    shutil.copy(LAUNCH, home / "launch.yaml")
    agent_factory(tmp_path, prefix, zenoh_loopback, [], config=home / "launch.yaml")
    resolved = yaml.safe_dump(
        {
            "rig": {"prefix": prefix},
            "processes": [{"name": "web"}],
            "web": {"port": free_port(), "qr": False},
        }
    )
    token, cert = home / "web-tls" / "token", home / "web-tls" / "cert.pem"
    bus = bus_seeing_the_agent(prefix, zenoh_loopback)
    status = SubMaster(bus, [], queued=[topics.WEB_STATUS])
    try:
        made = []
        for _run in range(2):
            status.update()
            status.drain()
            request = ProcessLaunch(
                process="web", module="web", config_yaml=resolved, restart="never"
            )
            assert ask(bus, "launch", encode(request)).ok

            def listening():
                status.update(timeout=0.05)
                return [m for _t, _r, m in status.drain() if m.listening]

            [web, *_] = wait_for("the web process listening", listening)
            assert (web.token_file, web.cert_file) == (str(token), str(cert))
            made.append((token.read_text(), cert.read_bytes()))
            assert ask(bus, "stop", encode(ProcessStop(process="web", timeout_s=10))).ok
        assert made[0] == made[1]  # the same token, the certificate not made again
        assert token.stat().st_mode & 0o777 == 0o600
    finally:
        status.close()
        bus.close()


# 2. Authentication ------------------------------------------------------------------


@pytest.mark.slow
def test_only_a_launcher_with_the_credentials_can_launch(tmp_path, prefix, agent_factory, launches):
    """`teledemo router --users`: the agent joins with the credentials; launchers without
    them (or with a wrong password) start nothing. That a session without them cannot
    publish a RobotCommand either is test_logger.py's
    test_without_the_credentials_a_peer_cannot_publish (its client sessions cannot even
    open, so nothing they would publish can arrive)."""
    port = free_port()
    users = tmp_path / "users.txt"
    users.write_text("rig:s3cret\n")
    router = subprocess.Popen(
        [*CLI, "router", "--listen", f"tcp/127.0.0.1:{port}", "--users", str(users)],
        stdout=subprocess.PIPE,
        text=True,
    )

    def section(mode: str = "client", user: str = "", password: str = "") -> dict:
        s = {
            "mode": mode,
            "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
            "scouting": {"multicast": {"enabled": False}},
        }
        if mode == "peer":
            s["listen"] = {"endpoints": ["tcp/127.0.0.1:0"]}
        if user:
            s["transport"] = {"auth": {"usrpwd": {"user": user, "password": password}}}
        return s

    try:
        assert "router: listening on" in router.stdout.readline()
        command = sleeper(tmp_path / "ran")
        agent = agent_factory(tmp_path, prefix, section(user="rig", password="s3cret"), [command])
        processes = [{"name": "guarded", "machine": "m1", "command": command}]

        # A client without credentials, or with a wrong password, cannot open its session.
        for tag, creds in (("none", {}), ("wrong", {"user": "rig", "password": "nope"})):
            launch = launches(
                tmp_path, write_launch(tmp_path, prefix, section(**creds), processes), tag=tag
            )
            assert launch.wait() == 2, (tag, launch.stderr())
            err = launch.stderr()
            assert "cannot open the Zenoh session: Unable to connect" in err, (tag, err)
            assert "Traceback" not in err
        # A peer with a wrong password opens a session, but it reaches nobody: no agent.
        launch = launches(
            tmp_path,
            write_launch(tmp_path, prefix, section("peer", "rig", "nope"), processes),
            "--agent-timeout",
            "3",
            tag="peer",
        )
        assert launch.wait() == 2
        assert "no agent answered within 3 s on: m1" in launch.stderr(), launch.stderr()
        assert not (tmp_path / "ran").exists()
        assert "guarded" not in agent.output() and "launch request" not in agent.output()

        # The control: the same launch with the credentials runs it.
        launch = launches(
            tmp_path,
            write_launch(tmp_path, prefix, section(user="rig", password="s3cret"), processes),
            "--duration",
            "3",
            tag="good",
        )
        assert launch.wait() == 0, launch.stdout() + launch.stderr()
        assert re.search(r"^m1/guarded +\| sleeper up$", launch.stdout(), re.M), launch.stdout()
        assert (tmp_path / "ran").exists() and "m1/guarded stopped" in launch.stdout()
    finally:
        router.terminate()
        router.wait(timeout=20)


# 3. The rig in client mode, part of it through the agent -------------------------------


@pytest.mark.slow
def test_client_mode_rig_records_an_episode_through_router_and_agent(
    tmp_path, prefix, agent_factory, launches, monkeypatch
):
    monkeypatch.setenv("MUJOCO_GL", "egl")
    port = free_port()
    router = subprocess.Popen(
        [*CLI, "router", "--listen", f"tcp/127.0.0.1:{port}"], stdout=subprocess.PIPE, text=True
    )
    client = {
        "mode": "client",
        "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}},
    }
    try:
        assert "router: listening on" in router.stdout.readline()
        agent_factory(tmp_path, prefix, client, [])
        rig = yaml.safe_load(LAUNCH.read_text())
        rig["rig"]["prefix"] = prefix
        rig["zenoh"] = client
        keep = {"logger", "sim_robot", "camera_front", "mapper", "input"}
        rig["processes"] = [p for p in rig["processes"] if p["name"] in keep]
        for p in rig["processes"]:  # the logger too: --episodes then counts remote saves
            if p["name"] in ("logger", "sim_robot", "camera_front"):
                p["machine"] = "m1"
        for name in ("camera_wrist", "monitor"):
            del rig[name]
        # 320x240 renders in a third of the time: the camera keeps its 30 Hz (and the
        # operator's "not behind" check passes) even with other tests on the 2 cores.
        rig["camera_front"]["cameras"][0].update(width=320, height=240)
        config = tmp_path / "rig.yaml"
        config.write_text(yaml.safe_dump(rig, sort_keys=False))
        data = tmp_path / "data"
        launch = launches(
            tmp_path,
            config,
            "--episodes",
            "1",
            "--data",
            str(data),
            "--set",
            "input.device=scripted",
            "--set",
            "input.scripted.wait_for=[robot/state,episode/status,camera/front]",
        )
        rc = launch.wait(timeout=120)
        out = launch.stdout()
        assert rc == 0, out[-4000:] + launch.stderr()[-2000:]
        assert "m1/sim_robot running" in out and "m1/camera_front running" in out, out
        assert "m1/logger" in out and f"{HERE}/mapper" in out, out
        assert "stopping (1 episodes saved)" in out, out
        # The remote logger ended the run by exiting after its episode; the rest then
        # stopped in reverse order across both machines, as the local supervisor does.
        assert "m1/logger stopped exited (0) by itself" in out, out
        stopped = re.findall(r"^launch +\| (\S+) stopped", out, re.M)
        assert stopped == ["m1/logger", "input", "mapper", "m1/camera_front", "m1/sim_robot"], out
    finally:
        router.terminate()
        router.wait(timeout=20)
    [episode] = sorted(data.glob("episode_*.mcap"))
    with open(episode, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}["episode"]
        stamps = [m.publish_time for _s, c, m in reader.iter_messages(topics=["/camera/front"])]
    start, end = int(meta["start_time_ns"]), int(meta["end_time_ns"])
    assert end - start > 1e9, meta
    count = sum(start <= t <= end for t in stamps)
    expected = 30.0 * (end - start) / 1e9
    # Loose on the count (other tests may share the 2 cores: a loaded camera falls behind
    # near the end), strict on the pace: frames come every 1/30 s.
    assert 0.85 * expected <= count <= 1.05 * expected, (count, expected)
    intervals = sorted(b - a for a, b in zip(stamps, stamps[1:], strict=False))
    assert abs(intervals[len(intervals) // 2] / 1e9 - 1 / 30) < 0.05 / 30, intervals


# 4. The agent goes away ---------------------------------------------------------------


@pytest.mark.slow
def test_the_launcher_reports_its_agent_gone_and_its_processes_stopped(
    tmp_path, zenoh_loopback, prefix, agent_factory, launches
):
    agent, _config, launch, pid = napper_on_m1(
        tmp_path, prefix, zenoh_loopback, agent_factory, launches
    )
    assert alive(pid)
    assert agent.stop() == 0
    assert "agent: stopped" in agent.output()
    wait_for(
        "agent gone",
        lambda: "agent on m1 is gone" in launch.stdout(),
        timeout=15,
        procs=(launch.proc,),
    )
    stopped = re.compile(r"m1/napper stopped \(-15\)")
    wait_for("napper reported stopped", lambda: stopped.search(launch.stdout()), timeout=5)
    assert not alive(pid)
    # Nothing left to stop on m1: the launcher ends at once, without waiting for the agent.
    t0 = time.monotonic()
    launch.proc.send_signal(signal.SIGINT)
    assert launch.wait(timeout=15) == 0, launch.stdout() + launch.stderr()
    assert time.monotonic() - t0 < 5
    assert "not stopped" not in launch.stdout()


@pytest.mark.slow
def test_a_returning_agent_gets_its_processes_again_and_a_killed_one_leaves_none(
    tmp_path, zenoh_loopback, prefix, agent_factory, launches
):
    agent, _config, launch, first = napper_on_m1(
        tmp_path, prefix, zenoh_loopback, agent_factory, launches
    )
    # SIGKILL: the agent cannot stop its command, the kernel does (PR_SET_PDEATHSIG).
    agent.kill()
    wait_for("napper gone with its agent", lambda: not running(first), timeout=5)
    wait_for(
        "agent gone",
        lambda: "agent on m1 is gone" in launch.stdout(),
        timeout=30,
        procs=(launch.proc,),
    )
    # A new agent on m1 (the machine rebooted): the launcher starts the napper there again.
    (tmp_path / "again").mkdir()
    agent_factory(tmp_path / "again", prefix, zenoh_loopback, [sleeper(tmp_path / "ran")])
    wait_for(
        "agent back",
        lambda: "agent on m1 is back" in launch.stdout(),
        timeout=30,
        procs=(launch.proc,),
    )
    pids = re.compile(r"m1/napper starting pid (\d+)")
    wait_for("napper relaunched", lambda: len(pids.findall(launch.stdout())) == 2, timeout=15)
    second = int(pids.findall(launch.stdout())[1])
    assert second != first and running(second)
    wait_for("napper running again", lambda: launch.stdout().count("m1/napper running") == 2)
    launch.proc.send_signal(signal.SIGINT)
    assert launch.wait(timeout=30) == 0, launch.stdout() + launch.stderr()
    assert not running(second)


def napper_on_m1(tmp_path, prefix, section, agent_factory, launches, *agent_args, tag="launch"):
    """An agent m1 allowed to run a sleeper, and a launch that runs it there as `napper`:
    (agent, launch file, launch, napper's pid) once the launcher shows it running."""
    command = sleeper(tmp_path / "ran")
    agent = agent_factory(tmp_path, prefix, section, [command], *agent_args)
    config = write_launch(
        tmp_path, prefix, section, [{"name": "napper", "machine": "m1", "command": command}]
    )
    launch = launches(tmp_path, config, tag=tag)
    wait_for("napper running", lambda: "m1/napper running" in launch.stdout(), procs=(launch.proc,))
    return agent, config, launch, launch.pid_of("m1/napper")


def running(pid: int) -> bool:
    """Alive and not a zombie waiting for a parent that is gone (pid 1 here reaps late)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.slow
def test_a_second_agent_with_the_same_machine_name_is_refused(
    tmp_path, zenoh_loopback, prefix, agent_factory
):
    agent_factory(tmp_path, prefix, zenoh_loopback, [])
    twin = subprocess.run(
        [
            *CLI,
            "agent",
            "--machine",
            "m1",
            "--config",
            str(LAUNCH),
            "--set",
            f"rig.prefix={prefix}",
            "--set",
            zenoh_override(zenoh_loopback),
        ],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert twin.returncode == 2, twin.stdout + twin.stderr
    assert "an agent for machine 'm1' already runs" in twin.stderr
    assert "ready on rig" not in twin.stdout


@pytest.mark.slow
def test_a_new_launcher_takes_over_from_a_killed_one(
    tmp_path, zenoh_loopback, prefix, agent_factory, launches
):
    """A SIGKILLed launcher leaves its processes on the agent (they outlive it for the
    orphan grace); a new launch of the same rig does not wait that out."""
    agent, config, first, old_pid = napper_on_m1(
        tmp_path, prefix, zenoh_loopback, agent_factory, launches, tag="first"
    )
    first.proc.kill()
    first.proc.wait(timeout=10)
    assert running(old_pid)  # an unreachable launcher does not stop anything at once
    second = launches(tmp_path, config, tag="second")
    wait_for(
        "napper taken over",
        lambda: "m1/napper running" in second.stdout(),
        timeout=30,
        procs=(second.proc,),
    )
    new_pid = second.pid_of("m1/napper")
    assert new_pid != old_pid and running(new_pid)
    assert not running(old_pid)
    assert "takes over" in agent.output()
    second.proc.send_signal(signal.SIGINT)
    assert second.wait(timeout=30) == 0, second.stdout() + second.stderr()


@pytest.mark.slow
def test_an_orphaned_process_is_stopped_after_the_grace(
    tmp_path, zenoh_loopback, prefix, agent_factory, launches
):
    """A launcher that is gone for good (SIGKILLed, nobody takes over) leaves its
    processes running for --orphan-grace seconds, then the agent stops them and carries on."""
    agent, _config, first, pid = napper_on_m1(
        tmp_path, prefix, zenoh_loopback, agent_factory, launches, "--orphan-grace", "2"
    )
    first.proc.kill()
    first.proc.wait(timeout=10)
    killed_at = time.monotonic()
    wait_for("the orphan stopped", lambda: not running(pid), timeout=20, procs=(agent.proc,))
    assert time.monotonic() - killed_at > 1.5, "stopped before the grace was out"
    assert re.search(r"launcher \S+ gone for 2 s: stopping its 1 process", agent.output())
    assert agent.proc.poll() is None, agent.output()[-2000:]  # the agent lives on


# 5. One launcher per rig prefix -----------------------------------------------------


@pytest.mark.slow
def test_a_second_launch_on_a_live_prefix_is_refused_and_starts_nothing(
    tmp_path, zenoh_loopback, prefix, launches
):
    """Two launches with one prefix shared one bus: the second's processes joined the
    first's rig (two loggers answered each episode request, an episode held the other
    rig's messages). The second is refused, naming the running launcher, and starts
    nothing; `--set rig.prefix=...`, the way out it names, runs it beside the first."""
    first_config = write_launch(
        tmp_path,
        prefix,
        zenoh_loopback,
        [{"name": "napper", "command": sleeper(tmp_path / "first.ran")}],
    )
    first = launches(tmp_path, first_config, tag="first")
    wait_for(
        "the first rig running", lambda: "napper running" in first.stdout(), procs=(first.proc,)
    )
    second_config = write_launch(
        tmp_path,
        prefix,
        zenoh_loopback,
        [{"name": "napper", "command": sleeper(tmp_path / "second.ran")}],
    )
    second = launches(tmp_path, second_config, tag="second")
    assert second.wait(timeout=30) == 2, second.stdout() + second.stderr()
    err = second.stderr()
    assert f"rig {prefix!r} is already running" in err, err
    assert f"launcher on machine {HERE!r} (pid {first.proc.pid})" in err, err  # whose
    assert "--set rig.prefix=" in err, err
    assert "starting pid" not in second.stdout(), second.stdout()
    assert not (tmp_path / "second.ran").exists()  # nothing of it ran, not even briefly
    assert first.proc.poll() is None and "napper stopped" not in first.stdout()
    # The way out: a prefix of its own.
    third = launches(tmp_path, second_config, "--set", f"rig.prefix={prefix}_2", tag="third")
    wait_for(
        "the rig on its own prefix", lambda: "napper running" in third.stdout(), procs=(third.proc,)
    )
    for launch in (third, first):
        launch.proc.send_signal(signal.SIGINT)
        assert launch.wait(timeout=30) == 0, launch.stdout() + launch.stderr()


@pytest.mark.slow
def test_an_agent_refuses_a_launcher_other_than_the_live_one_it_runs_for(
    tmp_path, zenoh_loopback, prefix, agent_factory, launches
):
    """An agent whose processes belong to a live launcher of the rig takes no process
    from another launcher (the same name or another): that one would join the first's
    rig. The refusal names the launcher it runs for."""
    agent, _config, first, _pid = napper_on_m1(
        tmp_path, prefix, zenoh_loopback, agent_factory, launches
    )
    bus = bus_seeing_the_agent(prefix, zenoh_loopback)
    try:
        for process in ("napper", "another"):
            request = ProcessLaunch(
                process=process, command=sleeper(tmp_path / "ran"), launcher="elsewhere-4242-abcdef"
            )
            reply = ask(bus, "launch", encode(request))
            assert not reply.ok, reply
            assert f"launcher on machine {HERE!r} (pid {first.proc.pid})" in reply.message, reply
            assert "--set rig.prefix=" in reply.message, reply
    finally:
        bus.close()
    assert "m1/napper running" in first.stdout() and "m1/napper stopped" not in first.stdout()
    assert agent.proc.poll() is None
