"""teledemo bench policy: from scripted demonstrations to a policy, measured in the sim.

Stages, each resuming from the last one's files in --work (run them one at a time with
--stage, or all in order):

    record  --demos scripted demonstrations (seeds 0 ..), with `teledemo eval --scripted
            --record`; exported with the environment state and no images (--success-only)
    train   the small ACT of `teledemo train`, on the CPU, for at most --train-minutes
    eval    --trials trials on new seeds (1000 ..) of the policy, and of the scripted
            operator on the same seeds, with `teledemo eval --scripted`

`--images` adds a row trained on the front camera at low resolution and the joint state (no
environment state), within the same training budget: it reports what it reaches, with no goal.
`--only images --stage train`, then `--only images --stage eval`, adds that row to a
finished run (the scripted operator's row goes with the state row).

Headlines: the policy's success rate against the scripted operator's (goal >= 0.8), and
the driver's missed deadlines during the rollout, as a share of its ticks, less the
scripted rig's (goal <= 0.01). The policy's observation ages are reported beside them.
The scripted trials run after the policy's, on the same seeds, not interleaved with them:
a success rate does not move with the machine's speed, and the missed deadlines' goal is
an allowance on top of the scripted rig's.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from teledemo.bench.harness import BenchError, Headline

DEMO_SEED = 0
TRIAL_SEED = 1000
IMAGE_SIZE = "96x72"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--stage",
        choices=["record", "train", "eval", "all"],
        default="all",
        help="run one stage, from the previous stage's files in --work (default: all)",
    )
    parser.add_argument(
        "--work", default="outputs/bench-policy", help="the stages' folder (default: %(default)s)"
    )
    parser.add_argument("--demos", type=int, default=50, help="demonstrations (default 50)")
    parser.add_argument("--trials", type=int, default=50, help="evaluation trials (default 50)")
    parser.add_argument(
        "--train-minutes", type=float, default=30.0, help="training budget (default 30)"
    )
    parser.add_argument(
        "--steps", type=int, default=30000, help="training steps, if the budget allows"
    )
    parser.add_argument(
        "--save-freq", type=int, default=1000, help="steps between checkpoints (default 1000)"
    )
    parser.add_argument(
        "--timeout", type=float, default=20.0, help="seconds a trial may take (default 20)"
    )
    parser.add_argument(
        "--images", action="store_true", help="also train and evaluate on the camera alone"
    )
    parser.add_argument(
        "--only",
        choices=["state", "images"],
        help="run the train or eval stage for this row alone, keeping the other row's figures",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a launch.yaml key for every rig (e.g. rig.prefix=...), repeatable",
    )


def teledemo(*args: str, log: Path) -> subprocess.CompletedProcess:
    """One `teledemo` command, its output in `log`; BenchError if it fails."""
    cmd = [sys.executable, "-m", "teledemo.tools.cli", *args]
    sys.stderr.write(f"bench: teledemo {' '.join(args[:2])} ... (log: {log})\n")
    with open(log, "w") as out:
        done = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=out, text=True)
    if done.returncode != 0:
        raise BenchError(f"teledemo {args[0]} exited {done.returncode}: see {log}", code=1)
    return done


def rig_sets(args: argparse.Namespace) -> list[str]:
    return [a for s in args.set for a in ("--set", s)]


def record(args: argparse.Namespace, work: Path) -> dict:
    """The demonstrations, and their exports."""
    out = work / "record"
    if out.exists():
        shutil.rmtree(out)
    started = time.monotonic()
    teledemo(
        "eval", "--scripted", "--record", "--trials", str(args.demos), "--seed", str(DEMO_SEED),
        "--timeout", str(args.timeout), "--out", str(out), *rig_sets(args),
        log=work / "record.log",
    )  # fmt: skip
    report = json.loads((out / "report.json").read_text())
    for name in rows(args):
        export(work, name)
    (row,) = report["rows"]
    return {
        "demos": row["trials"],
        "demos_succeeded": row["successes"],
        "record_s": time.monotonic() - started,
    }


def rows(args: argparse.Namespace) -> list[str]:
    """The rows this run's stages make: the state row, and the images row with --images."""
    if args.only:
        return [args.only]
    return ["state"] + (["images"] if args.images else [])


EXPORTS = {
    "state": ["--environment-state", "--no-images"],
    "images": ["--cameras", "front", "--image-size", IMAGE_SIZE],
}


def export(work: Path, name: str) -> Path:
    """The row's dataset, exported from the recorded demonstrations."""
    episodes = work / "record" / "episodes-scripted"
    if not episodes.is_dir():
        raise BenchError(f"{episodes}: missing: run --stage record first")
    dataset = work / f"dataset-{name}"
    if dataset.exists():
        shutil.rmtree(dataset)
    teledemo(
        "export", "lerobot", str(episodes), "--out", str(dataset),
        "--repo-id", f"bench/{name}", "--success-only", *EXPORTS[name],
        log=work / f"export-{name}.log",
    )  # fmt: skip
    return dataset


