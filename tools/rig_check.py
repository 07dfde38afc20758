"""What the processes of one launch.yaml must agree on, checked from their built configs
before anything starts. Each error names both keys that disagree, e.g.
    launch.yaml: camera_front.model 'base_room' differs from sim_robot.model 'arm_table'

Processes are found by their config class, not by their name in launch.yaml, so a second
camera process or a renamed entry is checked the same way.
"""

from __future__ import annotations

from typing import Any

from teledemo.common.config import ConfigError, LaunchConfig, process_module

ROBOT_FOR_MODE = {"cartesian-delta": "arm", "joint-delta": "arm", "diff-drive": "base"}
"""The sim robot each mapper mode drives: an arm takes end-effector and joint commands, a
mobile base velocities only."""


def _of(configs: dict[str, Any], module: str) -> list[tuple[str, Any]]:
    """The configs of the class that process module `module` runs with (imported the
    way the launcher does, so what a module sets up for itself on import stays there)."""
    cls = process_module(module, "the rig check").CONFIG_CLASS
    return [(name, cfg) for name, cfg in configs.items() if isinstance(cfg, cls)]


def rig_problems(launch: LaunchConfig, configs: dict[str, Any]) -> list[str]:
    """Every disagreement between the processes' configs (`configs`: by process name)."""
    where = launch.path
    problems = []
    robots = _of(configs, "sim_robot")
    for robot_name, robot in robots:
        for cam_name, cams in _of(configs, "cameras"):
            if any(cam.is_sim for cam in cams.cameras) and cams.model != robot.model:
                problems.append(
                    f"{where}: {cam_name}.model {cams.model!r} differs from "
                    f"{robot_name}.model {robot.model!r} (a sim camera renders the robot's scene)"
                )
        for mapper_name, mapper in _of(configs, "mapper"):
            needs = ROBOT_FOR_MODE[mapper.mode]
            if robot.robot != needs:
                problems.append(
                    f"{where}: {mapper_name}.mode {mapper.mode!r} drives a sim {needs}, but "
                    f"{robot_name}.robot is {robot.robot!r}"
                )
    published = set()
    for cfg in configs.values():
        if hasattr(cfg, "published_rates"):
            published |= set(cfg.published_rates())
    cameras = sorted(t for t in published if t.startswith("camera/"))
    for input_name, inp in _of(configs, "input"):
        if inp.device != "scripted":
            continue  # only the scripted operator waits for streams
        for topic in inp.scripted.wait_for:
            if topic.startswith("camera/") and topic not in published:
                problems.append(
                    f"{where}: {input_name}.scripted.wait_for waits for {topic}, which no "
                    f"camera process publishes (their cameras: "
                    f"{', '.join(cameras) or 'none'})"
                )
    return problems


def check_rig(launch: LaunchConfig, configs: dict[str, Any]) -> None:
    """A ConfigError listing every disagreement, if there is any."""
    problems = rig_problems(launch, configs)
    if problems:
        raise ConfigError("\n".join(problems))
