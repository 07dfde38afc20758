import dataclasses
import importlib
import importlib.machinery
import os
import subprocess
import sys
import time
import types
from pathlib import Path

import pytest

from teledemo.common.config import ConfigError, load_launch
from teledemo.schemas import topics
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


@pytest.mark.slow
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


@pytest.mark.slow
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


# Rates and thresholds from configuration -------------------------------------------


@dataclasses.dataclass
class OtherArmConfig:
    """A robot driver no code of the rig knows: it publishes robot/state at its rate."""

    rate_hz: float = 100.0

    def published_rates(self) -> dict[str, float]:
        return {topics.ROBOT_STATE: self.rate_hz}


@pytest.fixture
def other_arm_module(monkeypatch):
    """A process `other_arm`, its module and its config module, that the launcher finds as
    it finds any other."""
    config = types.ModuleType("teledemo.processes.configs.other_arm")
    config.CONFIG_CLASS = OtherArmConfig
    module = types.ModuleType("teledemo.processes.other_arm")
    module.__spec__ = importlib.machinery.ModuleSpec(module.__name__, None)
    module.CONFIG_CLASS = OtherArmConfig
    module.main = lambda argv=None: None
    monkeypatch.setitem(sys.modules, config.__name__, config)
    monkeypatch.setitem(sys.modules, module.__name__, module)
    return module


def _rig(tmp_path, text: str):
    return load_launch(write(tmp_path, text))


def test_a_new_driver_module_gets_its_expected_rate_and_sync_check(tmp_path, other_arm_module):
    from teledemo.common.config import expected_rates
    from teledemo.common.sync import sync_report
    from teledemo.common.watch import Watch
    from teledemo.processes.configs.monitor import MonitorConfig

    from .test_dashboard import FakeSubMaster

    launch = _rig(
        tmp_path,
        "processes:\n  - {name: arm, module: other_arm}\n  - {name: cam, module: cameras}\n"
        "arm: {rate_hz: 100}\ncam: {cameras: [{name: top, rate_hz: 15}]}\n",
    )
    validate_sections(launch)
    rates = expected_rates(launch)
    assert rates == {topics.ROBOT_STATE: 100.0, topics.camera_topic("top"): 15.0}

    # The monitor judges the driver's stream at its configured rate: 50 Hz of 100 is slow.
    watch = Watch(launch, MonitorConfig())
    watch._started -= 10  # past the start-up grace
    watch._t = time.monotonic() - 1.0  # a 1 s interval
    sm = FakeSubMaster()
    sm.feed(topics.ROBOT_STATE, None, 50)
    rows = {r.topic: r for r in watch.snapshot(sm, {}).topics}
    assert rows[topics.ROBOT_STATE].expected_hz == 100.0
    assert rows[topics.ROBOT_STATE].problem == "SLOW"
    # So does the logger's sync report.
    stamps = [i * 20_000_000 for i in range(50)]  # 50 Hz
    _report, flags = sync_report(
        {topics.ROBOT_STATE: (stamps, list(range(1, 51)), stamps)},
        [],
        topics.ROBOT_STATE,
        launch.sync,
        rates,
    )
    assert any("rate 50.0 Hz < 0.9 x 100.0" in f for f in flags), flags


def test_expected_rates_name_no_process_module():
    """common/config.py finds rates through the configs: no module is known by name."""
    import teledemo.common.config as config

    source = Path(config.__file__).read_text()
    for module in sorted(p.stem for p in Path(config.__file__).parents[1].glob("processes/*.py")):
        if module != "__init__":
            assert f'"{module}"' not in source and f"'{module}'" not in source, module


def test_the_monitor_and_the_sync_report_judge_latency_alike(tmp_path):
    """One `sync:` section: a stream 500 ms late is fine for both by default, late for
    both once sync.max_latency_ms is 300."""
    from teledemo.common.sync import sync_report
    from teledemo.common.watch import Watch
    from teledemo.processes.configs.monitor import MonitorConfig
    from teledemo.schemas import EpisodeStatus

    from .test_dashboard import FakeSubMaster

    text = "processes: [{name: sim_robot}]\n"
    for extra, late in (("", False), ("sync: {max_latency_ms: 300}\n", True)):
        launch = _rig(tmp_path, text + extra)
        watch = Watch(launch, MonitorConfig())
        watch._started -= 10
        watch._t = time.monotonic() - 1.0
        sm = FakeSubMaster()
        sm.feed(topics.ROBOT_STATE, None, 30)
        now = time.time_ns()
        msg = EpisodeStatus(stamp_ns=now - 500_000_000, state="idle")  # its stamp is what counts
        for _ in range(30):
            watch.observe(topics.ROBOT_STATE, now, msg)
        row = {r.topic: r for r in watch.snapshot(sm, {}).topics}[topics.ROBOT_STATE]
        stamps = [i * 33_333_333 for i in range(30)]
        _report, flags = sync_report(
            {topics.ROBOT_STATE: (stamps, list(range(1, 31)), [s + 500_000_000 for s in stamps])},
            [],
            topics.ROBOT_STATE,
            launch.sync,
            {topics.ROBOT_STATE: 30.0},
        )
        assert (row.problem == "LATE") is late, (extra, row)
        assert any("arrived late" in f for f in flags) is late, (extra, flags)