def train(args: argparse.Namespace, work: Path) -> dict:
    """One training run per row's dataset (exported now if the record stage did not), each
    within the budget."""
    figures = {}
    for name in rows(args):
        dataset = work / f"dataset-{name}"
        if not dataset.exists():
            export(work, name)
        out = work / f"train-{name}"
        if out.exists():
            shutil.rmtree(out)
        started = time.monotonic()
        teledemo(
            "train", str(dataset), "--out", str(out), "--steps", str(args.steps),
            "--save-freq", str(args.save_freq), "--max-minutes", str(args.train_minutes),
            "--n-action-steps", "10", "--set", "policy.optimizer_lr=1e-4",
            log=work / f"train-{name}.log",
        )  # fmt: skip
        state = out / "checkpoints" / "last" / "training_state" / "training_step.json"
        figures[name] = {
            "train_s": time.monotonic() - started,
            "steps": json.loads(state.read_text())["step"],
        }
    return figures


def evaluate(args: argparse.Namespace, work: Path) -> dict:
    """The policies' trials, and the scripted operator's on the same seeds."""
    found = {}
    for name in rows(args):
        checkpoint = work / f"train-{name}" / "checkpoints" / "last" / "pretrained_model"
        if not checkpoint.exists():
            raise BenchError(f"{checkpoint}: missing: run --stage train first")
        out = work / f"eval-{name}"
        scripted = ["--scripted"] if name == "state" else []
        done = teledemo(
            "eval", str(checkpoint), *scripted, "--trials", str(args.trials),
            "--seed", str(TRIAL_SEED), "--timeout", str(args.timeout), "--json",
            "--out", str(out), *rig_sets(args), log=work / f"eval-{name}.log",
        )  # fmt: skip
        for row in json.loads(done.stdout)["rows"]:
            key = name if row["operator"] == "policy" else "scripted"
            found[key] = {k: v for k, v in row.items() if k != "per_trial"}
            found[key]["per_trial"] = [
                {k: t[k] for k in ("seed", "success", "time_to_success_s")}
                for t in row["per_trial"]
            ]
    return found


def missed_share(row: dict) -> float | None:
    return row["missed_deadlines"] / row["ticks"] if row.get("ticks") else None


def headlines(found: dict) -> list[Headline]:
    policy, scripted = found.get("state"), found.get("scripted")
    if not policy or not scripted:
        return []
    missed = None
    if missed_share(policy) is not None and missed_share(scripted) is not None:
        missed = missed_share(policy) - missed_share(scripted)
    return [
        Headline(
            "success rate over the seeded trials",
            policy["success_rate"],
            scripted["success_rate"],
            "the scripted operator on the same seeds",
            ">= 0.8",
        ),
        Headline(
            "driver missed deadlines during the rollout, share of ticks, less the scripted rig's",
            missed,
            None,
            "",
            "<= 0.01",
        ),
    ]


def run(args: argparse.Namespace) -> tuple[int, dict]:
    if min(args.demos, args.trials, args.steps) < 1 or not args.train_minutes > 0:
        raise BenchError("--demos, --trials, --steps and --train-minutes must be positive")
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    figures_file = work / "figures.json"
    figures = json.loads(figures_file.read_text()) if figures_file.exists() else {}
    stages = ["record", "train", "eval"] if args.stage == "all" else [args.stage]
    order = ["record", "train", "eval"]
    if args.only and args.stage not in ("train", "eval"):
        raise BenchError("--only runs one row's train or eval stage: add --stage train or eval")
    for stage in stages:
        sys.stderr.write(f"bench: stage {stage}\n")
        kept = {}
        if args.only:  # the other rows' figures stay; this row's later ones are stale
            row = {args.only} | ({"scripted"} if args.only == "state" else set())
            kept = {k: v for k, v in figures.get(stage, {}).items() if k not in row}
            for later in order[order.index(stage) + 1 :]:
                for key in row:
                    figures.get(later, {}).pop(key, None)
        else:
            for later in order[order.index(stage) :]:  # a rerun stage makes later ones stale
                figures.pop(later, None)
        done = {"record": record, "train": train, "eval": evaluate}[stage](args, work)
        figures[stage] = {**kept, **done} if args.only else done
        figures_file.write_text(json.dumps(figures, indent=2))
    found = figures.get("eval", {})
    for name, row in found.items():
        sys.stderr.write(
            f"bench: {name}: success {row['successes']}/{row['trials']}, "
            f"95% Wilson {row['wilson95'][0]:.2f}-{row['wilson95'][1]:.2f}, "
            f"missed deadlines {row['missed_deadlines']} of {row['ticks']} ticks\n"
        )
        for topic, age in row["observation_age_ms"].items():
            sys.stderr.write(
                f"bench: {name}: observation age {topic} p50 {age['p50']:.0f} ms, "
                f"p99 {age['p99']:.0f} ms\n"
            )
    figures["headlines"] = headlines(found)
    return 0, figures
