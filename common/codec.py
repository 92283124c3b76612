"""msgpack wire format for :mod:`common.messages`.

A payload is a msgpack map ``{"t": <type name>, "v": <schema version>, "d": <fields>}``.
numpy arrays travel as msgpack extension type 1 holding ``[dtype, shape, raw little-endian
bytes]``, so a 28,800-point scan costs one memcpy, never a list per element.

:func:`decode` trusts nothing: every failure raises :class:`common.errors.DecodeError` whose
message names what is wrong (garbage, truncation, wrong type, missing field, non-finite value,
non-unit quaternion, bad array shape or dtype, unknown schema version).
"""

from __future__ import annotations

from typing import Any, TypeVar

import msgpack
import numpy as np
from pydantic import ValidationError

from common.errors import DecodeError
from common.messages import SCHEMA_VERSION, Message
from common.topics import TopicLimits

M = TypeVar("M", bound=Message)

_EXT_NDARRAY = 1
_ALLOWED_DTYPES = frozenset(
    ["bool", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64",
     "float16", "float32", "float64"]
)
#: Cap of a payload decoded without topic limits (tools, files): the largest topic cap.
MAX_PAYLOAD_BYTES = 64 * 1024 * 1024
#: Limits of :func:`decode` without a topic (files and tools).
DEFAULT_LIMITS = TopicLimits(MAX_PAYLOAD_BYTES, max_items=1 << 16, max_str=1 << 16)


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        le = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
        arr = arr.astype(le, copy=False)
        header = msgpack.packb([arr.dtype.name, list(arr.shape)])
        return msgpack.ExtType(_EXT_NDARRAY, header + arr.tobytes())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _ext_hook(code: int, data: bytes) -> Any:
    if code != _EXT_NDARRAY:
        raise DecodeError(f"unknown msgpack extension type {code}")
    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=len(data) or 1)
    unpacker.feed(data)
    try:
        header = unpacker.unpack()
    except Exception as exc:
        raise DecodeError(f"array header is corrupt: {exc}") from exc
    offset = unpacker.tell()
    if not (isinstance(header, list) and len(header) == 2):
        raise DecodeError("array header must be [dtype, shape]")
    dtype_name, shape = header
    if dtype_name not in _ALLOWED_DTYPES:
        raise DecodeError(f"array dtype {dtype_name!r} is not allowed")
    if not (isinstance(shape, list) and all(isinstance(s, int) and s >= 0 for s in shape)):
        raise DecodeError(f"array shape {shape!r} is invalid")
    dtype = np.dtype(dtype_name).newbyteorder("<")
    count = int(np.prod(shape, dtype=np.int64)) if shape else 1
    body = memoryview(data)[offset:]
    if len(body) != count * dtype.itemsize:
        raise DecodeError(
            f"array of shape {tuple(shape)} and dtype {dtype_name} needs "
            f"{count * dtype.itemsize} bytes, payload has {len(body)} (truncated?)"
        )
    arr = np.frombuffer(body, dtype=dtype).reshape(shape)
    # Native byte order and writable, so cores may use the array in place.
    return arr.astype(dtype.newbyteorder("="), copy=True)


def encode(msg: Message) -> bytes:
    """Encode a message to bytes (msgpack envelope, arrays as raw bytes)."""
    if not isinstance(msg, Message):
        raise TypeError(f"encode expects a Message, got {type(msg).__name__}")
    fields = {name: getattr(msg, name) for name in type(msg).model_fields}
    for name, value in fields.items():
        if hasattr(value, "model_dump"):
            fields[name] = value.model_dump()
    envelope = {"t": type(msg).__name__, "v": SCHEMA_VERSION, "d": fields}
    return msgpack.packb(envelope, default=_default, use_bin_type=True)


