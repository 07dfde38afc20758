"""The dataset's features, and how to fill them from an episode's streams: teledemo's own,
or exactly what LeRobot declares for a robot it knows."""

from __future__ import annotations

import copy
import dataclasses
import functools
import tempfile

from teledemo.common import lerobot_adapter, policy_features
from teledemo.common.config import ConfigError
from teledemo.tools.lib.export.streams import (
    CARTESIAN_MODES,
    BadEpisode,
    Camera,
    ExportError,
    Streams,
)

ARM_ACTION_KINDS = ("joint-target", "delta", "ee-velocity")


def robot_features(robot_type: str) -> dict | None:
    """What LeRobot declares as `observation.state` and `action` for `robot_type`, the
    features lerobot-record writes (`hw_to_dataset_features` of the robot's
    observation_features and action_features, cameras left out: ours are teledemo's), or
    None if LeRobot has no robot of that name. The robot is built without a port being
    opened, with a calibration folder of its own so nothing is written elsewhere."""
    from teledemo.processes.drivers import lerobot_devices

    where = f"robot_type {robot_type}"
    try:
        cls = lerobot_devices.config_class("robot", robot_type, where)
    except ConfigError:
        return None  # not a LeRobot robot: teledemo's own features
    fields = {f.name for f in dataclasses.fields(cls)}
    with tempfile.TemporaryDirectory(prefix="teledemo-export-") as calibration_dir:
        options = {"id": "teledemo_export", "calibration_dir": calibration_dir}
        if "port" in fields:
            options["port"] = ""  # building the robot opens nothing
        try:
            config = lerobot_devices.lerobot_config("robot", robot_type, options, where)
            robot = lerobot_devices.make_device("robot", robot_type, config, where)
        except ConfigError as exc:
            raise ValueError(
                f"LeRobot's {robot_type} cannot be built to read its features: {exc}"
            ) from exc
        cameras = set(getattr(robot.config, "cameras", {}) or {})
        observation = {k: v for k, v in robot.observation_features.items() if k not in cameras}
        to_features = lerobot_adapter.hw_to_dataset_features()
        return {
            **to_features(observation, "observation"),
            **to_features(robot.action_features, "action"),
        }


@dataclasses.dataclass
class Layout:
    """The dataset's features, and how to fill them from one episode's streams."""

    features: dict
    action_kind: str
    mobile: bool
    lerobot_declared: bool = False
    """observation.state and action are LeRobot's declaration for the robot: the joints
    alone (the gripper is one of them), no ee_pose."""
    joint_units: tuple[str, ...] = ()
    environment_bodies: tuple[str, ...] = ()
    """The scene bodies whose poses make observation.environment_state (none: no such
    feature)."""
    image_size: tuple[int, int] | None = None
    """(width, height) every camera's video is resized to; None: as recorded."""
    intervention: bool = False
    """The dataset has `intervention`: True on the ticks a human was in control."""


@dataclasses.dataclass(frozen=True)
class Extras:
    """What the export adds to the state and action, the same for every episode."""

    environment_bodies: tuple[str, ...] = ()
    image_size: tuple[int, int] | None = None
    intervention: bool = False
    """Add `intervention` (bool, True on the ticks a human was in control), as
    lerobot-rollout's DAgger strategy writes it."""


INTERVENTION = "intervention"
INTERVENTION_FEATURE = {"dtype": "bool", "shape": (1,), "names": None}


def add_extras(features: dict, streams: Streams, extras: Extras) -> None:
    """The environment state and the cameras, at the export's resolution."""
    if extras.environment_bodies:
        if streams.scene is None:
            raise BadEpisode("no scene poses were read for the environment state")
        try:
            policy_features.body_rows(
                streams.scene.names, extras.environment_bodies, "--environment-state"
            )
        except ValueError as exc:
            raise BadEpisode(str(exc)) from exc
        names = policy_features.environment_state_names(extras.environment_bodies)
        features[policy_features.ENVIRONMENT_STATE] = {
            "dtype": "float32", "shape": (len(names),), "names": names,
        }  # fmt: skip
    for cam in streams.cameras:
        features[f"{policy_features.IMAGES}{cam.name}"] = camera_feature(cam, extras.image_size)
    if extras.intervention:
        features[INTERVENTION] = dict(INTERVENTION_FEATURE)


