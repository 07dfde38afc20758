"""teledemo serve: a checkpoint served by LeRobot's own policy server (`lerobot-policy-server`,
LeRobot 0.7 and newer), for a rig whose policy device names it (`policy.server`).

The server needs its contract stated: the observation features with their names, the
action's names, the fps and a semantics string. This command writes them from the
checkpoint's files (common/policy_server.py) into a server config, then runs
`lerobot-policy-server --config_path` on it in this process's place, so Ctrl-C and
SIGTERM reach the server. Inference, with the checkpoint's normalizers, runs where the
server runs (a machine with a GPU: `--torch-device cuda`); the rig sends observations
and plays the chunks it gets back. `--print` writes the config and shows the command,
running nothing."""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import tempfile
from pathlib import Path

from teledemo.common import lerobot_adapter, lerobot_policy, policy_features, policy_server

DEFAULT_LISTEN = "tcp/127.0.0.1:7450"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "checkpoint", help="a LeRobot checkpoint folder (.../checkpoints/last/pretrained_model)"
    )
    parser.add_argument(
        "--deployment", required=True, help="the name the rig asks for (policy.server)"
    )
    parser.add_argument(
        "--listen",
        action="append",
        default=[],
        help=f"a Zenoh endpoint to listen on (repeatable; default {DEFAULT_LISTEN}; "
        "tcp/0.0.0.0:7450 for other machines)",
    )
    parser.add_argument("--torch-device", default="cpu", help="where inference runs (cpu, cuda)")
    parser.add_argument(
        "--config-out", help="where to write the server config (default: a temporary file)"
    )
    parser.add_argument(
        "--print", action="store_true", help="write the config, print the command, run nothing"
    )


def server_argv(config_file: Path) -> list[str]:
    return [sys.executable, "-m", "lerobot.scripts.lerobot_policy_server",
            f"--config_path={config_file}"]  # fmt: skip


def run(args: argparse.Namespace) -> int:
    try:
        import lerobot.remote_inference  # noqa: F401
    except ImportError:
        print(
            f"error: teledemo serve needs LeRobot {policy_server.SERVER_MIN_VERSION} or newer "
            f"(lerobot-policy-server); this is LeRobot {lerobot_adapter.version()}",
            file=sys.stderr,
        )
        return 2
    try:
        checkpoint = lerobot_policy.read_checkpoint(Path(args.checkpoint))
    except lerobot_policy.PolicyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    saved = policy_features.read_features(checkpoint.path)
    config = policy_server.server_config(
        checkpoint,
        args.deployment,
        args.listen or [DEFAULT_LISTEN],
        args.torch_device,
        robot_type=saved.get("robot_type", ""),
    )
    if args.config_out:
        config_file = Path(args.config_out)
    else:  # not inside the checkpoint: the server hashes every file there
        config_file = Path(tempfile.mkdtemp(prefix="teledemo-serve-")) / "server.json"
    config_file.write_text(json.dumps(config, indent=1))
    argv = server_argv(config_file)
    print(f"serve: {args.deployment} on {', '.join(config['zenoh']['listen_endpoints'])} "
          f"({config_file})", file=sys.stderr)  # fmt: skip
    if args.print:
        print(shlex.join(argv))
        return 0
    env = {**os.environ, "HF_HUB_OFFLINE": os.environ.get("HF_HUB_OFFLINE", "1")}
    os.execve(argv[0], argv, env)  # the server in this process's place: signals reach it
    return 0  # not reached
