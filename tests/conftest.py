"""Shared fixtures. Every Zenoh session in these tests talks over loopback only: a router
session listening on 127.0.0.1, peers that find each other through it, multicast off."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from teledemo.common.bus import zenoh_config
from teledemo.common.netns import NetnsError, NetnsPair

pytest_plugins = ["tests.process_starts", "tests.recordings"]

REPO = Path(__file__).resolve().parent.parent
LAUNCH = REPO / "launch.yaml"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def loopback_router() -> Iterator[dict]:
    """A Zenoh router on 127.0.0.1 while the block runs; yields the `zenoh:` section that
    connects to it. For fixtures of a wider scope than `zenoh_loopback`'s."""
    port = free_port()
    router = zenoh.open(
        zenoh_config(
            {
                "mode": "router",
                "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                "scouting": {"multicast": {"enabled": False}},
            }
        )
    )
    # Peers that meet through the router (gossip) and then talk to each other directly,
    # each listening on a loopback port of its own: the default peer topology, minus
    # multicast, so no packet leaves 127.0.0.1.
    try:
        yield {
            "mode": "peer",
            "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
            "listen": {"endpoints": ["tcp/127.0.0.1:0"]},
            "scouting": {"multicast": {"enabled": False}},
        }
    finally:
        router.close()


@pytest.fixture
def zenoh_loopback() -> Iterator[dict]:
    """A Zenoh router on 127.0.0.1; yields the `zenoh:` section that connects to it."""
    with loopback_router() as section:
        yield section


def zenoh_override(section: dict) -> str:
    return "zenoh=" + json.dumps(section)


def camera_rate_overrides(hz: float) -> list[str]:
    """`--set` arguments that run launch.yaml's two sim cameras at `hz`."""
    return [
        a for cam in ("front", "wrist") for a in ("--set", f"camera_{cam}.cameras.0.rate_hz={hz}")
    ]


@pytest.fixture
def prefix(request) -> str:
    """A rig prefix of this test's own, so no two tests hear each other."""
    return f"teledemo/test/{request.node.name[:40]}_{os.getpid()}"


@pytest.fixture
def xvfb():
    """A real X server on a free display; yields its DISPLAY value."""
    if not shutil.which("Xvfb") or not shutil.which("xdotool"):
        pytest.fail("Xvfb and xdotool are needed (apt-get install xvfb xdotool)")
    for num in range(90, 120):
        if not Path(f"/tmp/.X11-unix/X{num}").exists() and not Path(f"/tmp/.X{num}-lock").exists():
            break
    display = f":{num}"
    proc = subprocess.Popen(
        ["Xvfb", display, "-screen", "0", "640x480x24", "-nolisten", "tcp"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 10
    while not Path(f"/tmp/.X11-unix/X{num}").exists():
        if time.monotonic() > deadline or proc.poll() is not None:
            proc.kill()
            pytest.fail(f"Xvfb {display} did not start")
        time.sleep(0.05)
    yield display
    proc.terminate()
    proc.wait(timeout=5)


@pytest.fixture
def machines():
    """Two network namespaces joined by a veth pair (common/netns.py). As root, where they
    can be made, failing to make them is a failure, not a skip."""
    try:
        pair = NetnsPair(f"td{os.getpid() % 100000}")
    except NetnsError as exc:
        if os.geteuid() == 0:
            pytest.fail(f"network namespaces cannot be made, as root: {exc}")
        pytest.skip(f"network namespaces cannot be made here: {exc}")
    yield pair
    pair.close()


def process_cmd(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", f"teledemo.processes.{module}", "--config", str(LAUNCH), *args]


# Emulated SO-101 arms on ptys and their LeRobot calibration files, for any test to name.
from tests.servo_rig import calibration_dir, emulated_follower, emulated_leader  # noqa: E402, F401
