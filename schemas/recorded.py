"""How each schema is written into MCAP so that Foxglove decodes it as it is.

Foxglove cannot decode msgpack, so the logger writes (`records()`):
- CameraFrame as foxglove.CompressedImage (protobuf), the JPEG bytes unchanged;
- RobotState as JSON on its own topic, and also as foxglove.JointStates on
  /robot/joint_states and the end effector as foxglove.PoseInFrame on /robot/ee_pose
  (mobile bases: /robot/base_pose), for Foxglove's 3D panel;
- SceneFrames as foxglove.FrameTransforms on /tf (every body, parent "world");
- LogEntry lines of every process as foxglove.Log on /log;
- every other schema as JSON with a jsonschema made from its dataclass, envelope fields
  (seq, stamp_ns, src) included, so Foxglove's plot panel can plot every field.
MCAP topics are the bus topics with a leading slash: camera/front -> /camera/front.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import math
import types
import typing
from typing import Any

import numpy as np
from foxglove import Schema
from foxglove.messages import (
    CompressedImage,
    FrameTransform,
    FrameTransforms,
    JointState,
    JointStates,
    Log,
    LogLevel,
    Pose,
    PoseInFrame,
    Quaternion,
    Timestamp,
    Vector3,
)

from teledemo.schemas.codec import Message
from teledemo.schemas.messages import CameraFrame, LogEntry, RobotState, SceneFrames

JSON_ENCODING = "json"
PROTOBUF_ENCODING = "protobuf"
IMAGE_SCHEMA = CompressedImage.get_schema()
TF_TOPIC = "/tf"
LOG_TOPIC = "/log"
WORLD_FRAME = "world"


@dataclasses.dataclass(frozen=True)
class Record:
    """One MCAP message to write: its channel's topic, schema and encoding, and its data."""

    topic: str
    schema: Schema
    message_encoding: str
    data: bytes


def mcap_topic(topic: str) -> str:
    return "/" + topic.lstrip("/")


def camera_topics(schemas: dict, channels: dict) -> set[str]:
    """The MCAP topics of a file that carry camera frames (foxglove.CompressedImage), from
    its schemas and channels by id (a summary's, or records read one by one)."""
    return {
        c.topic
        for c in channels.values()
        if (schema := schemas.get(c.schema_id)) is not None and schema.name == IMAGE_SCHEMA.name
    }


_IMAGE_CLASS = None


def image_jpeg(message: bytes) -> bytes:
    """The JPEG bytes of a recorded foxglove.CompressedImage message."""
    global _IMAGE_CLASS
    if _IMAGE_CLASS is None:
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

        pool = descriptor_pool.DescriptorPool()
        for fd in descriptor_pb2.FileDescriptorSet.FromString(IMAGE_SCHEMA.data).file:
            pool.Add(fd)
        _IMAGE_CLASS = message_factory.GetMessageClass(
            pool.FindMessageTypeByName(IMAGE_SCHEMA.name)
        )
    return _IMAGE_CLASS.FromString(message).data


def _json_type(hint: Any) -> dict:
    """One JSON type per field: Foxglove's schema parser takes no type lists or anyOf.
    Optional fields take their type; null (and NaN, written as null) still parse."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        return _json_type(options[0]) if len(options) == 1 else {}
    if hint is bool:
        return {"type": "boolean"}
    if hint is int:
        return {"type": "integer"}
    if hint is float:
        return {"type": "number"}
    if hint is str:
        return {"type": "string"}
    if hint is bytes:
        return {"type": "string", "contentEncoding": "base64"}
    if hint is np.ndarray:
        return {"type": "array", "items": {"type": "number"}}
    if origin is list:
        return {"type": "array", "items": _json_type(args[0]) if args else {}}
    if origin is dict:
        return {"type": "object", "additionalProperties": _json_type(args[1]) if args else {}}
    return {}


def json_schema(cls: type[Message]) -> bytes:
    hints = typing.get_type_hints(cls)
    props = {f.name: _json_type(hints[f.name]) for f in dataclasses.fields(cls)}
    schema = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"teledemo.{cls.SCHEMA}",
        "description": (cls.__doc__ or "").strip(),
        "type": "object",
        "properties": props,
    }
    return json.dumps(schema).encode()


def _finite(value: Any) -> Any:
    """NaN and Inf are not JSON: they are written as null (Foxglove shows no value)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def to_json(msg: Message) -> bytes:
    out = {}
    for f in dataclasses.fields(msg):
        value = getattr(msg, f.name)
        if value is None:
            continue  # an unset optional field is absent, so the message fits its schema
        if isinstance(value, np.ndarray):
            value = value.tolist()
        elif isinstance(value, bytes):
            value = base64.b64encode(value).decode()
        out[f.name] = _finite(value)
    return json.dumps(out, allow_nan=False).encode()


