"""launch.yaml: loading, `--set` overrides, and typed config dataclasses with clear errors.

Every error names the file and the dotted key, e.g.
    launch.yaml: processes[2].restart: 'sometimes' is not one of always, on-failure, never
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import re
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml

from teledemo.common.network import NetworkError, session_section
from teledemo.common.realtime import RealtimeConfig
from teledemo.common.sync import SyncThresholds

T = TypeVar("T")


class ConfigError(ValueError):
    """A launch.yaml (or override) problem, with the file and key it is about."""


@dataclasses.dataclass
class RigConfig:
    """Who this rig is: its name, the key prefix all its topics live under, its robot."""

    name: str = "default"
    prefix: str = "teledemo/default"
    robot_type: str = "teledemo_sim_arm"
    task: str = "pick up the red cube"
    operator: str = ""


@dataclasses.dataclass
class ProcessSpec:
    """One entry of `processes:`. Processes start in list order and stop in reverse."""

    name: str
    module: str = ""
    command: list[str] = dataclasses.field(default_factory=list)
    """Instead of a teledemo process, this argv (on another machine: only if that agent's
    allow-list holds it exactly)."""
    machine: str = ""
    """Which machine's agent runs it; empty: the launcher's own machine."""
    restart: Literal["always", "on-failure", "never"] = "on-failure"
    shutdown_on_exit: bool = False
    """When this process exits by itself (the operator pressed Esc), stop the whole rig."""
    realtime: RealtimeConfig = dataclasses.field(default_factory=RealtimeConfig)
    """Its scheduling: SCHED_FIFO priority, CPUs, nice (common/realtime.py), applied by
    the process itself before it opens its bus."""

    def __post_init__(self) -> None:
        if not self.command:
            self.module = self.module or self.name


@dataclasses.dataclass
class LaunchConfig:
    path: str
    rig: RigConfig
    zenoh: dict
    """The Zenoh config every session of the rig opens with: `zenoh:` as `network:` makes it."""
    network: str
    allow_unauthenticated: bool
    data_dir: str
    processes: list[ProcessSpec]
    sections: dict[str, dict]
    raw: dict
    sync: SyncThresholds = dataclasses.field(default_factory=SyncThresholds)
    """When a stream is judged slow, late or gappy: by the monitor live and by the
    logger's sync report for each episode, so the two never disagree."""

    def section(self, process: str) -> dict:
        return self.sections.get(process) or {}


NETWORK_KEYS = ("network", "allow_unauthenticated", "zenoh")
"""How a machine joins the rig: its own, never sent to another machine's agent."""
TOP_LEVEL = (
    "rig",
    "network",
    "allow_unauthenticated",
    "zenoh",
    "data_dir",
    "sync",
    "processes",
)
_SAFE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")


def check_name(value: str, where: str) -> None:
    """Process, machine and launcher names become Zenoh key chunks and file names: no
    wildcards, slashes or spaces. A ConfigError naming `where` otherwise."""
    if not _SAFE_NAME.fullmatch(value):
        raise ConfigError(f"{where}: {value!r}: letters, digits, _ . - only")


def _describe(value: Any) -> str:
    return f"{value!r} ({type(value).__name__})"


