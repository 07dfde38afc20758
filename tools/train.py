"""teledemo train: the small-ACT recipe, run by LeRobot's own `lerobot-train` on the CPU,
offline, under LeRobot 0.4.4 or 0.7.1.

One recipe serves both versions: the policy's options are shared, and only what the
versions name differently is chosen by the installed version (0.4.4 tracks runs with
`wandb`, 0.7.1 with `trackio`, on by default and not installed). `--print` shows the
`lerobot-train` command instead of running it, for people who train elsewhere.

A checkpoint's config holds its features' types and shapes, not their names. After
training, the dataset's feature names, fps and image sizes are written beside every
checkpoint (`teledemo_features.json`), so the rig builds the same vectors."""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from teledemo.common import lerobot_adapter, policy_features

ACT_OPTIONS = {
    "policy.type": "act",
    "policy.device": "cpu",
    "policy.push_to_hub": "false",
    "policy.pretrained_backbone_weights": "null",  # the default downloads ResNet weights
    "policy.dim_model": "128",
    "policy.n_heads": "4",
    "policy.dim_feedforward": "512",
    "policy.n_encoder_layers": "2",
    "policy.n_decoder_layers": "1",
    "policy.n_vae_encoder_layers": "2",
    "batch_size": "32",
    "num_workers": "0",
    "log_freq": "100",
}
"""A small ACT that trains on two cores: about 8 steps a second on state and environment
state (LeRobot's defaults are a 512-wide model on a pretrained ResNet-18)."""

VERSION_OPTIONS = {
    (0, 4): {"wandb.enable": "false", "eval_freq": "0"},
    (0, 7): {"trackio.enable": "false", "env_eval_freq": "0"},
}
"""What the versions name differently: run tracking off, no simulated evaluation."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", help="a LeRobot dataset folder (teledemo export lerobot)")
    parser.add_argument("--out", required=True, help="training output folder (must not exist)")
    parser.add_argument("--steps", type=int, default=5000, help="training steps (default 5000)")
    parser.add_argument(
        "--chunk-s",
        type=float,
        default=1.0,
        help="the action chunk, seconds of the dataset's fps (default 1.0)",
    )
    parser.add_argument(
        "--n-action-steps",
        type=int,
        help="actions run from each chunk before the next inference (default: the whole chunk)",
    )
    parser.add_argument(
        "--save-freq", type=int, help="steps between checkpoints (default: --steps)"
    )
    parser.add_argument("--seed", type=int, default=1000, help="training seed (default 1000)")
    parser.add_argument(
        "--max-minutes",
        type=float,
        help="stop training after this long and keep the checkpoints saved by then "
        "(save often with --save-freq); default: run all --steps",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any other lerobot-train option, e.g. policy.dim_model=256 (repeatable)",
    )
    parser.add_argument(
        "--print", action="store_true", help="print the lerobot-train command, run nothing"
    )


def version_key(version: str) -> tuple[int, int]:
    """The recipe's version row for an installed LeRobot version ('0.7.1' -> (0, 7))."""
    parts = tuple(int(p) for p in version.split(".")[:2] if p.isdigit())
    rows = sorted(VERSION_OPTIONS)
    older = [r for r in rows if r <= parts]
    if not older:
        raise SystemExit(f"error: LeRobot {version} is older than {rows[0]}: not supported")
    return older[-1]


def dataset_info(root: Path) -> dict:
    info = root / "meta" / "info.json"
    if not info.exists():
        raise SystemExit(f"error: {root}: not a LeRobot dataset (no meta/info.json)")
    return json.loads(info.read_text())


