"""How each schema is written into MCAP so that Foxglove decodes it as it is.

Foxglove cannot decode msgpack, so the logger writes:
- CameraFrame as foxglove.CompressedImage (protobuf), the JPEG bytes unchanged;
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
from foxglove.messages import CompressedImage, Timestamp

from teledemo.common.codec import Message
from teledemo.schemas.messages import CameraFrame

JSON_ENCODING = "json"
IMAGE_SCHEMA = CompressedImage.get_schema()


def mcap_topic(topic: str) -> str:
    return "/" + topic.lstrip("/")


def _json_type(hint: Any) -> dict:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return {"anyOf": [_json_type(a) for a in args]}
    if hint is type(None):
        return {"type": "null"}
    if hint is bool:
        return {"type": "boolean"}
    if hint is int:
        return {"type": "integer"}
    if hint is float:
        return {"type": ["number", "null"]}
    if hint is str:
        return {"type": "string"}
    if hint is bytes:
        return {"type": "string", "contentEncoding": "base64"}
    if hint is np.ndarray:
        return {"type": "array", "items": {"type": ["number", "null"]}}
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
    """NaN and Inf are not JSON: they are written as null (the schemas allow it)."""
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
        if isinstance(value, np.ndarray):
            value = value.tolist()
        elif isinstance(value, bytes):
            value = base64.b64encode(value).decode()
        out[f.name] = _finite(value)
    return json.dumps(out, allow_nan=False).encode()


def image_message(frame: CameraFrame) -> bytes:
    sec, nsec = divmod(frame.stamp_ns, 1_000_000_000)
    return CompressedImage(
        timestamp=Timestamp(sec, nsec), frame_id=frame.camera, data=frame.jpeg, format="jpeg"
    ).encode()
