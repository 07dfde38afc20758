"""The policy served by LeRobot's own policy server (`teledemo serve`, which runs
`lerobot-policy-server`): under LeRobot 0.7 it answers as the checkpoint does in the rig's
process and drives the sim arm through the policy device; under 0.4.4, which has no
server, both ends say so plainly."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

from teledemo.common import lerobot_adapter

from .conftest import free_port
from .harness import (
    Output,
    cli,
    cli_argv,
    policy_rig_file,
    run_input_process,
    set_args,
    spawn,
    stop_processes,
)
from .test_policy_rig import PolicyRig

pytestmark = [pytest.mark.lerobot, pytest.mark.slow]

HAS_SERVER = tuple(int(n) for n in lerobot_adapter.version().split(".")[:2]) >= (0, 7)


def serve(checkpoint: Path, deployment: str, endpoint: str) -> subprocess.Popen:
    """`teledemo serve` on a loopback endpoint, once its deployment is warmed."""
    proc = spawn(cli_argv("serve", str(checkpoint), "--deployment", deployment,
                          "--listen", endpoint))  # fmt: skip
    try:
        Output(proc).wait(r"Deployment warmed", timeout=120)
    except BaseException:
        stop_processes([proc])
        raise
    return proc


@pytest.fixture(scope="module")
def served(tiny_checkpoint):
    """The tiny checkpoint on lerobot-policy-server, on a loopback port, ready."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = serve(tiny_checkpoint, "tiny", endpoint)
    try:
        yield endpoint, proc
    finally:
        stop_processes([proc])


@pytest.mark.skipif(not HAS_SERVER, reason="LeRobot 0.4.4 has no policy server")
def test_the_served_policy_answers_as_the_checkpoint_does_here(served, tiny_checkpoint):
    from teledemo.common import lerobot_policy, policy_server

    endpoint, _proc = served
    remote = policy_server.RemotePolicy("tiny", endpoint, timeout_s=20)
    try:
        local = lerobot_policy.Policy(lerobot_policy.read_checkpoint(tiny_checkpoint))
        assert remote.checkpoint.inputs == local.checkpoint.inputs  # names from the server
        for key in remote.checkpoint.features:
            assert remote.checkpoint.names(key) == local.checkpoint.names(key), key
        assert remote.checkpoint.fps == local.checkpoint.fps
        assert remote.identity.startswith("sha256:")
        rng = np.random.default_rng(0)
        obs = {
            key: rng.normal(size=local.checkpoint.features[key]["shape"]).astype(np.float32)
            for key in local.checkpoint.inputs
        }
        local.reset()
        remote.reset()
        steps = local.checkpoint.n_action_steps + 2  # across a chunk boundary
        ours = [local.act(obs) for _ in range(steps)]
        theirs = [remote.act(obs) for _ in range(steps)]
        np.testing.assert_allclose(np.array(theirs), np.array(ours), atol=1e-5)
    finally:
        remote.close()


@pytest.mark.skipif(not HAS_SERVER, reason="LeRobot 0.4.4 has no policy server")
def test_a_client_opens_a_new_session_when_its_server_restarts(tiny_checkpoint):
    from teledemo.common import policy_server

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = serve(tiny_checkpoint, "again", endpoint)
    remote = None
    try:
        remote = policy_server.RemotePolicy("again", endpoint, timeout_s=5)
        features = remote.checkpoint.features
        obs = {k: np.zeros(features[k]["shape"], np.float32) for k in remote.checkpoint.inputs}
        remote.reset()
        before = remote.act(obs)
        stop_processes([server])
        remote.reset()  # the session is gone: no error here
        with pytest.raises(ValueError, match="policy server again@"):
            remote.act(obs)  # a dropped step
        server = serve(tiny_checkpoint, "again", endpoint)
        np.testing.assert_allclose(remote.act(obs), before, atol=1e-5)  # a new session
    finally:
        if remote is not None:
            remote.close()
        stop_processes([server])


@pytest.mark.skipif(not HAS_SERVER, reason="LeRobot 0.4.4 has no policy server")
def test_a_rig_policy_device_drives_the_arm_from_the_policy_server(
    served, tmp_path, zenoh_loopback, prefix
):
    endpoint, _proc = served
    policy = {"policy.policy.server": "tiny", "policy.policy.endpoint": endpoint}
    rig = PolicyRig(tmp_path, zenoh_loopback, prefix, policy=policy)
    try:
        rig.wait_until("the policy in control", lambda: rig.source() == "policy", 120)
        assert rig.episodes.request("start", task="pick", timeout_s=20).ok
        rig.wait_until("30 joint-target commands", lambda: len(rig.commands) >= 30, 30)
        first = rig.states[0].joint_pos.copy()
        rig.wait_until("30 policy steps", lambda: len(rig.steps) >= 30, 30)  # 2 s at 15 fps
        assert rig.episodes.request("stop", success=True, timeout_s=20).ok
    finally:
        log = rig.close()
    targets = np.array([c.joint_target for c in rig.commands])
    assert {c.mode for c in rig.commands} == {"joint_target"}
    assert np.ptp(targets, axis=0).max() > 1e-4
    moved = np.abs(rig.states[-1].joint_pos - first).max()
    assert moved > 0.005, f"the arm moved {moved:.4f} rad\n{log[-2000:]}"
    assert {s.checkpoint for s in rig.steps} == {f"tiny@{endpoint}"}
    assert {s.weights_sha256[:7] for s in rig.steps} == {"sha256:"}


@pytest.mark.skipif(HAS_SERVER, reason="LeRobot 0.7 has the policy server: tested above")
def test_without_a_policy_server_both_ends_say_which_lerobot_has_one(
    tiny_checkpoint, tmp_path: Path, zenoh_loopback, prefix
):
    serve = cli("serve", str(tiny_checkpoint), "--deployment", "tiny", timeout=120)
    assert serve.returncode == 2
    assert "needs LeRobot 0.7 or newer" in serve.stderr and "Traceback" not in serve.stderr
    launch = policy_rig_file(tmp_path / "rig.yaml", ["policy"])
    sets = set_args({"rig.prefix": prefix, "zenoh": zenoh_loopback, "policy.policy.server": "x"})
    device = run_input_process(launch, sets)
    assert device.returncode == 2, device.stderr[-2000:]
    assert "policy.server needs LeRobot 0.7 or newer" in device.stderr
    assert "Traceback" not in device.stderr


@pytest.mark.skipif(not HAS_SERVER, reason="LeRobot 0.4.4 has no policy server")
def test_a_rig_naming_a_server_that_is_not_there_exits_naming_it(tmp_path, zenoh_loopback, prefix):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    launch = policy_rig_file(tmp_path / "rig.yaml", ["policy"])
    sets = set_args({"rig.prefix": prefix, "zenoh": zenoh_loopback,
                     "policy.policy.server": "tiny", "policy.policy.endpoint": endpoint,
                     "policy.policy.wait_for_inputs_s": 3})  # fmt: skip
    device = run_input_process(launch, sets)
    assert device.returncode == 2, device.stderr[-2000:]
    assert f"policy server tiny@{endpoint}: " in device.stderr
    assert "Traceback" not in device.stderr