# Cross-process invariants ------------------------------------------------------------


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            ["camera_wrist.model=room_base"],
            "camera_wrist.model 'room_base' differs from sim_robot.model 'arm_table'",
        ),
        (
            ["mapper.mode=diff-drive"],
            "mapper.mode 'diff-drive' drives a sim base, but sim_robot.robot is 'arm'",
        ),
        (
            [
                "sim_robot.robot=base",
                "sim_robot.model=room_base",
                "camera_front.model=room_base",
                "camera_wrist.model=room_base",
            ],
            "mapper.mode 'cartesian-delta' drives a sim arm, but sim_robot.robot is 'base'",
        ),
        (
            ["input.device=scripted", "camera_wrist.cameras.0.name=hand"],
            "input.scripted.wait_for waits for camera/wrist, which no camera process "
            "publishes (their cameras: camera/front, camera/hand)",
        ),
    ],
)
def test_launch_refuses_processes_that_disagree(overrides, message):
    with pytest.raises(ConfigError) as err:
        validate_sections(load_launch(LAUNCH, overrides))
    assert message in str(err.value)
    assert str(err.value).startswith(str(LAUNCH))


def test_the_readme_base_rig_and_a_real_camera_pass_the_checks():
    base = [
        "sim_robot.robot=base",
        "sim_robot.model=room_base",
        "mapper.mode=diff-drive",
        "camera_front.model=room_base",
        "camera_wrist.model=room_base",
    ]
    validate_sections(load_launch(LAUNCH, base))
    # A real camera renders no scene: its process's model does not matter.
    validate_sections(
        load_launch(LAUNCH, ["camera_wrist.model=room_base", "camera_wrist.cameras.0.source=0"])
    )


@pytest.mark.slow
def test_launch_command_names_both_keys_and_starts_nothing(tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "teledemo.tools.cli",
            "launch",
            str(LAUNCH),
            "--set",
            "camera_front.model=room_base",
            "--data",
            str(tmp_path / "data"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2, out
    assert "camera_front.model 'room_base' differs from sim_robot.model 'arm_table'" in out.stderr
    assert "starting" not in out.stdout


@pytest.mark.slow
def test_building_the_rigs_rates_loads_neither_mujoco_nor_cv2(tmp_path):
    """The logger and the monitor build every process's config for its expected rates:
    that must not load the renderer (nor set its variables), as a fresh interpreter with
    MUJOCO_GL unset shows."""
    code = (
        "import os, sys\n"
        "from teledemo.common import config\n"
        "rates = config.expected_rates(config.load_launch('launch.yaml'))\n"
        "assert rates, rates\n"
        "print(sorted(m for m in ('mujoco', 'cv2') if m in sys.modules))\n"
        "print(os.environ.get('MUJOCO_GL'), os.environ.get('LP_NUM_THREADS'))\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "LP_NUM_THREADS")}
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == ["[]", "None None"], out.stdout


@pytest.mark.slow  # importing sim_robot imports MuJoCo, which starts a probe process
def test_every_process_has_a_config_module_and_every_config_module_a_process():
    """config.process_config_class finds a process by name through importlib, which the
    import-linter contract cannot see: the two folders must pair up exactly."""
    from teledemo.common.config import ConfigError, process_config_class

    root = Path(__file__).resolve().parents[1] / "processes"
    processes = {p.stem for p in root.glob("*.py")} - {"__init__"}
    configs = {p.stem for p in (root / "configs").glob("*.py")} - {"__init__"}
    assert processes == configs
    for name in sorted(processes):
        module = importlib.import_module(f"teledemo.processes.{name}")
        assert process_config_class(name, "test") is module.CONFIG_CLASS, name
        assert callable(module.main), name
    for name in ("drivers", "configs", "input_devices", "no_such_process"):
        with pytest.raises(ConfigError, match="process"):
            process_config_class(name, "test")
