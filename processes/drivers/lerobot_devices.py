"""LeRobot robots and teleoperators, built by their registry type name from a config section.

teledemo writes no servo drivers: a section names a LeRobot type (`so101_follower`,
`koch_leader`, ...) and the rest of its keys are that type's own config keys (port, id,
calibration_dir, use_degrees, ...), checked here against LeRobot's config class so a typo
is an error naming the key. `cameras` stays empty: cameras are teledemo camera processes.
LeRobot is imported only when a device is built (it pulls torch: seconds), never by the
processes that merely read the launch file.
"""

from __future__ import annotations

import dataclasses
import importlib
import pkgutil
import typing
from pathlib import Path
from typing import Any

from teledemo.common.config import ConfigError

KINDS = {"robot": "lerobot.robots", "teleop": "lerobot.teleoperators"}
"""kind -> the LeRobot package whose subpackages register that kind's config types."""
UNITS = {"degrees": "deg", "range_m100_100": "-100..100", "range_0_100": "0..100"}
"""LeRobot's MotorNormMode values -> the unit names RobotState.joint_units carries."""
OWN_CAMERAS_KEY = "cameras"


def _registry(kind: str) -> type:
    if kind == "robot":
        from lerobot.robots.config import RobotConfig

        return RobotConfig
    if kind == "teleop":
        from lerobot.teleoperators.config import TeleoperatorConfig

        return TeleoperatorConfig
    raise ValueError(f"kind must be one of {', '.join(KINDS)}, not {kind!r}")


def config_class(kind: str, type_name: str, where: str) -> type:
    """LeRobot's config class registered as `type_name` for `kind` ("robot" | "teleop").

    LeRobot registers a type when its subpackage is imported, so the subpackages are
    imported until the type is known: the likely one first (`so101_follower` is in
    `so_follower`), and those whose optional dependencies are missing are skipped."""
    registry = _registry(kind)
    if type_name not in registry.get_known_choices():
        package = importlib.import_module(KINDS[kind])
        names = [m.name for m in pkgutil.iter_modules(package.__path__) if m.ispkg]
        names.sort(key=lambda name: not type_name.startswith(name.split("_")[0]))
        for name in names:
            try:
                importlib.import_module(f"{KINDS[kind]}.{name}")
            except ImportError:
                continue  # an extra this install lacks: not the type asked for
            if type_name in registry.get_known_choices():
                break
    if type_name not in registry.get_known_choices():
        choices = ", ".join(sorted(registry.get_known_choices()))
        raise ConfigError(f"{where}.type: {type_name!r} is not a LeRobot {kind} type ({choices})")
    return registry.get_choice_class(type_name)


def lerobot_config(kind: str, type_name: str, options: dict[str, Any], where: str) -> Any:
    """LeRobot's config object of `type_name` from `options`, its keys as LeRobot names them.

    A key the type has not, a missing required one, a value of the wrong type, or cameras:
    a ConfigError naming `where`.key and listing the type's keys."""
    import draccus

    cls = config_class(kind, type_name, where)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and f.name != OWN_CAMERAS_KEY}
    listed = ", ".join(fields)
    hints = typing.get_type_hints(cls)
    values = {}
    for key, value in options.items():
        if key == OWN_CAMERAS_KEY:
            raise ConfigError(
                f"{where}.{key}: teledemo's camera processes record the cameras; LeRobot's "
                f"{OWN_CAMERAS_KEY} stays empty (add a cameras process per camera instead)"
            )
        if key not in fields:
            raise ConfigError(
                f"{where}.{key}: not a key of LeRobot's {type_name} config ({cls.__name__}: {listed})"
            )
        try:
            values[key] = draccus.decode(hints[key], value)
        except Exception as exc:  # draccus raises its own DecodingError, among others
            reason = " ".join(str(exc).split())
            wanted = getattr(hints[key], "__name__", hints[key])
            raise ConfigError(f"{where}.{key}: {value!r} is not a {wanted}: {reason}") from None
    for key, f in fields.items():
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if required and key not in values:
            raise ConfigError(f"{where}.{key}: required by LeRobot's {type_name} config")
    try:
        return cls(**values)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: LeRobot's {type_name} config: {exc}") from None


