"""Who can reach a rig. A default rig (network: local) in one network namespace is found
by its own processes and tools with no flags, and by nothing in the other namespace; a
`network: lan` rig with credentials works across them, and only for who has them; a
`lan` rig without credentials is refused unless allow_unauthenticated, which warns."""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml
import zenoh
from mcap.reader import make_reader

from teledemo.common.bus import Bus, PubMaster, SubMaster
from teledemo.common.config import ConfigError, load_launch
from teledemo.common.network import MEETING_PORTS
from teledemo.schemas import topics

from .conftest import LAUNCH, REPO
from .test_logger import ask, frame, frames_in, start_logger, stop_logger, wait_status

CLI = [sys.executable, "-m", "teledemo.tools.cli"]
LISTENER = [sys.executable, "-m", "tests.bus_listener"]
ENV = dict(os.environ, MUJOCO_GL="egl", PYTHONUNBUFFERED="1")


class Proc:
    """A process in a namespace; its output lines are read on a thread."""

    def __init__(self, argv: list[str]) -> None:
        self.proc = subprocess.Popen(
            argv, cwd=REPO, env=ENV, text=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
        )
        self.lines: list[str] = []
        self._new: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self._new.put(line.rstrip("\n"))

    def _take(self, timeout: float) -> None:
        try:
            self.lines.append(self._new.get(timeout=timeout))
        except queue.Empty:
            pass
        while not self._new.empty():
            self.lines.append(self._new.get())

    def wait_for(self, pattern: str, timeout: float) -> re.Match:
        deadline = time.monotonic() + timeout
        while True:
            for line in self.lines:
                found = re.search(pattern, line)
                if found:
                    return found
            if time.monotonic() > deadline or (self.proc.poll() is not None and self._new.empty()):
                pytest.fail(f"no line matching {pattern!r}:\n" + "\n".join(self.lines[-30:]))
            self._take(0.1)

    def count(self) -> int:
        """The listener's last `count N`."""
        self._take(0.0)
        counts = [int(m.group(1)) for line in self.lines if (m := re.match(r"count (\d+)", line))]
        return counts[-1] if counts else 0

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def wait_count(listener: Proc, timeout: float) -> int:
    deadline = time.monotonic() + timeout
    while listener.count() == 0:
        if time.monotonic() > deadline:
            pytest.fail("the listener heard nothing:\n" + "\n".join(listener.lines[-30:]))
        time.sleep(0.1)
    return listener.count()


def sockets(machines, side: int, kind: str) -> list[tuple[str, int, str]]:
    """(address, port, process) of every listening TCP (`-t`) or open UDP (`-u`) socket
    in that namespace, from `ss`."""
    ss = subprocess.run(
        machines.cmd(side, ["ss", "-Hanp", kind]), capture_output=True, text=True, check=True
    )
    out = []
    for line in ss.stdout.splitlines():
        fields = line.split()
        if kind == "-t" and fields[0] != "LISTEN":
            continue
        address, _, port = fields[3].rpartition(":")
        out.append((address.strip("[]"), int(port), " ".join(fields[5:])))
    return out


def connects_from(machines, side: int, address: str, port: int) -> bool:
    """Whether a TCP connection from that namespace to address:port is accepted."""
    probe = (
        "import socket, sys\n"
        "try:\n"
        f"    socket.create_connection(({address!r}, {port}), timeout=3).close()\n"
        "except OSError:\n"
        "    sys.exit(1)\n"
    )
    return subprocess.run(machines.cmd(side, [sys.executable, "-c", probe])).returncode == 0


