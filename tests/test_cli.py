"""The `teledemo` command imports a command's module only when that command is run, so
`teledemo episode` does not load the benches, MuJoCo or OpenCV."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from teledemo.tools.cli import COMMANDS

pytestmark = pytest.mark.slow  # every test here starts processes

HEAVY = ("mujoco", "cv2")

# Runs `teledemo ARGS...` in a fresh interpreter, then prints the modules it had loaded.
PROBE = """
import contextlib, io, json, sys
from teledemo.tools.cli import main
out = io.StringIO()
with contextlib.redirect_stdout(out):
    try:
        main(sys.argv[1:])
    except SystemExit:
        pass
print(json.dumps({"help": out.getvalue(), "modules": sorted(sys.modules)}))
"""


def loaded(*argv: str) -> tuple[str, set[str]]:
    """The help text `teledemo ARGV` printed, and the modules it imported."""
    proc = subprocess.run(
        [sys.executable, "-c", PROBE, *argv], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    return got["help"], set(got["modules"])


def heavy(modules: set[str]) -> list[str]:
    return sorted(m for m in modules if m.split(".")[0] in HEAVY or m.startswith("teledemo.bench"))


@pytest.mark.parametrize("argv", [["--help"], ["episode", "--help"]])
def test_help_imports_no_bench_mujoco_or_opencv(argv):
    help_text, modules = loaded(*argv)
    assert "usage: teledemo" in help_text
    assert heavy(modules) == []


def test_the_top_help_lists_every_command_without_importing_one():
    help_text, modules = loaded("--help")
    for name, command in COMMANDS.items():
        assert name in help_text
        assert command.module not in modules


def test_episode_help_shows_its_arguments_and_description_and_imports_no_other_command():
    help_text, modules = loaded("episode", "--help")
    assert "teledemo episode: control the logger" in help_text
    assert "--task" in help_text and "{start,stop,discard,label,reset}" in help_text
    others = {c.module for name, c in COMMANDS.items() if name != "episode"}
    assert others & modules == set()


def test_bench_help_lists_the_benches_and_imports_none_of_them():
    help_text, modules = loaded("bench", "--help")
    for name in ("rig", "cameras", "realtime", "logger", "export", "distributed"):
        assert name in help_text
    benches = {f"teledemo.bench.{m}" for m in ("rig", "logger", "export", "distributed")}
    assert "teledemo.bench" in modules and benches & modules == set()
    assert [m for m in heavy(modules) if not m.startswith("teledemo.bench")] == []


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_each_command_help_shows_its_description_and_arguments(name):
    help_text, _modules = loaded(name, "--help")
    assert help_text.startswith(f"usage: teledemo {name}")
    assert "options:" in help_text and "-h, --help" in help_text
    description = help_text.split("\n\n")[1]  # after the usage block
    assert description.strip() and not description.startswith("options:")


RIG_COMMANDS = [
    ["launch", "{cfg}"],
    ["agent", "--config", "{cfg}"],
    ["monitor", "--config", "{cfg}"],
    ["tune", "pos_scale=0.1", "--config", "{cfg}"],
    ["bench", "rig", "{cfg}"],
]


@pytest.mark.parametrize("argv", RIG_COMMANDS, ids=lambda a: " ".join(a[:2]))
def test_a_bad_launch_file_ends_every_rig_command_with_its_name_and_status_2(argv, tmp_path):
    cfg = tmp_path / "broken.yaml"
    cfg.write_text("rig: {name: x}\nprocesses: [{name: logger, restart: sometimes}]\n")
    proc = subprocess.run(
        [sys.executable, "-m", "teledemo.tools.cli", *(a.format(cfg=cfg) for a in argv)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith(f"error: {cfg}: processes[0].restart: 'sometimes'"), proc.stderr
    assert "Traceback" not in proc.stderr
