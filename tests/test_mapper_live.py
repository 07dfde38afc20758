"""The mapper process on a real bus: event-driven commands, input stamps, live tuning."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from teledemo.common.bus import Bus, PubMaster, SubMaster
from teledemo.common.episode_client import Answerer
from teledemo.schemas import EpisodeControl, EpisodeReply, InputState, RobotCommand, topics

from .conftest import LAUNCH, process_cmd, zenoh_override

pytestmark = pytest.mark.slow  # every test here starts processes


def test_live_scale_change_and_input_stamps(zenoh_loopback, prefix):
    sets = ["--set", f"rig.prefix={prefix}", "--set", zenoh_override(zenoh_loopback)]
    mapper = subprocess.Popen(
        process_cmd(
            "mapper", *sets, "--set", "mapper.smoothing=none", "--set", "mapper.pos_scale=0.3"
        ),
        stderr=subprocess.PIPE,
        text=True,
    )
    bus = Bus("keyboard", prefix, zenoh_loopback)
    pm = PubMaster(bus)
    sm = SubMaster(bus, [], queued=[topics.ROBOT_COMMAND])
    controls: list[EpisodeControl] = []

    def logger(req: EpisodeControl, _recv_ns: int) -> EpisodeReply:  # stands in for one
        controls.append(req)
        return EpisodeReply(request_id=req.request_id, action=req.action, result="ok")

    requests = Answerer(bus, topics.EPISODE_REQUEST, logger)

    def command_for(state: InputState, timeout: float = 10.0) -> RobotCommand:
        deadline = time.monotonic() + timeout
        sent = pm.send("input/keyboard", state)
        while time.monotonic() < deadline:
            sm.update(timeout=0.05)
            requests.answer()
            found = None
            for _t, _r, msg in sm.drain():
                if isinstance(msg, RobotCommand) and msg.input_stamp_ns == sent.stamp_ns:
                    found = msg
            if found is not None:
                return found
        raise AssertionError("no command carried the input's stamp")

    try:
        # The mapper commands at its least rate from the start: its first command says it
        # is subscribed (a fixed wait was too short when other work held the CPU).
        deadline = time.monotonic() + 30
        while not any(isinstance(m, RobotCommand) for _t, _r, m in sm.drain()):
            assert time.monotonic() < deadline, "the mapper sent no command"
            sm.update(timeout=0.05)
        cmd = command_for(InputState(device="keyboard", axes={"x": 1.0}))
        assert cmd.ee_velocity[0] == pytest.approx(0.3)
        tune = subprocess.run(
            [
                sys.executable,
                "-m",
                "teledemo.tools.cli",
                "tune",
                "pos_scale=0.1",
                "--config",
                str(LAUNCH),
                *sets,
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert tune.returncode == 0, tune.stderr
        assert "pos_scale=0.1" in tune.stdout
        cmd = command_for(InputState(device="keyboard", axes={"x": 1.0}))
        assert cmd.ee_velocity[0] == pytest.approx(0.1)
        # One press is one event however many states repeat it. Then another button's
        # press: its event, on the same topic from the same publisher, comes after any
        # the repeats made, so once it is here nothing from them is still on the way.
        for _ in range(5):
            command_for(InputState(device="keyboard", buttons={"episode_toggle": True}))
        command_for(InputState(device="keyboard", buttons={"episode_discard": True}))
        deadline = time.monotonic() + 10
        while "discard" not in [e.action for e in controls]:
            assert time.monotonic() < deadline, f"no discard event: {controls}"
            sm.update(timeout=0.05)
            requests.answer()
        assert [e.action for e in controls] == ["toggle", "discard"]
    finally:
        mapper.terminate()
        _, err = mapper.communicate(timeout=20)
        bus.close()
    assert "params changed by tune: {'pos_scale': 0.1}" in err
