"""bench policy, shortened: one demonstration, half a minute of training (stopped at its
budget by `teledemo train --max-minutes`), one trial. Its stages resume from each other's
files, and its headlines compare the policy's success rate with the scripted operator's
on the same seed."""

from __future__ import annotations

import json

import pytest

from .harness import bench, cli

pytestmark = pytest.mark.slow  # LeRobot's lerobot-train: the one this interpreter has


def test_policy_bench_stages_resume_and_report_against_the_scripted_operator(
    tmp_path, zenoh_loopback, prefix
):
    work = tmp_path / "work"
    common = ["--work", str(work), "--demos", "1", "--trials", "1", "--timeout", "12"]
    rig = (prefix, zenoh_loopback)
    training = ["--train-minutes", "0.5", "--steps", "100000", "--save-freq", "10"]
    bench("policy", "--stage", "record", *common, rig=rig)
    bench("policy", "--stage", "train", *common, *training, rig=rig)
    # Training stopped at its budget and kept the newest complete checkpoint, named `last`.
    assert "stopped at the time budget (0.5 min)" in (work / "train-state.log").read_text()
    checkpoints = work / "train-state" / "checkpoints"
    last = (checkpoints / "last").resolve()
    assert sorted(p.name for p in checkpoints.glob("[0-9]*"))[-1] == last.name
    assert (last / "pretrained_model" / "teledemo_features.json").exists()
    result, stderr = bench("policy", "--stage", "eval", *common, rig=rig)
    figures = result["figures"]
    assert figures["record"]["demos"] == 1  # the earlier stages' figures, resumed
    assert figures["train"]["state"]["steps"] >= 10
    rows = figures["eval"]
    assert set(rows) == {"state", "scripted"}
    assert [t["seed"] for t in rows["state"]["per_trial"]] == [1000]
    assert [t["seed"] for t in rows["scripted"]["per_trial"]] == [1000]
    success, missed = result["headlines"]
    assert success["ours"] == rows["state"]["success_rate"]
    assert success["baseline"] == rows["scripted"]["success_rate"]
    assert success["goal"] == ">= 0.8" and missed["goal"] == "<= 0.01"
    assert missed["ours"] is not None and abs(missed["ours"]) <= 1
    assert "observation age robot/state" in stderr
    assert json.loads((work / "figures.json").read_text())["eval"]["state"]["trials"] == 1
    refused = cli("bench", "policy", "--stage", "record", "--only", "images", *common)
    assert refused.returncode == 2 and "--only runs one row's train or eval" in refused.stderr
