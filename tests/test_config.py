import subprocess
import sys

import pytest

from teledemo.common.config import ConfigError, load_launch
from teledemo.tools.launch import validate_sections

from .conftest import LAUNCH


def write(tmp_path, text):
    path = tmp_path / "launch.yaml"
    path.write_text(text)
    return path


def test_default_launch_file_is_valid():
    launch = load_launch(LAUNCH)
    validate_sections(launch)
    assert [p.name for p in launch.processes][0] == "logger"
    assert [p.name for p in launch.processes][-1] == "input"


def test_override_sets_nested_keys():
    launch = load_launch(LAUNCH, ["input.device=scripted", "camera_front.cameras.0.width=320"])
    assert launch.section("input")["device"] == "scripted"
    assert launch.section("camera_front")["cameras"][0]["width"] == 320


@pytest.mark.parametrize(
    ("override", "message"),
    [
        (
            "input.device=joystick",
            "input.device: 'joystick' is not one of keyboard, terminal, gamepad",
        ),
        ("sim_robot.rate_hz=fast", "sim_robot.rate_hz: expected a number"),
        ("mapper.pos_scal=1", "mapper.pos_scal: unknown key"),
        ("mapper.pos_scale=-1", "pos_scale must be a positive number"),
        ("camera_front.cameras.0.width=wide", "camera_front.cameras[0].width: expected an integer"),
        ("processes.0.restart=sometimes", "processes[0].restart: 'sometimes' is not one of"),
    ],
)
def test_errors_name_the_file_and_key(override, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")) as err:
        validate_sections(load_launch(LAUNCH, [override]))
    assert str(LAUNCH) in str(err.value)


def test_unknown_top_level_key_and_bad_yaml(tmp_path):
    path = write(tmp_path, "processes: [{name: logger}]\nloger: {}\n")
    with pytest.raises(ConfigError, match="loger: not a process name"):
        load_launch(path)
    path = write(tmp_path, "processes: [{name: logger}\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_launch(path)
    path = write(tmp_path, "processes: [{name: nosuch}]\n")
    with pytest.raises(ConfigError, match=r"processes\[0\].module: no process named 'nosuch'"):
        validate_sections(load_launch(path))


def test_launch_command_reports_config_errors(tmp_path):
    path = write(tmp_path, "processes: [{name: logger, restart: sometimes}]\n")
    out = subprocess.run(
        [sys.executable, "-m", "teledemo.tools.cli", "launch", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert "processes[0].restart: 'sometimes' is not one of always, on-failure, never" in out.stderr


def test_process_reports_config_errors():
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "teledemo.processes.mapper",
            "--config",
            str(LAUNCH),
            "--set",
            "mapper.rate_hz=0",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert "mapper: rate_hz must be a positive number" in out.stderr