def lerobot_layout(
    streams: Streams, action_kind: str, robot_type: str, declared: dict, extras: Extras
) -> Layout:
    """The layout of a robot LeRobot declares: its own observation.state and action, then
    the cameras."""
    state, action = declared["observation.state"], declared["action"]
    if action_kind not in ("auto", "joint-target"):
        raise ExportError(
            f"--action {action_kind}: LeRobot's {robot_type} has joint-position actions "
            f"({', '.join(action['names'])}); export it with --action joint-target"
        )
    for key, ft in (("observation.state", state), ("action", action)):
        if list(ft["names"]) != streams.joint_names:
            raise BadEpisode(
                f"robot_type {robot_type}: LeRobot's {key} is {list(ft['names'])}, the recorded "
                f"joint_names are {streams.joint_names}"
            )
        if ft["dtype"] != "float32":
            raise ExportError(
                f"LeRobot declares {key} of {robot_type} as {ft['dtype']}, not float32"
            )
    if "joint_target" not in streams.state:
        raise BadEpisode(
            "/robot/state has no joint_target (the goal the driver wrote): there is no action "
            f"to export for LeRobot's {robot_type}"
        )
    features = {key: copy.deepcopy(ft) for key, ft in declared.items()}
    add_extras(features, streams, extras)
    return Layout(
        features, "joint-target", mobile=False, lerobot_declared=True,
        joint_units=tuple(streams.joint_units), environment_bodies=extras.environment_bodies,
        image_size=extras.image_size, intervention=extras.intervention,
    )  # fmt: skip


def camera_feature(cam: Camera, size: tuple[int, int] | None = None) -> dict:
    width, height = size or (cam.width, cam.height)
    return {"dtype": "video", "shape": (height, width, 3), "names": ["height", "width", "channels"]}


def layout_for(
    streams: Streams,
    action_kind: str,
    robot_type: str = "",
    declared: dict | None = None,
    extras: Extras = Extras(),
) -> Layout:
    """The dataset's layout for one episode. `declared`: LeRobot's own features for
    `robot_type` (robot_features), where LeRobot knows that robot."""
    if declared is not None:
        return lerobot_layout(streams, action_kind, robot_type, declared, extras)
    mobile = "base_pose" in streams.state
    names = list(streams.joint_names)
    state_names = [*names, "gripper"] if names else []
    if mobile:
        state_names += ["base_x", "base_y", "base_yaw", "base_v", "base_w"]
    if not state_names:
        raise BadEpisode("the robot state has no joints and no base pose: nothing to export")
    mode = streams.mode
    if mode in CARTESIAN_MODES:
        kind = action_kind if action_kind != "auto" else "joint-target"
        if kind == "joint-target" and "joint_target" not in streams.state:
            if action_kind == "joint-target":
                raise BadEpisode(
                    "--action joint-target: this recording has no joint targets in "
                    "/robot/state (recorded before schema 3); use --action delta"
                )
            kind = "delta"
        if kind == "joint-target":
            action_names = [*names, "gripper"]
        elif kind == "ee-velocity":
            action_names = ["vx", "vy", "vz", "wx", "wy", "wz", "gripper"]
        else:
            action_names = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
    elif mode == "base_velocity":
        kind, action_names = "base-velocity", ["v", "w"]
    elif mode == "joint_target" and mode not in streams.command and "joint_target" in streams.state:
        # Some commands were not joint targets (an operator's velocities after a takeover
        # from a policy): the goal the driver servoed to, as for Cartesian rigs.
        kind, action_names = "joint-target", [*names, "gripper"]
    elif mode in ("joint_velocity", "joint_target"):
        kind = mode.replace("_", "-")
        if mode not in streams.command:
            raise BadEpisode(f"the {mode} commands do not have one value per joint")
        action_names = [*names, "gripper"]
    else:
        raise BadEpisode(f"commands of mode {mode!r} cannot be exported")
    features: dict = {
        "observation.state": {
            "dtype": "float32",
            "shape": (len(state_names),),
            "names": state_names,
        },
        "action": {"dtype": "float32", "shape": (len(action_names),), "names": action_names},
    }
    if names:
        features["observation.ee_pose"] = {
            "dtype": "float32", "shape": (7,), "names": ["x", "y", "z", "qw", "qx", "qy", "qz"],
        }  # fmt: skip
    add_extras(features, streams, extras)
    return Layout(
        features, kind, mobile, joint_units=tuple(streams.joint_units),
        environment_bodies=extras.environment_bodies, image_size=extras.image_size,
        intervention=extras.intervention,
    )  # fmt: skip


@functools.cache
def declared_features(robot_type: str) -> dict | None:
    """LeRobot's observation.state and action for `robot_type`, or None if LeRobot has
    no robot of that name."""
    try:
        return robot_features(robot_type)
    except ValueError as exc:
        raise ExportError(str(exc)) from exc