def _stamp(stamp_ns: int) -> Timestamp:
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return Timestamp(sec, nsec)


def image_message(frame: CameraFrame) -> bytes:
    return CompressedImage(
        timestamp=_stamp(frame.stamp_ns), frame_id=frame.camera, data=frame.jpeg, format="jpeg"
    ).encode()


def _vector(pos: Any) -> Vector3:
    x, y, z = (float(v) for v in pos)
    return Vector3(x=x, y=y, z=z)


def _quaternion(quat_wxyz: Any) -> Quaternion:
    qw, qx, qy, qz = (float(v) for v in quat_wxyz)
    return Quaternion(x=qx, y=qy, z=qz, w=qw)


def _pose(pos: Any, quat_wxyz: Any) -> Pose:
    return Pose(position=_vector(pos), orientation=_quaternion(quat_wxyz))


def _yaw_quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _proto(topic: str, message: Any) -> Record:
    return Record(topic, type(message).get_schema(), PROTOBUF_ENCODING, message.encode())


_LOG_LEVELS = [(50, LogLevel.Fatal), (40, LogLevel.Error), (30, LogLevel.Warning),
               (20, LogLevel.Info), (1, LogLevel.Debug)]  # fmt: skip


def _log_level(level: int) -> LogLevel:
    return next((fox for py, fox in _LOG_LEVELS if level >= py), LogLevel.Unknown)


_JSON_SCHEMAS: dict[type, Schema] = {}


def _json_record(topic: str, msg: Message) -> Record:
    schema = _JSON_SCHEMAS.get(type(msg))
    if schema is None:
        schema = Schema(
            name=f"teledemo.{msg.SCHEMA}", encoding="jsonschema", data=json_schema(type(msg))
        )
        _JSON_SCHEMAS[type(msg)] = schema
    return Record(mcap_topic(topic), schema, JSON_ENCODING, to_json(msg))


def records(topic: str, msg: Message) -> list[Record]:
    """What the logger writes for one bus message (see the module docstring)."""
    stamp = _stamp(msg.stamp_ns)
    if isinstance(msg, CameraFrame):
        return [Record(mcap_topic(topic), IMAGE_SCHEMA, PROTOBUF_ENCODING, image_message(msg))]
    if isinstance(msg, SceneFrames):
        transforms = [
            FrameTransform(
                timestamp=stamp,
                parent_frame_id=msg.parent,
                child_frame_id=name,
                translation=_vector(pose[:3]),
                rotation=_quaternion(pose[3:]),
            )
            for name, pose in zip(msg.names, msg.poses, strict=True)
        ]
        return [_proto(TF_TOPIC, FrameTransforms(transforms=transforms))]
    if isinstance(msg, LogEntry):
        log = Log(
            timestamp=stamp,
            level=_log_level(msg.level),
            message=msg.message,
            name=msg.name,
            file=msg.file,
            line=msg.line,
        )
        return [_proto(LOG_TOPIC, log)]
    out = [_json_record(topic, msg)]
    if isinstance(msg, RobotState):
        base = mcap_topic(topic).rsplit("/", 1)[0]
        n = len(msg.joint_names)
        effort = msg.joint_effort if len(msg.joint_effort) == n else np.zeros(n)
        joints = [
            JointState(name=name, position=float(p), velocity=float(v), effort=float(e))
            for name, p, v, e in zip(
                msg.joint_names, msg.joint_pos, msg.joint_vel, effort, strict=True
            )
        ]
        out.append(_proto(f"{base}/joint_states", JointStates(timestamp=stamp, joints=joints)))
        ee = PoseInFrame(timestamp=stamp, frame_id=WORLD_FRAME, pose=_pose(msg.ee_pos, msg.ee_quat))
        out.append(_proto(f"{base}/ee_pose", ee))
        if len(msg.base_pose) == 3:
            x, y, yaw = (float(v) for v in msg.base_pose)
            pose = _pose([x, y, 0.0], _yaw_quat(yaw))
            out.append(
                _proto(
                    f"{base}/base_pose",
                    PoseInFrame(timestamp=stamp, frame_id=WORLD_FRAME, pose=pose),
                )
            )
    return out
