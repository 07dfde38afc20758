"""Inference on another machine: the policy process runs in network namespace B through
`teledemo agent` (as it would on a machine with a GPU), the sim robot, mapper and logger in
A. Its steps cross the veth pair, the mapper in A follows them, and the episode recorded
in A holds them, stamped as B's."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader

from .harness import POLICY_RIG, Output, cli_argv, spawn, stop_processes

pytestmark = pytest.mark.slow  # one LeRobot version is enough: the agent carries any process
RECORD_S = 4.0
"""How long the episode runs: the policy's steps in it are counted after."""


def agent_rig_file(tmp_path: Path, prefix: str, section: dict, checkpoint: Path) -> Path:
    data = yaml.safe_load(POLICY_RIG.read_text())
    data["rig"]["prefix"] = prefix
    data["network"] = "lan"
    data["zenoh"] = section
    data["processes"] = [
        {"name": "logger", "machine": "A", "restart": "always"},
        {"name": "sim_robot", "machine": "A"},
        {"name": "mapper", "machine": "A"},
        {"name": "policy", "module": "input", "machine": "B"},
    ]
    for name in ("monitor", "web", "camera_front", "camera_wrist"):
        data.pop(name, None)
    data["policy"]["policy"]["path"] = str(checkpoint)
    path = tmp_path / "policy_agent.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_the_policy_runs_on_another_machine_through_its_agent(
    machines, tiny_checkpoint, tmp_path, prefix
):
    users = tmp_path / "users.txt"
    users.write_text("rig:s3cret\n")
    usrpwd = {"user": "rig", "password": "s3cret", "dictionary_file": str(users)}
    rig = agent_rig_file(
        tmp_path, prefix, {"transport": {"auth": {"usrpwd": usrpwd}}}, tiny_checkpoint
    )
    data = tmp_path / "data"
    conf = ["--config", str(rig)]
    agents = [
        spawn(machines.cmd(0, cli_argv("agent", "--machine", "A", *conf))),
        spawn(machines.cmd(1, cli_argv("agent", "--machine", "B", *conf))),
    ]
    agent_out = [Output(a) for a in agents]
    launch = ["launch", str(rig), "--data", str(data), "--machine", "ctl", "--agent-timeout", "30"]
    launcher = spawn(machines.cmd(0, cli_argv(*launch)))
    out = Output(launcher)

    def episode(*args: str) -> None:
        argv = machines.cmd(0, cli_argv("episode", *args, *conf, "--timeout", "20"))
        done = subprocess.run(argv, capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stdout + done.stderr

    try:
        out.wait(r"B/policy running pid", 120)
        out.wait(r"A/mapper +\| .*joint-target: engaged", 180)  # B's targets reached A
        episode("start")
        time.sleep(RECORD_S)  # the episode's length; what it holds is checked below
        episode("stop", "--failure")
        out.wait(r"A/logger +\| INFO saved episode 0", 30)
        launcher.send_signal(signal.SIGINT)
        assert launcher.wait(timeout=90) == 0, out.text[-3000:]
    except BaseException:
        print(f"--- launcher ---\n{out.text[-4000:]}")
        for name, agent in zip("AB", agent_out, strict=True):
            print(f"--- agent {name} ---\n{agent.text[-4000:]}")
        raise
    finally:
        stop_processes([launcher, *agents])
    (path,) = data.glob("episode_*.mcap")
    with open(path, "rb") as f:
        reader = make_reader(f)
        machine = {
            c.topic: c.metadata.get("machine") for c in reader.get_summary().channels.values()
        }
        steps, commands = [], []
        for _s, channel, message in reader.iter_messages(topics=["/policy/step", "/robot/command"]):
            (steps if channel.topic == "/policy/step" else commands).append(
                json.loads(message.data)
            )
    assert machine["/policy/step"] == "B" and machine["/robot/state"] == "A", machine
    fps = json.loads((tiny_checkpoint / "teledemo_features.json").read_text())["fps"]
    assert len(steps) >= RECORD_S * fps / 3, f"{len(steps)} policy steps in {RECORD_S} s"
    assert all(s["inference_ms"] > 0 and "robot/state" in s["observation_age_ms"] for s in steps)
    joint = [c for c in commands if c["mode"] == "joint_target"]
    assert len(joint) >= RECORD_S * 30 / 3, f"{len(joint)} joint-target commands"