def _convert(value: Any, hint: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for option in args:
            if option is type(None):
                continue
            try:
                return _convert(value, option, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: bad value {_describe(value)}")
    if origin is Literal:
        if value not in args:
            choices = ", ".join(str(a) for a in args)
            raise ConfigError(f"{where}: {value!r} is not one of {choices}")
        return value
    if dataclasses.is_dataclass(hint):
        return build(hint, value, where)
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {_describe(value)}")
        return [_convert(v, args[0], f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is dict or hint is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a map, got {_describe(value)}")
        if not args:
            return dict(value)
        return {str(k): _convert(v, args[1], f"{where}.{k}") for k, v in value.items()}
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {_describe(value)}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {_describe(value)}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {_describe(value)}")
        return value
    if hint is str:
        if not isinstance(value, (str, int, float)) or isinstance(value, bool):
            raise ConfigError(f"{where}: expected a string, got {_describe(value)}")
        return str(value)
    return value


def _merge_default(f: dataclasses.Field, value: Any) -> Any:
    """A map given for a map-valued setting adds to its defaults instead of replacing
    them: `--set input.spacemouse.axes.z.scale=0.5` keeps the other axes and z's code."""
    if not isinstance(value, dict) or f.default_factory is dataclasses.MISSING:
        return value
    default = f.default_factory()
    if not isinstance(default, dict):
        return value
    merged = {
        k: dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v for k, v in default.items()
    }
    for k, v in value.items():
        if isinstance(v, dict) and isinstance(merged.get(k), dict):
            merged[k] = {**merged[k], **v}
        else:
            merged[k] = v
    return merged


def build(cls: type[T], data: Any, where: str) -> T:
    """Build config dataclass `cls` from a YAML map, rejecting unknown keys and bad types.
    A class's MOVED_KEYS ({key: where it went}) turns a key that moved into that advice.
    A class's PASS_THROUGH names a map field that takes every key the class does not have
    as it is: the keys of another library's config, which that class checks itself."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a map, got {_describe(data)}")
    passthrough: str = getattr(cls, "PASS_THROUGH", "")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and f.name != passthrough}
    hints = typing.get_type_hints(cls)
    moved: dict[str, str] = getattr(cls, "MOVED_KEYS", {})
    for key in data:
        if key in moved:
            raise ConfigError(f"{where}.{key}: no longer set here: {moved[key]}")
        if key not in fields and not passthrough:
            known = ", ".join(fields) or "none"
            raise ConfigError(f"{where}.{key}: unknown key (known keys: {known})")
    kwargs = {
        k: _convert(_merge_default(fields[k], v), hints[k], f"{where}.{k}")
        for k, v in data.items()
        if k in fields
    }
    if passthrough:
        kwargs[passthrough] = {str(k): v for k, v in data.items() if k not in fields}
    missing = [
        name
        for name, f in fields.items()
        if name not in kwargs
        and f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        raise ConfigError(f"{where}.{missing[0]}: required key is missing")
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def parse_override(text: str) -> tuple[list[str], Any]:
    """`a.b.c=value` -> (["a", "b", "c"], value parsed as YAML)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected dotted.key=value")
    key, raw = text.split("=", 1)
    parts = key.strip().split(".")
    if not all(parts):
        raise ConfigError(f"--set {text!r}: empty part in key {key!r}")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(f"--set {text!r}: value is not valid YAML: {exc}") from exc
    return parts, value


def apply_override(data: dict, text: str) -> None:
    parts, value = parse_override(text)
    node: Any = data
    for i, part in enumerate(parts[:-1]):
        where = ".".join(parts[: i + 1])
        if isinstance(node, list):
            node = _list_item(node, part, where, text)
            continue
        if node.get(part) is None:
            node[part] = {}
        node = node[part]
        if not isinstance(node, (dict, list)):
            raise ConfigError(f"--set {text!r}: {where} is {_describe(node)}, not a map")
    last = parts[-1]
    if isinstance(node, list):
        idx = _list_index(node, last, ".".join(parts), text)
        node[idx] = value
    else:
        node[last] = value


def _list_index(node: list, part: str, where: str, text: str) -> int:
    if not part.isdigit() or int(part) >= len(node):
        raise ConfigError(f"--set {text!r}: {where}: no list item {part!r}")
    return int(part)


def _list_item(node: list, part: str, where: str, text: str) -> Any:
    return node[_list_index(node, part, where, text)]


def load_launch(path: str | Path, overrides: list[str] = ()) -> LaunchConfig:
    """Read launch.yaml, apply `--set` overrides, and check the rig-wide keys."""
    path = Path(path)
    name = str(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{name}: cannot read: {exc.strerror}") from exc
    try:
        data = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{name}: not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{name}: the top level must be a map of keys")
    for text_override in overrides:
        apply_override(data, text_override)
    return launch_from_dict(data, name)


def launch_from_dict(data: dict, name: str) -> LaunchConfig:
    rig = build(RigConfig, data.get("rig"), f"{name}: rig")
    zenoh_section = data.get("zenoh") or {}
    if not isinstance(zenoh_section, dict):
        raise ConfigError(f"{name}: zenoh: expected a map of Zenoh config keys")
    network = _convert(data.get("network", "local"), Literal["local", "lan"], f"{name}: network")
    allow = _convert(
        data.get("allow_unauthenticated", False), bool, f"{name}: allow_unauthenticated"
    )
    try:
        session = session_section(zenoh_section, network, allow)
    except NetworkError as exc:
        raise ConfigError(f"{name}: {exc}") from exc
    data_dir = _convert(data.get("data_dir", "data"), str, f"{name}: data_dir")
    procs_raw = data.get("processes")
    if not isinstance(procs_raw, list) or not procs_raw:
        raise ConfigError(f"{name}: processes: expected a non-empty list of processes")
    processes = [build(ProcessSpec, p, f"{name}: processes[{i}]") for i, p in enumerate(procs_raw)]
    seen: set[str] = set()
    for i, spec in enumerate(processes):
        if spec.name in seen:
            raise ConfigError(f"{name}: processes[{i}].name: {spec.name!r} is listed twice")
        if spec.name in TOP_LEVEL:
            raise ConfigError(f"{name}: processes[{i}].name: {spec.name!r} is a reserved key")
        check_name(spec.name, f"{name}: processes[{i}].name")
        if spec.machine:
            check_name(spec.machine, f"{name}: processes[{i}].machine")
        seen.add(spec.name)
    for key, value in data.items():
        if key not in TOP_LEVEL and key not in seen:
            known = ", ".join(list(TOP_LEVEL) + sorted(seen))
            raise ConfigError(f"{name}: {key}: not a process name or rig key (known: {known})")
        if key in seen and value is not None and not isinstance(value, dict):
            raise ConfigError(f"{name}: {key}: a process section must be a map")
    sections = {k: v or {} for k, v in data.items() if k in seen}
    sync = build(SyncThresholds, data.get("sync"), f"{name}: sync")
    return LaunchConfig(
        name, rig, session, network, allow, data_dir, processes, sections, data, sync
    )


_MODULE_NAME = re.compile(r"[a-z_][a-z0-9_]*")


def process_config_class(name: str, where: str) -> type:
    """The config dataclass of the teledemo process called `name`, or a ConfigError naming
    `where`.

    It comes from processes/configs/<name>.py, which imports no process: building a rig's
    configs loads neither MuJoCo nor OpenCV. Only names with both a config module and a
    process module qualify: this is also what keeps an agent from running anything else."""
    if not _MODULE_NAME.fullmatch(name):
        raise ConfigError(f"{where}: {name!r} is not a teledemo process name")
    config_module = f"teledemo.processes.configs.{name}"
    process = importlib.util.find_spec(f"teledemo.processes.{name}")
    try:
        module = importlib.import_module(config_module)
    except ModuleNotFoundError as exc:
        if exc.name != config_module:
            raise
        if process is not None:  # drivers, configs, ...: in processes/, but not a process
            raise ConfigError(f"{where}: {name!r} is not a teledemo process") from None
        raise ConfigError(f"{where}: no process named {name!r}") from None
    config_class = getattr(module, "CONFIG_CLASS", None)
    if config_class is None or process is None:
        raise ConfigError(f"{where}: {name!r} is not a teledemo process")
    return config_class


def process_configs(launch: LaunchConfig) -> dict[str, Any]:
    """Every teledemo process's config as built from its section, by process name (a
    `command:` entry has none). A bad section is a ConfigError naming the file and key."""
    configs = {}
    for i, spec in enumerate(launch.processes):
        if spec.command:
            continue  # not ours: its own program checks its arguments
        config_class = process_config_class(spec.module, f"{launch.path}: processes[{i}].module")
        where = f"{launch.path}: {spec.name}"
        configs[spec.name] = build(config_class, launch.section(spec.name), where)
    return configs


def expected_rates(launch: LaunchConfig) -> dict[str, float]:
    """Topic -> the rate its publisher is configured for: what each process's config says
    through its `published_rates()`, whatever its module. The logger's sync report and
    the monitor's rate warnings judge the streams against these same figures."""
    rates: dict[str, float] = {}
    for config in process_configs(launch).values():
        published = getattr(config, "published_rates", None)
        if published is not None:
            rates.update(published())
    return rates


def fill_machine_folders(section: Any, module: str, launch_dir: Path) -> Any:
    """A process's section with the folders it keeps on its own machine filled in where
    they are empty: its config class's MACHINE_FOLDERS, as folders in `launch_dir` (the
    launch file's folder of the launcher or agent that runs it, on that machine)."""
    folders = getattr(process_config_class(module, "machine folders"), "MACHINE_FOLDERS", {})
    if not folders or (section is not None and not isinstance(section, dict)):
        return section  # a section that is not a map stays as it is: the check names it
    section = section or {}
    for key, folder in folders.items():
        if not section.get(key):
            section[key] = str(launch_dir / folder)
    return section
