"""Two machines in one box: network namespaces A and B joined by a veth pair, an agent in
each, one launch. The sim robot and its camera run in B; the logger, mapper and scripted
input in A. The rig is `network: lan` with usrpwd credentials: in peer mode Zenoh's
default topology (multicast scouting), each process holding the rig's users file; in
client mode through `teledemo router --users`. The namespaces' only route is the veth
pair, so no packet leaves them."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader

from .conftest import LAUNCH
from .harness import Output, cli_argv, spawn, stop_processes

pytestmark = pytest.mark.slow  # every test here starts processes

HOLD_S = 20.0  # the scripted operator holds the cube this long: the episode spans the test
CAMERA = "/camera/front"


def two_machine_launch(tmp_path: Path, prefix: str, zenoh_section: dict) -> Path:
    data = yaml.safe_load(LAUNCH.read_text())
    data["rig"]["prefix"] = prefix
    data["network"] = "lan"
    data["zenoh"] = zenoh_section
    data["processes"] = [
        {"name": "logger", "machine": "A", "restart": "always"},
        {"name": "monitor", "machine": "A"},
        {"name": "sim_robot", "machine": "B"},
        {"name": "camera_front", "module": "cameras", "machine": "B"},
        {"name": "mapper", "machine": "A"},
        {"name": "input", "machine": "A", "shutdown_on_exit": True},
    ]
    data.pop("camera_wrist")
    # 320x240: the rig, two agents and the test share 2 cores; the rate is what is judged.
    data["camera_front"]["cameras"][0].update(width=320, height=240)
    data["monitor"] = {"log_interval_s": 60}
    data["input"]["device"] = "scripted"
    data["input"]["scripted"].update(
        episodes=1, hold_s=HOLD_S, wait_for=["robot/state", "episode/status", "camera/front"]
    )
    path = tmp_path / "two_machines.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def camera_frames(path: Path) -> tuple[list[tuple[int, int]], int, dict]:
    """(stamp_ns, seq) of every front camera frame, the first camera or state stamp (the
    sync report's time zero), and the episode metadata."""
    frames, first_state = [], None
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for _schema, channel, message in reader.iter_messages(topics=[CAMERA, "/robot/state"]):
            if channel.topic == CAMERA:
                frames.append((message.publish_time, message.sequence))
            elif first_state is None or message.publish_time < first_state:
                first_state = message.publish_time
    frames.sort()
    return frames, min(frames[0][0], first_state or frames[0][0]), meta


@pytest.mark.parametrize("mode", ["peer", "client"])
def test_two_machines_restart_agent_loss_and_a_cut_link(machines, tmp_path, prefix, mode):
    """peer: Zenoh's default, multicast scouting over the veth. client: no multicast, every
    session connects to `teledemo router` in A by its explicit endpoint."""
    router = None
    users = tmp_path / "users.txt"
    users.write_text("rig:s3cret\n")
    usrpwd = {"user": "rig", "password": "s3cret"}
    section: dict = {"transport": {"auth": {"usrpwd": {**usrpwd, "dictionary_file": str(users)}}}}
    if mode == "client":
        endpoint = f"tcp/{machines.addresses[0]}:7447"
        router = spawn(
            machines.cmd(0, cli_argv("router", "--listen", endpoint, "--users", str(users)))
        )
        assert "router: listening on" in router.stdout.readline()
        section = {
            "mode": "client",
            "connect": {"endpoints": [endpoint]},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"auth": {"usrpwd": usrpwd}},
        }
    launch_file = two_machine_launch(tmp_path, prefix, section)
    data = tmp_path / "data"
    conf = ["--config", str(launch_file)]
    agents = [
        spawn(machines.cmd(0, cli_argv("agent", "--machine", "A", *conf))),
        spawn(machines.cmd(1, cli_argv("agent", "--machine", "B", *conf))),
    ]
    agent_out = [Output(a) for a in agents]
    launcher = spawn(
        machines.cmd(
            0,
            cli_argv(
                "launch",
                str(launch_file),
                "--data",
                str(data),
                "--machine",
                "ctl",
                "--agent-timeout",
                "30",
            ),
        )
    )
    out = Output(launcher)
    try:
        # B's frames reach A's logger: the episode starts once A has seen camera/front.
        i, _ = out.wait(r"A/logger +\| INFO recording episode 0", 90)
        t_record = time.time_ns()
        _, cam = out.wait(r"launch +\| B/camera_front running pid (\d+)", 5)
        time.sleep(3.0)
        os.kill(int(cam.group(1)), signal.SIGKILL)  # pids are global across namespaces
        t_kill = time.time_ns()
        j, _ = out.wait(r"B/camera_front restarting exited with -9", 15, after=i)
        k, back = out.wait(r"B/camera_front running pid (\d+)", 30, after=j)
        assert back.group(1) != cam.group(1)
        # The monitor in A saw it die and come back on B, by its liveliness token.
        d, _ = out.wait(r"A/monitor +\| WARNING process camera_front on B died", 15, after=i)
        out.wait(r"A/monitor +\| INFO process camera_front on B is back", 15, after=d)
        time.sleep(3.0)

        machines.link(False)  # pull B's cable for 5 s
        t_cut = time.time_ns()
        time.sleep(5.0)
        machines.link(True)
        t_mend = time.time_ns()

        # Both sides carry on by themselves: the episode ends as scripted and is saved.
        out.wait(r"A/logger +\| INFO saved episode 0", HOLD_S + 60, after=k)
        (path,) = data.glob("episode_*.mcap")

        # B's agent stops its processes and leaves; the launcher in A reports it gone. (On
        # CI once, nothing from B reached the launcher after this, though B's data had
        # reached the logger after the cut: B's own output is the witness of what B did.)
        agents[1].send_signal(signal.SIGTERM)
        agent_out[1].wait(r"agent INFO sim_robot stopped", 45)  # the last of B's two
        out.wait(r"launch +\| agent on B is gone", 30)
        launcher.send_signal(signal.SIGINT)
        assert launcher.wait(timeout=60) == 0, out.text[-3000:]
    except BaseException:
        # Shown with the failure: where each agent and the launcher were (faulthandler's
        # dump on SIGUSR1), and what the agents said.
        for proc in [launcher, *agents]:
            if proc.poll() is None:
                proc.send_signal(signal.SIGUSR1)
        time.sleep(1.0)
        print(f"--- launcher ---\n{out.text[-3000:]}")
        for name, agent in zip("AB", agent_out, strict=True):
            print(f"--- agent {name} ---\n{agent.text[-8000:]}")
        raise
    finally:
        stop_processes([launcher, *agents, *([router] if router else [])])

    frames, t0, meta = camera_frames(path)
    episode = meta["episode"]
    sync = json.loads(episode["sync"])["camera/front"]
    stamps = [s for s, _ in frames]

    def count(t0_ns: int, t1_ns: int) -> int:
        return sum(t0_ns <= s < t1_ns for s in stamps)

    # B's frames arrive at the expected rate while all is well (30 Hz, 2 s windows).
    assert 50 <= count(t_record + int(0.5e9), t_record + int(2.5e9)) <= 62, sync
    assert 50 <= count(t_mend + int(3e9), t_mend + int(5e9)) <= 62, sync

    # Nothing recorded before the cut is lost: each camera incarnation's seqs run without
    # a hole up to the cut (seq starts again at 1 after the restart).
    before = [(s, q) for s, q in frames if s < t_cut - int(0.3e9)]
    runs, holes = 1, 0
    for (_, prev), (_, seq) in zip(before, before[1:], strict=False):
        if seq < prev:
            runs += 1
        elif seq != prev + 1:
            holes += seq - prev - 1
    assert (runs, holes) == (2, 0), before[-5:]

    # The sync report shows both where they happened. The restart after the kill is a
    # gap in the frames. The cut link is a stall: no frame reached A while it was down;
    # TCP delivered what B's socket buffer held once it was back (late, not lost), and
    # what did not fit would be a gap.
    # (A span can start up to a few seconds late: until B's kernel socket buffer filled,
    # B's writes still succeeded, and TCP delivered those after the cut.)
    def near(spans: list, t_ns: int, longer_s: float) -> list:
        return [g for g in spans if -1 < (t0 + g[0] * 1e9 - t_ns) / 1e9 < 3 and g[1] > longer_s]

    assert near(sync["gaps"], t_kill, 0.4), (sync, t0, t_kill)
    assert near(sync["stalls"] + sync["gaps"], t_cut, 3.0), (sync, t0, t_cut)
    late = not near(sync["gaps"], t_cut, 3.0)
    if late:  # a stall with no gap: the frames of the cut came after it, and say how late
        assert sync["latency_max_ms"] > 3000, sync
    # Robot states too: those that B's socket buffer held arrived late (a stall), the rest
    # were dropped (a gap); which share is which depends on when the buffer filled.
    state = json.loads(episode["sync"])["robot/state"]
    assert near(state["stalls"] + state["gaps"], t_cut, 3.0), (state, t0, t_cut)
    assert episode["flagged"] == "true"
    reasons = json.loads(episode["flag_reasons"])
    assert any(r.startswith("camera/front: longest interval") for r in reasons), reasons
    assert any(r.startswith("robot/state: longest interval") for r in reasons), reasons
    if sync["latency_p99_ms"] > 1000:
        assert any(r.startswith("camera/front: arrived late") for r in reasons), reasons

    # The agent in B ran both of its processes and stopped them before it left.
    b_text = agent_out[1].text
    assert "camera_front stopped" in b_text and "sim_robot stopped" in b_text, b_text[-2000:]