@pytest.mark.slow
def test_a_default_rig_is_reachable_from_its_own_machine_only(machines):
    """The rig of launch.yaml as shipped, with no flags at all (a fresh namespace holds no
    other rig), in namespace a: a listener started first, the sim robot, the mapper, then
    `teledemo tune`. Namespace b has a route to a, multicast included, and runs a Zenoh
    session with Zenoh's own defaults: the most a stranger on the LAN would do."""
    a, b = 0, 1
    procs: list[Proc] = []

    def start(side: int, argv: list[str]) -> Proc:
        procs.append(Proc(machines.cmd(side, argv)))
        return procs[-1]

    try:
        first = start(a, [*LISTENER, "teledemo/default/robot/state", "launch"])
        first.wait_for("^ready", 20)
        intruder = start(b, [*LISTENER, "**", "zenoh", "{}"])
        intruder.wait_for("^ready", 20)
        start(a, [sys.executable, "-m", "teledemo.processes.sim_robot"])
        start(a, [sys.executable, "-m", "teledemo.processes.mapper"])
        wait_count(first, 60)  # the rig's own processes found each other
        tune = subprocess.run(
            machines.cmd(a, [*CLI, "tune", "pos_scale=0.2", "--timeout", "30"]),
            cwd=REPO,
            env=ENV,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert tune.returncode == 0, tune.stdout + tune.stderr
        assert "pos_scale" in tune.stdout, tune.stdout

        # Every listening socket in a is on loopback, and none is reachable from b.
        listening = sockets(machines, a, "-t")
        assert listening, "ss shows no listening socket in namespace a"
        exposed = [s for s in listening if s[0] not in ("127.0.0.1", "::1")]
        assert not exposed, exposed
        reachable = [
            p
            for _addr, p, _who in listening
            if connects_from(machines, b, machines.addresses[a], p)
        ]
        assert not reachable, (reachable, listening)
        # No UDP socket: no scouting socket that a datagram from b could steer.
        assert not sockets(machines, a, "-u"), sockets(machines, a, "-u")
        # The intruder has been up for all of it, and still hears nothing while the rig
        # talks on (the listener's count grows).
        heard = first.count()
        deadline = time.monotonic() + 3.0
        while first.count() < heard + 30 and time.monotonic() < deadline + 5:
            time.sleep(0.1)
        assert first.count() >= heard + 30, first.lines[-5:]
        assert intruder.count() == 0, intruder.lines[-5:]

        # The first listener holds the first meeting port; after it exits, a process
        # started later still finds the rig.
        meeting = [who for _addr, p, who in listening if p == MEETING_PORTS[0]]
        assert len(meeting) == 1 and f"pid={first.proc.pid}," in meeting[0], listening
        first.stop()
        later = start(a, [*LISTENER, "teledemo/default/robot/state", "launch"])
        wait_count(later, 30)
        assert intruder.count() == 0, intruder.lines[-5:]
    finally:
        for proc in reversed(procs):
            proc.stop()


def lan_sets(users: str | None, user: str = "rig", password: str = "s3cret") -> list[str]:
    """`--set`s for a lan rig of peers with Zenoh's defaults (multicast scouting over the
    veth), each admitting only the users of `users` and presenting one of them."""
    auth = {"usrpwd": {"user": user, "password": password}}
    if users:
        auth["usrpwd"]["dictionary_file"] = users
    return ["--set", "network=lan", "--set", "zenoh=" + json.dumps({"transport": {"auth": auth}})]


@pytest.mark.slow
def test_a_lan_rig_with_credentials_works_across_namespaces_for_who_has_them(machines, tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("rig:s3cret\n")
    a, b = 0, 1
    procs: list[Proc] = []

    def start(side: int, argv: list[str]) -> Proc:
        procs.append(Proc(machines.cmd(side, argv)))
        return procs[-1]

    state = "teledemo/default/robot/state"
    try:
        intruder = start(b, [*LISTENER, "**", "zenoh", "{}"])
        # A stranger who guessed the user name: it has no copy of the rig's users file.
        wrong = start(b, [*LISTENER, state, "launch", *lan_sets(None, password="nope")])
        start(a, [sys.executable, "-m", "teledemo.processes.sim_robot", *lan_sets(str(users))])
        member = start(b, [*LISTENER, state, "launch", *lan_sets(str(users))])
        heard = wait_count(member, 60)  # across the veth, authenticated
        deadline = time.monotonic() + 10
        while member.count() < heard + 60 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert member.count() >= heard + 60, member.lines[-5:]  # 2 s more of robot/state
        wrong.wait_for("^ready", 5)
        assert wrong.count() == 0, wrong.lines[-5:]
        assert intruder.count() == 0, intruder.lines[-5:]
        # It is reachable from b: the robot listens beyond loopback, as a lan rig does.
        assert [s for s in sockets(machines, a, "-t") if s[0] not in ("127.0.0.1", "::1")]
    finally:
        for proc in reversed(procs):
            proc.stop()


@pytest.mark.slow
def test_a_lan_rig_needs_credentials_or_says_it_is_open(tmp_path, zenoh_loopback, prefix):
    """Refused with the keys named; allowed with allow_unauthenticated: true, and then
    every process (the launcher and the mapper here) warns once."""
    with pytest.raises(ConfigError) as refused:
        load_launch(LAUNCH, ["network=lan"])
    for key in (
        "network: lan",
        "zenoh.transport.auth.usrpwd",
        "enable_mtls",
        "allow_unauthenticated: true",
    ):
        assert key in str(refused.value), refused.value
    rig = {
        "rig": {"prefix": prefix},
        "network": "lan",
        "allow_unauthenticated": True,
        "zenoh": zenoh_loopback,
        "processes": [{"name": "mapper"}],
    }
    path = tmp_path / "open.yaml"
    path.write_text(yaml.safe_dump(rig))
    run = subprocess.run(
        [*CLI, "launch", str(path), "--duration", "4"],
        cwd=REPO,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    warning = "ANYONE on the network can join this rig"
    assert run.stderr.count(warning) == 1, run.stderr
    mapper_lines = [line for line in run.stdout.splitlines() if "/mapper" in line]
    assert sum(warning in line for line in mapper_lines) == 1, run.stdout


@pytest.mark.parametrize(
    ("zenoh", "message"),
    [
        ({"listen": {"endpoints": ["tcp/0.0.0.0:7447"]}}, "tcp/0.0.0.0:7447 is not loopback"),
        ({"connect/endpoints": ["tcp/10.0.0.5:7447"]}, "tcp/10.0.0.5:7447 is not loopback"),
        ({"scouting": {"multicast": {"enabled": True}}}, "multicast.enabled: true"),
    ],
)
def test_a_local_rig_refuses_zenoh_keys_that_reach_other_machines(zenoh, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        load_launch(LAUNCH, ["zenoh=" + json.dumps(zenoh)])


def test_a_local_rig_keeps_loopback_zenoh_keys_as_given(zenoh_loopback):
    launch = load_launch(LAUNCH, ["zenoh=" + json.dumps(zenoh_loopback)])
    assert launch.zenoh == zenoh_loopback


TLS = {
    "root_ca_certificate": "ca.pem",
    "connect_certificate": "c.pem",
    "connect_private_key": "c.key",
}


@pytest.mark.parametrize(
    ("zenoh", "refused"),
    [
        ({"transport/auth/usrpwd/user": "rig", "transport/auth/usrpwd/password": "x"}, ""),
        (
            {"transport": {"auth": {"usrpwd": {"user": "rig"}}}},
            "no transport.auth.usrpwd user and password",
        ),
        (
            {"transport": {"link": {"tls": TLS}}},
            "nor transport.link.tls.enable_mtls",
        ),  # TLS, but not mutual
        (
            {
                "mode": "client",
                "connect": {"endpoints": ["tls/10.0.0.5:7447"]},
                "transport": {"link": {"tls": {**TLS, "enable_mtls": True}}},
            },
            "",
        ),
        (
            {
                "mode": "client",
                "connect": {"endpoints": ["tcp/10.0.0.5:7447"]},
                "transport": {"link": {"tls": {**TLS, "enable_mtls": True}}},
            },
            "tcp/10.0.0.5:7447 in zenoh.listen or zenoh.connect is not tls/",
        ),
        (
            {"transport": {"link": {"tls": {**TLS, "enable_mtls": True}}}},
            "zenoh.listen.endpoints is unset",
        ),
        (
            {
                "listen": {"endpoints": ["tls/0.0.0.0:7447"]},
                "transport": {"link": {"tls": {**TLS, "enable_mtls": True}}},
            },
            "zenoh.scouting.multicast is on",
        ),
    ],
)
def test_what_counts_as_credentials_on_a_lan_rig(zenoh, refused):
    sets = ["network=lan", "zenoh=" + json.dumps(zenoh)]
    if not refused:
        assert load_launch(LAUNCH, sets).zenoh == zenoh
        return
    with pytest.raises(ConfigError, match=re.escape(refused)):
        load_launch(LAUNCH, sets)


@pytest.mark.slow
def test_client_mode_through_our_own_router(tmp_path):
    """Multicast off, explicit endpoints: `teledemo router` joins a logger and a tester
    that are both Zenoh clients, and an episode is recorded through it."""
    import sys

    from .conftest import free_port

    port = free_port()
    router = subprocess.Popen(
        [sys.executable, "-m", "teledemo.tools.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert "router: listening on" in router.stdout.readline()
        client = {
            "mode": "client",
            "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
            "scouting": {"multicast": {"enabled": False}},
        }
        proc, bus, pm, sm = start_logger(tmp_path, client, "teledemo/test/client_mode")
        ask(pm, "start")
        _, rec = wait_status(sm, "recording")
        now = time.time_ns()
        for i in range(5):
            pm.send(topics.camera_topic("front"), frame(now + i, i))
        ask(pm, "stop")
        _, saved = wait_status(sm, "saved", index=rec.episode_index)
        assert frames_in(Path(saved.path)) == [1, 2, 3, 4, 5]
        stop_logger(proc, bus, tmp_path)
    finally:
        router.terminate()
        assert router.wait(timeout=20) == 0


@pytest.mark.slow
def test_without_the_credentials_a_peer_cannot_publish(tmp_path):
    """Zenoh usrpwd auth through `teledemo router --users`: the rig's processes carry the
    credentials in their `zenoh:` section; a session without them, or with a wrong
    password, is refused. A peer with a wrong password still gets a session (peers keep
    trying to connect): it publishes valid robot commands, and none reaches the rig or the
    recording, while the same commands from an authenticated session do."""
    import json
    import sys

    from teledemo.common.bus import zenoh_config
    from teledemo.schemas import RobotCommand

    from .conftest import free_port

    port = free_port()
    users = tmp_path / "users.txt"
    users.write_text("rig:s3cret\n")
    router = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "teledemo.tools.cli",
            "router",
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--users",
            str(users),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )

    def client(user: str | None, password: str = "") -> dict:
        section = {
            "mode": "client",
            "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
            "scouting": {"multicast": {"enabled": False}},
        }
        if user:
            section["transport"] = {"auth": {"usrpwd": {"user": user, "password": password}}}
        return section

    prefix = "teledemo/test/auth"
    try:
        assert "router: listening on" in router.stdout.readline()
        data = tmp_path / "data"
        data.mkdir()
        proc, bus, pm, sm = start_logger(data, client("rig", "s3cret"), prefix)
        try:
            commands = SubMaster(bus, [], queued=[topics.ROBOT_COMMAND])
            for section in (client(None), client("rig", "wrong"), client("intruder", "s3cret")):
                with pytest.raises(zenoh.ZError):
                    zenoh.open(zenoh_config(section))
            good = zenoh.open(zenoh_config(client("rig", "s3cret")))  # the control: it works
            time.sleep(0.5)
            good.put(f"{prefix}/{topics.ROBOT_COMMAND}", b"not even msgpack")
            deadline = time.monotonic() + 5
            while not commands.stats[topics.ROBOT_COMMAND].invalid and time.monotonic() < deadline:
                commands.update(timeout=0.1)
            assert commands.stats[topics.ROBOT_COMMAND].invalid == 1  # it arrived (and was refused)
            good.close()

            intruder = Bus("intruder", prefix, {**client("rig", "wrong"), "mode": "peer"})
            operator = Bus("operator", prefix, client("rig", "s3cret"))
            rec = ask(pm, "start")  # the authenticated rig works through the router
            assert rec.result == "ok", rec
            commands.drain()
            heard: list[RobotCommand] = []
            deadline = time.monotonic() + 15
            # Both publish the same valid command, interleaved, until the operator's have
            # arrived: the intruder's, sent alongside, would have arrived with them.
            intruder_pm, operator_pm = PubMaster(intruder), PubMaster(operator)
            while sum(c.src == "operator" for c in heard) < 20:
                assert time.monotonic() < deadline, (
                    f"the operator's commands did not arrive: {heard}"
                )
                for sender in (intruder_pm, operator_pm):
                    sender.send(topics.ROBOT_COMMAND, RobotCommand(mode="ee_velocity", gripper=0.5))
                commands.update(timeout=0.05)
                heard += [m for _t, _r, m in commands.drain() if isinstance(m, RobotCommand)]
            assert {c.src for c in heard} == {"operator"}
            ask(pm, "stop")
            _, saved = wait_status(sm, "saved", index=rec.episode_index)
            with open(saved.path, "rb") as f:
                recorded = [
                    json.loads(m.data)["src"]
                    for _s, c, m in make_reader(f).iter_messages()
                    if c.topic == "/robot/command"
                ]
            assert recorded.count("operator") >= 20 and set(recorded) == {"operator"}
        finally:
            stop_logger(proc, bus, data)  # closes the tester bus and its subscribers
    finally:
        router.terminate()
        router.wait(timeout=20)