def train_argv(args: argparse.Namespace, info: dict, version: str) -> list[str]:
    """The `lerobot-train` command for this dataset and version."""
    chunk = max(1, round(args.chunk_s * info["fps"]))
    steps = args.n_action_steps or chunk
    if not 1 <= steps <= chunk:
        raise SystemExit(f"error: --n-action-steps {steps}: must be 1 to the chunk's {chunk}")
    options = {
        "dataset.repo_id": f"local/{Path(args.dataset).name}",
        "dataset.root": str(Path(args.dataset).resolve()),
        "output_dir": str(Path(args.out).resolve()),
        "steps": str(args.steps),
        "save_freq": str(args.save_freq or args.steps),
        "seed": str(args.seed),
        **ACT_OPTIONS,
        "policy.chunk_size": str(chunk),
        "policy.n_action_steps": str(steps),
        **VERSION_OPTIONS[version_key(version)],
    }
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"error: --set {item!r}: expected KEY=VALUE")
        options[key.removeprefix("--")] = value
    return [sys.executable, "-m", "lerobot.scripts.lerobot_train"] + [
        f"--{k}={v}" for k, v in options.items()
    ]


def checkpoints(out: Path) -> list[Path]:
    """Every `pretrained_model` folder lerobot-train wrote under `out`, each once: its
    `checkpoints/last` is a link to the newest."""
    found = {p.resolve(): p for p in sorted(out.glob("checkpoints/*/pretrained_model"))}
    return sorted(found)


def drop_unfinished(out: Path) -> None:
    """After a stop at the time budget: a checkpoint being written when it came is
    removed, and `last` names the newest complete one (the stop may have come between a
    save and LeRobot's update of the link)."""
    folders = sorted((out / "checkpoints").glob("[0-9]*"))
    complete = [
        f
        for f in folders
        if (f / "training_state" / "training_step.json").exists()
        and (f / "pretrained_model" / "model.safetensors").exists()
    ]
    newest = complete[-1].name if complete else ""
    for folder in folders:
        if folder.name > newest:
            shutil.rmtree(folder)
    last = out / "checkpoints" / "last"
    if newest and not (last.exists() and last.resolve().name == newest):
        last.unlink(missing_ok=True)
        last.symlink_to(newest)


def trained_steps(checkpoint: Path) -> int | None:
    """The training step a checkpoint was saved at (LeRobot's training_state)."""
    state = checkpoint.parent / "training_state" / "training_step.json"
    try:
        return int(json.loads(state.read_text())["step"])
    except (OSError, ValueError, KeyError):
        return None


def run_lerobot_train(argv: list[str], env: dict, max_minutes: float | None) -> tuple[int, bool]:
    """Run lerobot-train; its exit code, and whether the time budget stopped it."""
    proc = subprocess.Popen(argv, env=env)
    try:
        return proc.wait(timeout=None if max_minutes is None else 60 * max_minutes), False
    except subprocess.TimeoutExpired:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        return proc.returncode, True


def run(args: argparse.Namespace) -> int:
    root = Path(args.dataset)
    info = dataset_info(root)
    version = lerobot_adapter.version()
    argv = train_argv(args, info, version)
    env = dict(os.environ, HF_HUB_OFFLINE="1")
    if args.print:
        print("HF_HUB_OFFLINE=1 " + shlex.join(argv))
        return 0
    if Path(args.out).exists():
        print(f"error: {args.out}: exists (lerobot-train writes a new folder)", file=sys.stderr)
        return 1
    print(f"lerobot {version}: {shlex.join(argv[3:])}", file=sys.stderr)
    code, budget_hit = run_lerobot_train(argv, env, args.max_minutes)
    if budget_hit:
        drop_unfinished(Path(args.out))
        print(f"stopped at the time budget ({args.max_minutes:g} min)", file=sys.stderr)
    elif code != 0:
        print(f"error: lerobot-train exited {code}", file=sys.stderr)
        return code
    saved = checkpoints(Path(args.out))
    for checkpoint in saved:
        policy_features.write_features(checkpoint, info, str(root.resolve()), version)
    if not saved:
        print(f"error: lerobot-train saved no checkpoint under {args.out}", file=sys.stderr)
        return 1
    last = Path(args.out) / "checkpoints" / "last" / "pretrained_model"
    print(f"trained: {last}, step {trained_steps(last)} (input.policy.path for the rig)")
    return 0
