"""What the processes of one launch.yaml must agree on, checked from their built configs
before anything starts. Each error names both keys that disagree, e.g.
    launch.yaml: camera_front.model 'base_room' differs from sim_robot.model 'arm_table'

A rig with a LeRobot robot is also checked against its mapper: the mode must be one the
robot can take (it has no kinematics in teledemo), joint-delta's joint_names must be the
robot's, and joint-target's leader must have a joint, in the same units, for each of the
follower's (by name, or through joint_map). The joints come from LeRobot's own config
classes for the types, with no port opened.

Processes are found by their config class, not by their name in launch.yaml, so a second
camera process or a renamed entry is checked the same way.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from teledemo.common.config import ConfigError, LaunchConfig, process_config_class

ROBOT_FOR_MODE = {
    "cartesian-delta": "arm",
    "joint-delta": "arm",
    "joint-target": "arm",
    "diff-drive": "base",
}
"""The sim robot each mapper mode drives: an arm takes end-effector and joint commands, a
mobile base velocities only."""


def _of(configs: dict[str, Any], module: str) -> list[tuple[str, Any]]:
    """The configs of the class that process module `module` runs with (imported the
    way the launcher does, so what a module sets up for itself on import stays there)."""
    cls = process_config_class(module, "the rig check")
    return [(name, cfg) for name, cfg in configs.items() if isinstance(cfg, cls)]


@dataclasses.dataclass
class Joints:
    """A LeRobot device's joints as the rig check sees them: who, which type, the names
    (LeRobot's keys, `shoulder_pan.pos` ...) and the unit of each."""

    section: str
    """Its section in the launch file: `lerobot_robot`, `input.leader`."""
    type: str
    names: list[str]
    units: list[str]


def lerobot_fit_problems(where: str, mapper_name: str, mapper: Any, robot: Joints,
                         leader: Joints | None) -> list[str]:  # fmt: skip
    """Why a mapper config does not fit a LeRobot robot (and its leader arm, if the rig has
    one): the mode, and the joint names and units each mode relies on."""
    mode = mapper.mode
    on = f"{robot.section}.type {robot.type!r}"
    if mode in ("cartesian-delta", "diff-drive"):
        return [
            f"{where}: {mapper_name}.mode {mode!r} does not fit {on}: it has no kinematics in "
            f"teledemo, so drive it with {mapper_name}.mode joint-delta or joint-target"
        ]
    if mode == "joint-delta":
        if list(mapper.joint_names) == robot.names:
            return []
        return [
            f"{where}: {mapper_name}.joint_names {list(mapper.joint_names)} are not the joints "
            f"of {on}: set {mapper_name}.joint_names to [{', '.join(robot.names)}]"
        ]
    if leader is None:
        return [
            f"{where}: {mapper_name}.mode 'joint-target' follows a leader arm, and no input "
            "process has device: leader"
        ]
    problems = []
    for key in ("joint_map", "joint_offsets", "joint_signs"):
        for joint in getattr(mapper, key):
            if joint not in robot.names:
                problems.append(
                    f"{where}: {mapper_name}.{key}.{joint}: {on} has no joint {joint!r} "
                    f"(its joints: {', '.join(robot.names)})"
                )
    leader_units = dict(zip(leader.names, leader.units, strict=True))
    for joint, unit in zip(robot.names, robot.units, strict=True):
        source = mapper.joint_map.get(joint, joint)
        if source not in leader_units:
            how = (
                f"{mapper_name}.joint_map.{joint} names it"
                if joint in mapper.joint_map
                else f"map one to it with {mapper_name}.joint_map.{joint}"
            )
            problems.append(
                f"{where}: {leader.section}.type {leader.type!r} has no joint {source!r} for "
                f"{robot.section}'s {joint!r} ({how}; the leader's joints: "
                f"{', '.join(leader.names)})"
            )
        elif leader_units[source] != unit:
            problems.append(
                f"{where}: {robot.section}'s {joint!r} is in {unit!r} and "
                f"{leader.section}'s {source!r} in {leader_units[source]!r}: give both the "
                f"same units ({robot.section}.use_degrees, {leader.section}.use_degrees)"
            )
    return problems


def lerobot_joints(
    where: str, kind: str, section: str, type_name: str, options: dict[str, Any]
) -> Joints:
    """A LeRobot robot's or teleoperator's joints from its config alone (no port opened);
    a bad type or key is a ConfigError naming `where`: `section`.KEY."""
    from teledemo.processes.drivers.lerobot_devices import lerobot_joint_names

    names, units = lerobot_joint_names(kind, type_name, where=f"{where}: {section}", **options)
    return Joints(section, type_name, list(names), list(units))


def _lerobot_problems(launch: LaunchConfig, configs: dict[str, Any]) -> list[str]:
    """A leader arm needs joint-target; a LeRobot robot needs a mapper mode and joint
    names that fit it (and its leader's)."""
    where = launch.path
    problems = []
    mappers = _of(configs, "mapper")
    leaders = [(name, inp) for name, inp in _of(configs, "input") if inp.device == "leader"]
    for input_name, _ in leaders:
        for mapper_name, mapper in mappers:
            if mapper.mode != "joint-target":
                problems.append(
                    f"{where}: {input_name}.device 'leader' sends a leader arm's joints, which "
                    f"only {mapper_name}.mode joint-target follows (it is {mapper.mode!r})"
                )
    if not any(spec.module == "lerobot_robot" for spec in launch.processes):
        return problems
    leader = None
    if leaders:
        input_name, inp = leaders[0]
        section = f"{input_name}.leader"
        leader = lerobot_joints(where, "teleop", section, inp.leader.type, inp.leader.lerobot)
    for robot_name, robot in _of(configs, "lerobot_robot"):
        joints = lerobot_joints(where, "robot", robot_name, robot.type, robot.lerobot)
        for mapper_name, mapper in mappers:
            problems += lerobot_fit_problems(where, mapper_name, mapper, joints, leader)
    return problems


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
    problems += _lerobot_problems(launch, configs)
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