def make_device(kind: str, type_name: str, config: Any, where: str) -> Any:
    """The LeRobot Robot or Teleoperator for `config` (building it opens no port). A bus
    library this install lacks, or a calibration file LeRobot cannot read: a ConfigError."""
    if kind == "robot":
        from lerobot.robots.utils import make_robot_from_config as make
    else:
        from lerobot.teleoperators.utils import make_teleoperator_from_config as make
    try:
        return make(config)
    except ImportError as exc:
        raise ConfigError(
            f"{where}.type: LeRobot's {type_name} needs the Python package {exc.name!r}, "
            "which is not installed (LeRobot's extra for its motors: lerobot[feetech], "
            "lerobot[dynamixel] or, from 0.5, lerobot[serial-motors])"
        ) from None
    except Exception as exc:  # draccus and json errors of a bad calibration file, among others
        reason = " ".join(str(exc).split())
        raise ConfigError(f"{where}: LeRobot could not build {type_name}: {reason}") from None


def joint_names_and_units(device: Any) -> tuple[list[str], list[str]]:
    """The device's action names as LeRobot declares them (`shoulder_pan.pos`, ...), and
    each one's unit from its motor's norm mode ("" where no motor of the bus has it)."""
    names = list(device.action_features)
    motors = getattr(getattr(device, "bus", None), "motors", {})
    units = []
    for name in names:
        motor = motors.get(name.removesuffix(".pos"))
        mode = getattr(motor, "norm_mode", None)
        units.append(UNITS.get(getattr(mode, "value", ""), ""))
    return names, units


def calibrate_command(kind: str, type_name: str, config: Any) -> str:
    """The `teledemo calibrate` command that makes the calibration file `config` needs."""
    flag = "--robot" if kind == "robot" else "--teleop"
    port = getattr(config, "port", None) or "PORT"
    command = f"teledemo calibrate {flag} {type_name} --port {port} --id {config.id}"
    if config.calibration_dir:
        command += f" --calibration-dir {config.calibration_dir}"
    return command


def require_calibration(kind: str, type_name: str, config: Any, device: Any, where: str) -> Path:
    """The device's calibration file, or a ConfigError naming the file LeRobot looked for
    and the command that makes it. Never a calibration run here: that is interactive,
    and a supervised process has no terminal to ask in."""
    if config.id is None:
        raise ConfigError(
            f"{where}.id: required: it names the calibration file ({device.calibration_dir}/ID.json)"
        )
    path = Path(device.calibration_fpath)
    if not path.is_file():
        raise ConfigError(
            f"{where}: no calibration for {type_name} id {config.id!r}: {path} does not "
            f"exist. Make it with: {calibrate_command(kind, type_name, config)}"
        )
    return path


def lerobot_joint_names(
    kind: str, type_name: str, /, where: str = "", **options: Any
) -> tuple[list[str], list[str]]:
    """A LeRobot robot's or teleoperator's joint names and units, without opening a port:
    e.g. ("robot", "so101_follower") -> (["shoulder_pan.pos", ..., "gripper.pos"],
    ["deg", ..., "0..100"]). `options` are LeRobot's config keys (use_degrees changes the
    units; a port is not needed). A bad type or key: a ConfigError naming `where`.key."""
    where = where or type_name
    cls = config_class(kind, type_name, where)
    if "port" in {f.name for f in dataclasses.fields(cls)} and "port" not in options:
        options = {**options, "port": ""}  # building the device opens nothing
    config = lerobot_config(kind, type_name, options, where)
    return joint_names_and_units(make_device(kind, type_name, config, where))
