"""msgpack wire format: every message is an envelope around one schema's fields.

Wire layout (a msgpack map):
    {"schema": str, "version": int, "seq": int, "stamp_ns": int, "src": str, "body": {...}}
numpy arrays travel as msgpack ext type 1 holding [dtype.str, shape, raw bytes], so dtype,
shape and values come back exactly. Anything that does not decode to a known schema at its
exact version raises CodecError, the one error type subscribers count and drop.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
import types
import typing
from collections.abc import Callable
from typing import Any, TypeVar

import msgpack
import numpy as np

NDARRAY_EXT = 1
ENVELOPE_KEYS = frozenset({"schema", "version", "seq", "stamp_ns", "src", "body"})


class CodecError(ValueError):
    """A payload that is not a valid message of a known schema and version."""


@dataclasses.dataclass(kw_only=True)
class Message:
    """Base of every schema: the envelope fields every message carries."""

    SCHEMA: typing.ClassVar[str] = ""
    VERSION: typing.ClassVar[int] = 0

    seq: int = 0
    stamp_ns: int = 0
    src: str = ""

    def check(self) -> str | None:
        """Why a decoded message is unusable (bad shapes, values), or None. Schemas
        override it; decode() turns a reason into a CodecError."""
        return None


ENVELOPE_FIELDS = ("seq", "stamp_ns", "src")
_REGISTRY: dict[str, type[Message]] = {}
M = TypeVar("M", bound=type[Message])


def register(cls: M) -> M:
    """Class decorator: make a schema decodable by name. Each name is defined once."""
    if not cls.SCHEMA or cls.VERSION < 1:
        raise TypeError(f"{cls.__name__} needs SCHEMA and VERSION >= 1")
    if cls.SCHEMA in _REGISTRY:
        raise TypeError(f"schema {cls.SCHEMA!r} is defined twice")
    _REGISTRY[cls.SCHEMA] = cls
    return cls


def registered_schemas() -> dict[str, type[Message]]:
    return dict(_REGISTRY)


_packers = threading.local()


def _packer(name: str, **options: Any) -> msgpack.Packer:
    """This thread's msgpack Packer `name`: making one per call (msgpack.packb) costs more
    than packing a small message, and a Packer must not be shared between threads."""
    packer = getattr(_packers, name, None)
    if packer is None:
        packer = msgpack.Packer(use_bin_type=True, **options)
        setattr(_packers, name, packer)
    return packer


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.hasobject:
            raise CodecError("object arrays cannot be encoded")
        arr = np.ascontiguousarray(obj)
        # A Packer of its own: this runs while the message's Packer is packing.
        data = _packer("array").pack([arr.dtype.str, list(arr.shape), arr.tobytes()])
        return msgpack.ExtType(NDARRAY_EXT, data)
    if isinstance(obj, np.generic):
        return obj.item()
    raise CodecError(f"cannot encode {type(obj).__name__}")


def _ext_hook(code: int, data: bytes) -> Any:
    if code != NDARRAY_EXT:
        raise CodecError(f"unknown msgpack ext type {code}")
    try:
        dtype_str, shape, raw = msgpack.unpackb(data)
        dtype = np.dtype(dtype_str)
        if dtype.hasobject:
            raise CodecError("object arrays are not accepted")
        return np.frombuffer(raw, dtype=dtype).reshape(shape).copy()
    except CodecError:
        raise
    except Exception as exc:
        raise CodecError(f"bad ndarray payload: {exc}") from exc


def encode(msg: Message) -> bytes:
    body = {name: getattr(msg, name) for name in _body_fields(type(msg))}
    envelope = {
        "schema": msg.SCHEMA,
        "version": msg.VERSION,
        "seq": msg.seq,
        "stamp_ns": msg.stamp_ns,
        "src": msg.src,
        "body": body,
    }
    packer = _packer("message", default=_pack_default)
    try:
        return packer.pack(envelope)
    except Exception:
        packer.reset()  # a failed pack leaves its partial bytes in the buffer
        raise


@functools.cache
def _checker(hint: Any) -> Callable[[Any], bool]:
    """Whether a decoded value fits a field's type hint, as a test worked out once per
    hint: decode() runs one per field of every message, and reading the hint anew each
    time (typing.get_origin and a chain of comparisons) cost as much as unpacking."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = tuple(_checker(h) for h in typing.get_args(hint))
        return lambda value: any(ok(value) for ok in options)
    if hint is type(None):
        return lambda value: value is None
    if hint is float:
        return lambda value: isinstance(value, (float, int)) and not isinstance(value, bool)
    if hint is int:
        return lambda value: isinstance(value, int) and not isinstance(value, bool)
    if hint in (str, bool, bytes, np.ndarray):
        return lambda value: isinstance(value, hint)
    if origin in (list, tuple):
        return lambda value: isinstance(value, (list, tuple))
    if origin is dict or hint is dict:
        return lambda value: isinstance(value, dict)
    return lambda _value: True


@functools.cache
def _body_fields(cls: type[Message]) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls) if f.name not in ENVELOPE_FIELDS)


@functools.cache
def _layout(cls: type[Message]) -> tuple[dict[str, Any], dict[str, Callable[[Any], bool]]]:
    """Type hints of a schema's body fields and the test of each (see _checker), computed
    once (hints are slow)."""
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.name not in ENVELOPE_FIELDS]
    return {n: hints[n] for n in names}, {n: _checker(hints[n]) for n in names}


def decode(payload: bytes, expect: type[Message] | None = None) -> Message:
    """Decode one payload; `expect` also rejects a valid message of another schema."""
    try:
        env = msgpack.unpackb(payload, raw=False, ext_hook=_ext_hook, strict_map_key=True)
    except CodecError:
        raise
    except Exception as exc:
        raise CodecError(f"not a msgpack message: {exc}") from exc
    if not isinstance(env, dict) or set(env) != ENVELOPE_KEYS:
        raise CodecError("not a teledemo envelope (keys differ)")
    name, version = env["schema"], env["version"]
    cls = _REGISTRY.get(name) if isinstance(name, str) else None
    if cls is None:
        raise CodecError(f"unknown schema {name!r}")
    if expect is not None and cls is not expect:
        raise CodecError(f"expected schema {expect.SCHEMA!r}, got {name!r}")
    if version != cls.VERSION:
        raise CodecError(f"schema {name!r} version {version!r}, this build reads {cls.VERSION}")
    body = env["body"]
    if not isinstance(body, dict):
        raise CodecError(f"{name}: body is not a map")
    hints, checks = _layout(cls)
    if body.keys() != checks.keys():
        missing, extra = checks.keys() - body.keys(), body.keys() - checks.keys()
        raise CodecError(f"{name}: missing fields {sorted(missing)}, unknown {sorted(extra)}")
    for key, value in body.items():
        if not checks[key](value):
            raise CodecError(f"{name}.{key}: {type(value).__name__} is not {hints[key]}")
    for key, hint in (("seq", int), ("stamp_ns", int), ("src", str)):
        if not _checker(hint)(env[key]):
            raise CodecError(f"{name}: envelope {key} is not {hint.__name__}")
    for key in ("seq", "stamp_ns"):
        if not 0 <= env[key] < 2**63:
            raise CodecError(f"{name}: envelope {key}={env[key]} is out of range")
    msg = cls(seq=env["seq"], stamp_ns=env["stamp_ns"], src=env["src"], **body)
    problem = msg.check()
    if problem:
        raise CodecError(f"{name}: {problem}")
    return msg
