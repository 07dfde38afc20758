"""Who can reach a rig. A default rig (network: local) in one network namespace is found
by its own processes and tools with no flags, and by nothing in the other namespace; a
`network: lan` rig with credentials works across them, and only for who has them; a
`lan` rig without credentials is refused unless allow_unauthenticated, which warns."""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time

import pytest

from teledemo.common.network import MEETING_PORTS

from .conftest import REPO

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
            cwd=REPO, env=ENV, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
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