def _summarise(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors(include_url=False)[:5]:
        loc = ".".join(str(p) for p in err.get("loc", ())) or "<message>"
        kind = err.get("type", "")
        msg = err.get("msg", "")
        if kind == "missing":
            parts.append(f"missing field '{loc}'")
        elif kind == "extra_forbidden":
            parts.append(f"unexpected field '{loc}'")
        else:
            parts.append(f"field '{loc}': {msg}")
    more = len(exc.errors()) - 5
    return "; ".join(parts) + (f"; and {more} more" if more > 0 else "")


def check_size(size: int, limits: TopicLimits, topic: str = "") -> None:
    """Raise :class:`DecodeError` when a payload of ``size`` bytes exceeds ``limits``.

    Called on the transport's length, before the payload is copied out of Zenoh.
    """
    if size > limits.max_bytes:
        where = f" on {topic}" if topic else ""
        raise DecodeError(f"payload of {size} bytes{where} exceeds the topic's "
                          f"{limits.max_bytes}-byte cap (max_bytes)")


def decode(payload: bytes | bytearray | memoryview, expected: type[M],
           limits: TopicLimits | None = None, topic: str = "") -> M:
    """Decode ``payload`` into an instance of ``expected``.

    Parameters
    ----------
    payload
        The bytes.
    expected
        The message type of the topic.
    limits
        Payload cap and msgpack container limits (default :data:`DEFAULT_LIMITS`).  The cap is
        checked first; string, bin, array, map and extension lengths are checked from their
        msgpack headers before anything of that size is allocated.
    topic
        Named in error messages.

    Raises
    ------
    DecodeError
        With a message naming the problem; never any other exception for bad bytes.
    """
    lim = limits or DEFAULT_LIMITS
    try:
        size = len(payload)
    except TypeError as exc:
        raise DecodeError(f"payload is not bytes ({type(payload).__name__})") from exc
    check_size(size, lim, topic)
    try:
        data = payload if isinstance(payload, bytes) else bytes(payload)
    except TypeError as exc:
        raise DecodeError(f"payload is not bytes ({type(payload).__name__})") from exc
    if not data:
        raise DecodeError(f"empty payload (expected {expected.__name__})")
    where = f" on {topic}" if topic else ""
    try:
        envelope = msgpack.unpackb(
            data, raw=False, ext_hook=_ext_hook, strict_map_key=True,
            max_str_len=lim.max_str, max_bin_len=lim.max_bytes, max_ext_len=lim.max_bytes,
            max_array_len=lim.max_items, max_map_len=lim.max_items,
        )
    except DecodeError:
        raise
    except msgpack.ExtraData as exc:
        raise DecodeError(f"garbage after the message ({len(exc.extra)} extra bytes)") from exc
    except (ValueError, msgpack.UnpackException) as exc:
        text = str(exc)
        if "exceeds max" in text:
            # msgpack read a length from a header that is above the limit, allocated nothing.
            raise DecodeError(
                f"payload{where} holds a msgpack container over the topic's limits "
                f"(max_items={lim.max_items}, max_str={lim.max_str}, "
                f"max_bytes={lim.max_bytes}): {text}") from exc
        if "incomplete" in text.lower() or "insufficient" in text.lower():
            raise DecodeError(f"truncated payload ({len(data)} bytes): {text}") from exc
        raise DecodeError(f"payload is not valid msgpack: {text or type(exc).__name__}") from exc
    except Exception as exc:  # msgpack raises a few odd types on hostile input
        raise DecodeError(f"payload is not valid msgpack: {type(exc).__name__}: {exc}") from exc
    if not isinstance(envelope, dict) or not {"t", "v", "d"} <= set(envelope):
        raise DecodeError("payload is not a flexhil message (no {t, v, d} envelope)")
    name, version, fields = envelope["t"], envelope["v"], envelope["d"]
    if name != expected.__name__:
        raise DecodeError(f"wrong message type: got {name!r}, expected {expected.__name__!r}")
    if isinstance(version, int) and not isinstance(version, bool) and version < SCHEMA_VERSION:
        raise DecodeError(
            f"outdated schema version {version} for {name}: this build speaks "
            f"{SCHEMA_VERSION} (the sender runs an older flexhil; upgrade it)"
        )
    if version != SCHEMA_VERSION:
        raise DecodeError(
            f"unknown schema version {version!r} for {name} (this build speaks {SCHEMA_VERSION})"
        )
    if not isinstance(fields, dict):
        raise DecodeError(f"{name} fields must be a map, got {type(fields).__name__}")
    fields.setdefault("schema_version", version)
    try:
        return expected.model_validate(fields, context={"wire": True})
    except ValidationError as exc:
        raise DecodeError(f"invalid {name}: {_summarise(exc)}") from exc
